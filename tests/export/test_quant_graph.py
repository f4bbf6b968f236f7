"""The int8 stage-1 graph is the one the speed figures rely on: the input normalization folded
into the input's QuantizeLinear (exactly: the stem sees the normalized input on its own
quantization grid), the stem padded to 4 input channels so ONNX Runtime fuses it into an
integer conv with them, and the tail after the last Conv in float except the projection's
integer matmul and GeM's clamp."""
import logging
from dataclasses import replace

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from proteus_edge.export import onnx_export as ox
from proteus_edge.export.quantize import QuantSettings, quantize_model, session


@pytest.fixture(scope="module")
def tiny_stage1(tiny_models, tmp_path_factory):
    from proteus_edge.model.stage1 import load_stage1

    tmp = tmp_path_factory.mktemp("quant_graph")
    fp32 = ox.export_stage1(load_stage1(tiny_models), tmp / "stage1.fp32.onnx", (64, 64))
    prep = ox.prepare_for_quantization(fp32, tmp / "stage1.prep.onnx")
    calib = np.random.default_rng(0).random((16, 3, 64, 64), dtype=np.float32)
    return fp32, prep, calib, tmp


def _quantize(tiny_stage1, name, settings):
    fp32, prep, calib, tmp = tiny_stage1
    return onnx.load(str(quantize_model(prep, tmp / f"{name}.onnx", calib, settings)))


def _producers(graph):
    return {o: n for n in graph.node for o in n.output}


def test_input_normalization_folded_into_the_input_quantizer(tiny_stage1):
    model = _quantize(tiny_stage1, "folded", QuantSettings(float_first_convs=0))
    g = model.graph
    init = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    first = [n for n in g.node if "image" in n.input]
    assert [n.op_type for n in first] == ["QuantizeLinear"]
    assert not {"Sub", "Div"} & {n.op_type for n in g.node[:5]}
    q = first[0]
    pad = next(n for n in g.node if q.output[0] in n.input)
    dq = next(n for n in g.node if pad.output[0] in n.input)
    assert (pad.op_type, dq.op_type) == ("Pad", "DequantizeLinear")

    # The stem sees (x - 0.5) / 0.5 on its grid: DQ(Q(x)) == round(x_n / step) * step.
    x = np.random.default_rng(1).random(10000).astype(np.float32)
    qs, qz = float(init[q.input[1]]), int(init[q.input[2]])
    ds, dz = float(init[dq.input[1]]), int(init[dq.input[2]])
    got = (np.clip(np.round(x / qs) + qz, 0, 255) - dz) * ds
    want = np.round(((x - 0.5) / 0.5) / ds) * ds
    assert np.abs(got - want).max() < 1e-6
    assert ds <= 2.0 / 250          # still about 8 bits over the [-1, 1] input

    # The stem's weights gained a zero 4th input channel, matched by the padded input.
    stem = next(n for n in g.node if n.op_type == "Conv")
    w = init[_producers(g)[stem.input[1]].input[0]]
    assert w.shape[1] == 4 and not w[:, 3].any()


def test_folded_graph_matches_unfolded_and_fp32(tiny_stage1):
    fp32, _, calib, tmp = tiny_stage1
    folded = quantize_model(tiny_stage1[1], tmp / "f.onnx", calib, QuantSettings(float_first_convs=0))
    plain = quantize_model(tiny_stage1[1], tmp / "p.onnx", calib,
                           QuantSettings(float_first_convs=0, fold_input=False))
    x = calib[:4]
    d32, _ = session(fp32).run(None, {"image": x})
    df, _ = session(folded).run(None, {"image": x})
    dp, _ = session(plain).run(None, {"image": x})
    assert (df * d32).sum(1).min() > 0.98
    assert (df * dp).sum(1).min() > 0.99
    # The float tail keeps the contract's unit descriptors (a quantized squared norm did not).
    assert np.abs(np.linalg.norm(df, axis=1) - 1).max() < 1e-5


def test_ort_runs_the_stem_and_projection_as_integer_kernels(tiny_stage1, tmp_path):
    import onnxruntime as ort

    path = tmp_path / "q.onnx"
    onnx.save(_quantize(tiny_stage1, "ort", QuantSettings(float_first_convs=0)), str(path))
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    opts.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    ops = [n.op_type for n in onnx.load(str(tmp_path / "optimized.onnx")).graph.node]
    n_conv = [n.op_type for n in onnx.load(str(tiny_stage1[0])).graph.node].count("Conv")
    assert "Conv" not in ops and "Gemm" not in ops      # every Conv and the Gemm fused ...
    assert ops.count("QLinearConv") == n_conv and ops.count("QGemm") == 1   # ... into these
    assert "Sub" not in ops


def test_tail_after_last_conv_is_float(tiny_stage1):
    g = _quantize(tiny_stage1, "tail", QuantSettings()).graph
    prod = _producers(g)
    # The stage-2 feature and the descriptor's normalization come from float ops, not from
    # a requantized tensor.
    assert prod["feature"].op_type == "Concat"
    assert all(prod[i].op_type != "DequantizeLinear" for i in prod["feature"].input)
    assert prod["descriptor"].op_type == "Div"
    gemm = next(n for n in g.node if n.op_type == "Gemm")
    assert prod[gemm.input[0]].op_type == "DequantizeLinear"   # integer matmul ...
    assert all(n.op_type != "QuantizeLinear" for n in g.node if gemm.output[0] in n.input)
    # ... with a float output. GeM's Pow reads the quantized clamp (exact zeros, fast pow).
    pow_ = next(n for n in g.node if n.op_type == "Pow")
    assert prod[pow_.input[0]].op_type == "DequantizeLinear"

    quantized = _quantize(tiny_stage1, "qtail", replace(QuantSettings(), float_tail=False)).graph
    assert _producers(quantized)["feature"].op_type == "DequantizeLinear"


def test_default_settings_quantize_the_stem_with_the_folded_input(tiny_stage1):
    # The measured default (export/quantize.py): int8 stem, normalization folded, 4 channels.
    g = _quantize(tiny_stage1, "default", QuantSettings()).graph
    first = [n for n in g.node if "image" in n.input]
    assert [n.op_type for n in first] == ["QuantizeLinear"]
    stem = next(n for n in g.node if n.op_type == "Conv")
    assert _producers(g)[stem.input[0]].op_type == "DequantizeLinear"
    w = numpy_helper.to_array(next(t for t in g.initializer
                                   if t.name == _producers(g)[stem.input[1]].input[0]))
    assert w.dtype == np.int8 and w.shape[1] == 4


def test_percentile_calibration_clips_the_tails_it_is_told_to(tiny_stage1):
    from onnxruntime.quantization.calibrate import load_tensors_data

    from proteus_edge.export.quantize import calibrate

    _, prep, calib, tmp = tiny_stage1

    def ranges(name, settings):
        data = load_tensors_data(calibrate(prep, calib, settings, tmp / f"{name}.json")).data
        return {k: (float(np.asarray(v.range_value[0]).min()),
                    float(np.asarray(v.range_value[1]).max())) for k, v in data.items()}

    wide = ranges("p99999", QuantSettings(method="percentile", percentile=99.999))
    narrow = ranges("p9999", QuantSettings(method="percentile", percentile=99.99))
    assert wide.keys() == narrow.keys()
    # A smaller kept share never widens a range, and on real activations it narrows some.
    assert all(narrow[k][0] >= wide[k][0] - 1e-6 and narrow[k][1] <= wide[k][1] + 1e-6
               for k in wide)
    assert sum(narrow[k][1] < wide[k][1] - 1e-6 for k in wide) >= len(wide) // 4


def test_quantizing_shows_its_progress_bar_and_nothing_else(tiny_stage1, capfd, caplog,
                                                            monkeypatch):
    """ONNX Runtime's calibration prints and root-logger advice (here: pre-process the model
    first, as the plain fp32 file is not) stay off the terminal; the bar counts batches."""
    monkeypatch.delenv("PROTEUS_NO_PROGRESS", raising=False)
    fp32, _, calib, tmp = tiny_stage1
    caplog.set_level(logging.DEBUG)
    for method in ("percentile", "minmax"):
        quantize_model(fp32, tmp / f"quiet-{method}.onnx", calib,
                       QuantSettings(method=method), description="calibrating")
    out, err = capfd.readouterr()
    assert out == ""
    assert [line for line in err.splitlines() if line.strip()] == [
        line for line in err.splitlines() if line.startswith("calibrating (") and "2/2" in line]
    assert len(err.strip().splitlines()) == 2
    assert not [r for r in caplog.records if "onnxruntime" in r.pathname]
    advice = [r for r in caplog.records if r.name == "proteus_edge.export.quantize"]
    assert any("pre-processing" in r.getMessage() for r in advice)
    assert all(r.levelno == logging.DEBUG for r in advice)

"""Static int8 quantization (QDQ, per-channel weights) calibrated on survey crops.

Settings are explicit because depthwise nets like EfficientNet-Lite lose accuracy with careless
ones: per-channel vs per-tensor weights, the calibration method, `reduce_range` (7-bit weights,
the default: see `QuantSettings.reduce_range`) and the nodes kept in float are all options;
bench/quant_ablation.py measures what each costs.

Calibration is run here rather than inside `quantize_static`, for two reasons (see
docs/experiments.md, "int8"): ORT's histogram calibrators (entropy, percentile) keep every
activation of every calibration image in memory before histogramming (256 crops at 320x320 were
OOM-killed), and
`quantize_static` gives the entropy calibrator 128 bins for 128 quantized bins, so its KL
search has one candidate and it degenerates to a symmetric min-max. Here the histograms are
merged one batch at a time (memory of one batch) with `calib_bins` bins, and the ranges go to
`quantize_static` through its calibration cache (which also lets several settings share one
calibration)."""
from __future__ import annotations

import contextlib
import io
import logging
import tempfile
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from proteus_edge.core.report import progress

# onnx and onnxruntime (a second to import) load in the functions that use them:
# `proteus-edge --help` reads QuantSettings' defaults from here.

log = logging.getLogger("proteus_edge.export.quantize")

METHODS = ("minmax", "entropy", "percentile")
ACTIVATIONS = ("u8", "s8")
FORMATS = ("qdq", "qoperator")


@dataclass(frozen=True)
class QuantSettings:
    # Percentile 99.99 with the int8 stem (float_first_convs=0, fold_input): about 2x fp32 at
    # one thread within export's tolerances; minmax loses more of stage 2, and stricter clipping
    # (percentile 99.999, entropy) hurts the max-pooled stage-2 feature. The float stem (minmax)
    # is the fallback when the stage-2 check fails (bench/quant_ablation.py; docs/experiments.md,
    # "int8"). Stage 2 itself is calibrated with minmax whatever this says (export/main.py).
    method: str = "percentile"
    per_channel: bool = True
    # 7-bit weights: on x86 CPUs without VNNI ONNX Runtime's fast int8 kernel saturates on
    # 8-bit ones (core/ort_session.py), so an 8-bit bundle computes other numbers on an
    # AVX2-only robot than where export validated it, or runs ORT's exact kernels there, which
    # are slower. 7-bit weights cannot saturate: the same numbers everywhere at full speed
    # (measured on an AVX2-only CPU in docs/experiments.md, "int8").
    reduce_range: bool = True
    exclude: tuple[str, ...] = ()          # node names (or name prefixes) kept in float
    exclude_op_types: tuple[str, ...] = ()  # e.g. ("Sigmoid",)
    only_prefixes: tuple[str, ...] = ()     # quantize only nodes whose name starts so
    # The first N Conv nodes kept in float; 0 (the stem in int8, with fold_input) by default.
    # The float stem (1) is the fallback when the stage-2 tolerance is tight; three float convs
    # lost accuracy in a full export (docs/experiments.md, "int8").
    float_first_convs: int = 0
    # Everything after the last Conv (GeM pooling, the stage-2 feature's max/mean, the L2
    # normalization) stays float: those tensors are small, so int8 saves no time there
    # (ORT profile: same tail time), and with the L2 norm computed from requantized squares
    # the descriptors were not unit length (the contract says L2-normalized). R@1 and
    # stage-2 are unchanged within the ablation's noise. Two exceptions, for speed: the
    # projection Gemm keeps its integer matmul with a float output (QGemm), and GeM's
    # clamp(min=eps) (with the Reshape before it) stays quantized: its 8-bit output turns
    # the clamped zeros back into exact zeros, and ORT's Pow is ~2x slower on eps than on 0.
    float_tail: bool = True
    # With the stem in int8 (float_first_convs=0): a scalar input normalization (x - m) / s is
    # folded into the input's QuantizeLinear (the Sub and Div disappear, the quantized values
    # are those of the normalized input at a step of m/s over an integer), and the stem's
    # 3 input channels are padded with a zero-weight 4th so that ONNX Runtime runs its
    # symmetric indirect conv kernel (it needs input channels % 4 == 0) instead of im2col +
    # GEMM over K=27 (stem 0.6 vs 1.2 ms in the ORT profile). The pad is exact; the fold
    # moves the input's step to the nearest one with m/s a whole number of steps (1/127 vs
    # the calibrated 1/127.5 for m = s = 0.5).
    fold_input: bool = True
    activation: str = "u8"                  # u8 (U8S8, the x86 VNNI fast path) or s8 (S8S8)
    activation_symmetric: bool = False
    quant_format: str = "qdq"               # qdq or qoperator (QLinearConv in the file)
    percentile: float = 99.99               # percentile calibration: kept share of values
    calib_bins: int = 2048                  # histogram bins (entropy, percentile)

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"calibration method {self.method!r}: use one of {METHODS}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation type {self.activation!r}: use one of {ACTIVATIONS}")
        if self.quant_format not in FORMATS:
            raise ValueError(f"quantization format {self.quant_format!r}: use one of {FORMATS}")


BATCH = 8      # calibration images per ONNX Runtime run


def _batches(calibration, input_name: str) -> list[dict[str, np.ndarray]]:
    """An image array (single-input models) or {input name: array} as float32 input batches."""
    arrays = {input_name: calibration} if isinstance(calibration, np.ndarray) else calibration
    n = len(next(iter(arrays.values())))
    return [{k: np.ascontiguousarray(v[i:i + BATCH], dtype=np.float32) for k, v in arrays.items()}
            for i in range(0, n, BATCH)]


class _Reader:
    """ONNX Runtime's CalibrationDataReader over an iterator of batches."""

    def __init__(self, batches):
        self._it = iter(batches)

    def get_next(self):
        return next(self._it, None)


class _RootRecords(logging.Filter):
    """Takes ONNX Runtime's `logging.warning(...)` advice off the root logger into ours."""

    def filter(self, record: logging.LogRecord) -> bool:
        if "onnxruntime" not in record.pathname:
            return True
        log.debug("onnxruntime: %s", record.getMessage())
        return False


@contextmanager
def quiet_onnxruntime():
    """ONNX Runtime's quantization tools print progress to stdout ("Collecting tensor data and
    making histogram ...") and log advice on the root logger; both go to this module's debug
    log instead, so a command shows its own progress bar and nothing else. A handler on the
    root logger for the duration keeps `logging.warning` from calling basicConfig. Sessions
    made meanwhile log errors only (not graph-optimizer notes)."""
    import onnxruntime as ort

    root, quiet, handler = logging.getLogger(), _RootRecords(), logging.NullHandler()
    root.addFilter(quiet)
    root.addHandler(handler)
    ort.set_default_logger_severity(3)
    try:
        with contextlib.redirect_stdout(io.StringIO()) as printed:
            yield
    finally:
        ort.set_default_logger_severity(2)      # ONNX Runtime's default, warnings
        root.removeHandler(handler)
        root.removeFilter(quiet)
        if printed.getvalue().strip():
            log.debug("onnxruntime printed:\n%s", printed.getvalue().rstrip())


def _op_types() -> list[str]:
    from onnxruntime.quantization.registry import QDQRegistry, QLinearOpsRegistry

    return sorted(set(QLinearOpsRegistry) | set(QDQRegistry))  # quantize_static's default


def calibrate(model_path: Path, calibration, settings: QuantSettings, cache_path: Path,
              input_name: str = "image", description: str = "int8 calibration") -> Path:
    """Activation ranges of `model_path` on the calibration data, written to `cache_path`
    (ORT's calibration-cache JSON) for `quantize_model`; a progress bar counts the batches."""
    from onnxruntime.quantization.calibrate import (CalibrationMethod, TensorData, TensorsData,
                                                    create_calibrator, save_tensors_data)

    settings.check()
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[settings.method]
    extra = {"symmetric": settings.activation_symmetric}
    if settings.method == "minmax":
        extra["moving_average"] = True
    else:
        extra |= {"num_bins": settings.calib_bins, "num_quantized_bins": 128,
                  "percentile": settings.percentile}
    batches = _batches(calibration, input_name)
    with tempfile.TemporaryDirectory(prefix="proteus-calib-") as tmp, quiet_onnxruntime():
        cal = create_calibrator(Path(model_path), _op_types(), str(Path(tmp) / "augmented.onnx"),
                                method, extra_options=extra)
        bar = progress(batches, description=f"{description} ({settings.method})")
        if settings.method == "minmax":
            cal.collect_data(_Reader(bar))   # keeps only per-batch min/max: cheap
        else:
            for batch in bar:                # histograms merged batch by batch
                cal.collect_data(_Reader([batch]))
        ranges = cal.compute_data()
        if settings.method != "minmax" and not settings.activation_symmetric:
            # The entropy threshold is symmetric about 0; clip it to the values seen so a
            # non-negative (ReLU6) tensor keeps all 256 levels for its positive side.
            seen = cal.collector.histogram_dict
            ranges = TensorsData(method, {
                name: TensorData(
                    lowest=np.maximum(d.lowest, seen[name][2]).astype(np.float32),
                    highest=np.minimum(d.highest, seen[name][3]).astype(np.float32))
                for name, d in ranges.data.items()})
        del cal
    save_tensors_data(ranges, cache_path)
    return Path(cache_path)


def tail_nodes(graph) -> list:
    """The nodes after the last Conv, less the activation fused into that Conv."""
    last = max((i for i, n in enumerate(graph.node) if n.op_type == "Conv"), default=None)
    if last is None:
        return []
    tail = list(graph.node[last + 1:])
    conv_out = graph.node[last].output[0]
    return [n for n in tail if not (n.op_type in ("Clip", "Relu") and n.input[0] == conv_out)]


# Tail ops that stay quantized: the projection (integer matmul, float output) and pure data
# movement, which ORT runs on the 8-bit tensor directly.
_TAIL_KEPT_INT8 = ("Gemm", "Reshape", "Flatten", "Squeeze", "Unsqueeze", "Transpose")


def _excluded_nodes(graph, settings: QuantSettings) -> list[str]:
    names = [n.name for n in graph.node if n.name.startswith(settings.exclude)]
    names += [n.name for n in graph.node if n.op_type in settings.exclude_op_types]
    names += [n.name for n in graph.node if n.op_type == "Conv"][:settings.float_first_convs]
    if settings.float_tail:
        pow_inputs = {n.input[0] for n in graph.node if n.op_type == "Pow"}
        names += [n.name for n in tail_nodes(graph) if n.op_type not in _TAIL_KEPT_INT8
                  and not (n.op_type in ("Clip", "Relu") and n.output[0] in pow_inputs)]
    return sorted(set(names))


def fold_input_quantization(model) -> bool:
    """Rewrites input -> Sub(m) -> Div(s) -> QuantizeLinear -> DequantizeLinear -> Conv (the
    quantized stem) as input -> QuantizeLinear' -> [Pad channels] -> DequantizeLinear' -> Conv.

    With the normalized input quantized at step q and zero point z, x_n = (x - m)/s quantizes
    to round(x/(s q) - m/(s q)) + z. Choosing q so that K = m/(s q) is an integer (the finest
    such step at or above the calibrated one, so the calibrated range still fits) makes that
    round(x/(s q)) + (z - K): one QuantizeLinear of the raw input, and DequantizeLinear(step
    q, zero point z) gives x_n back on the same grid. The stem's weights get zero input
    channels up to a multiple of 4 and the quantized input a matching zero-padded channel.
    Returns False (graph untouched) when the pattern is not there (per-channel normalization,
    float stem, no Conv)."""
    import onnx
    from onnx import helper, numpy_helper

    g = model.graph
    init = {t.name: t for t in g.initializer}
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    producer = {o: n for n in g.node for o in n.output}

    def only(name, op):
        c = consumers.get(name, [])
        return c[0] if len(c) == 1 and c[0].op_type == op else None

    def scalar(name):
        if name not in init:
            return None
        a = numpy_helper.to_array(init[name]).astype(np.float64).ravel()
        return float(a[0]) if a.size and np.all(a == a[0]) else None

    if len(g.input) != 1:
        return False
    sub = only(g.input[0].name, "Sub")
    div = sub and only(sub.output[0], "Div")
    q = div and only(div.output[0], "QuantizeLinear")
    dq = q and only(q.output[0], "DequantizeLinear")
    conv = dq and only(dq.output[0], "Conv")
    if not conv or sub.input[0] != g.input[0].name:
        return False
    m, s = scalar(sub.input[1]), scalar(div.input[1])
    step, zero = scalar(q.input[1]), scalar(q.input[2])
    if m is None or not s or s <= 0 or step is None or zero is None \
            or init[q.input[2]].data_type != onnx.TensorProto.UINT8:
        return False
    # The calibrated range, widened to hold the raw input's 0 (normalized: -m/s), then the
    # coarsest-or-equal step at which -m/s is a whole number of steps.
    lo = min((0 - zero) * step, -m / s)
    hi = max((255 - zero) * step, -m / s)
    k = int(np.floor(abs(m) / s / ((hi - lo) / 255)))
    if k < 1:
        return False
    new_step = abs(m) / s / k
    new_zero = int(round(-lo / new_step))
    z_in = new_zero - int(np.sign(m)) * k
    if not (0 <= new_zero <= 255 and 0 <= z_in <= 255):
        return False
    # The weights: a DequantizeLinear of an int8 initializer, [Cout, Cin, kh, kw].
    wdq = producer.get(conv.input[1])
    if wdq is None or wdq.op_type != "DequantizeLinear" or wdq.input[0] not in init:
        return False
    w = numpy_helper.to_array(init[wdq.input[0]])
    pad = -w.shape[1] % 4
    zdt = np.uint8
    name = g.input[0].name
    new_init = [numpy_helper.from_array(np.array(new_step * s, np.float32), f"{name}_quant_scale"),
                numpy_helper.from_array(np.array(z_in, zdt), f"{name}_quant_zero_point"),
                numpy_helper.from_array(np.array(new_step, np.float32), f"{name}_stem_scale"),
                numpy_helper.from_array(np.array(new_zero, zdt), f"{name}_stem_zero_point")]
    q.input[:] = [name, f"{name}_quant_scale", f"{name}_quant_zero_point"]
    dq.input[1:] = [f"{name}_stem_scale", f"{name}_stem_zero_point"]
    nodes = [n for n in g.node if n is not sub and n is not div]
    if pad:
        w = np.concatenate([w, np.zeros((w.shape[0], pad) + w.shape[2:], w.dtype)], 1)
        init[wdq.input[0]].CopyFrom(numpy_helper.from_array(w, wdq.input[0]))
        rank = len(w.shape)
        pads = np.zeros(2 * rank, np.int64)
        pads[rank + 1] = pad                                # after the last input channel
        new_init += [numpy_helper.from_array(pads, f"{name}_channel_pads"),
                     numpy_helper.from_array(np.array(z_in, zdt), f"{name}_channel_pad_value")]
        padded = f"{q.output[0]}_channels_padded"
        pad_node = helper.make_node("Pad", [q.output[0], f"{name}_channel_pads",
                                            f"{name}_channel_pad_value"], [padded],
                                    name=f"{name}_channel_pad", mode="constant")
        dq.input[0] = padded
        nodes.insert(nodes.index(q) + 1, pad_node)
    used = {i for n in nodes for i in n.input}
    kept = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(kept + new_init)
    del g.node[:]
    g.node.extend(nodes)
    stale = {sub.output[0], div.output[0]}
    keep_vi = [v for v in g.value_info if v.name not in stale and v.name != dq.output[0]]
    del g.value_info[:]
    g.value_info.extend(keep_vi)
    return True


def quantize_model(fp32_path: Path, int8_path: Path,
                   calibration: dict[str, np.ndarray] | np.ndarray | None,
                   settings: QuantSettings = QuantSettings(), input_name: str = "image",
                   ranges: Path | None = None, description: str = "int8 calibration") -> Path:
    """`calibration` is an image array for single-input models, or {input name: array} for
    stage 2 (all arrays with the same first dimension). `ranges`: a calibration cache from
    `calibrate` with the same method (then `calibration` may be None). `description` names
    the calibration's progress bar."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.calibrate import CalibrationMethod

    settings.check()
    graph = onnx.load(str(fp32_path)).graph
    only = [n.name for n in graph.node if n.name.startswith(settings.only_prefixes)] \
        if settings.only_prefixes else None
    act = {"u8": QuantType.QUInt8, "s8": QuantType.QInt8}[settings.activation]
    fmt = {"qdq": QuantFormat.QDQ, "qoperator": QuantFormat.QOperator}[settings.quant_format]
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[settings.method]
    extra = {"ActivationSymmetric": settings.activation_symmetric}
    if settings.float_tail and tail_nodes(graph):
        extra["OpTypesToExcludeOutputQuantization"] = ["Gemm"]   # QGemm with a float output
    with tempfile.TemporaryDirectory(prefix="proteus-quant-") as tmp:
        if ranges is None:
            ranges = calibrate(fp32_path, calibration, settings, Path(tmp) / "ranges.json",
                               input_name, description)
        with quiet_onnxruntime():
            quantize_static(str(fp32_path), str(int8_path), None, quant_format=fmt,
                            op_types_to_quantize=_op_types(), activation_type=act,
                            weight_type=QuantType.QInt8, per_channel=settings.per_channel,
                            reduce_range=settings.reduce_range, calibrate_method=method,
                            nodes_to_exclude=_excluded_nodes(graph, settings),
                            nodes_to_quantize=only, calibration_cache_path=str(ranges),
                            extra_options=extra)
        if settings.fold_input and settings.float_first_convs == 0 \
                and settings.activation == "u8" and not settings.activation_symmetric:
            model = onnx.load(str(int8_path))
            if fold_input_quantization(model):
                onnx.save(model, str(int8_path))
    return Path(int8_path)


def session(path: Path, threads: int = 1):
    import onnxruntime as ort

    from proteus_edge.core.ort_session import session_options

    return ort.InferenceSession(str(path), session_options(threads),
                                providers=["CPUExecutionProvider"])

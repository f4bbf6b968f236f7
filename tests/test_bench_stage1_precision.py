"""bench/stage1_precision.py's timing workers: one process per CPU kind, each answering a block
of runs of the precision and thread count asked for, the AVX2-only one seeing no AVX-512."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("bench_stage1_precision",
                                              REPO / "bench" / "stage1_precision.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


def conv_model(path: Path) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.random.default_rng(0).random((4, 3, 3, 3), np.float32), "w")
    graph = helper.make_graph(
        [helper.make_node("Conv", ["image", "w"], ["out"])], "tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, 6, 6])], [w])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    return path


@pytest.mark.parametrize("isa", ["native", "avx2"])
def test_a_worker_times_the_block_it_is_asked_for(isa, tmp_path):
    if isa == "avx2":
        try:
            bench.hide_avx512.build()
        except bench.hide_avx512.Unavailable as e:
            pytest.skip(f"the CPUID shim cannot run here: {e}")
    from proteus_edge.core.report import cpu_info

    model = conv_model(tmp_path / "m.onnx")
    worker, cpu = bench.start_worker(isa, model, model, "off", [8, 8])
    try:
        first, second = bench.ask(worker, "fp32", 1, 3), bench.ask(worker, "int8", 2, 4)
    finally:
        worker.stdin.close()
        assert worker.wait(timeout=60) == 0
    assert len(first) == 3 and len(second) == 4 and all(t > 0 for t in first + second)
    # the worker reports the CPU as it sees it: the AVX2 one without AVX-512
    here = cpu_info()
    if isa == "native":
        assert cpu["flags"] == here["flags"] and cpu["hidden_flags"] == []
    else:
        assert "avx512f" not in cpu["flags"]
        assert ("avx512f" in cpu["hidden_flags"]) == ("avx512f" in here["flags"])


def test_auto_adds_the_avx2_kind_only_where_there_is_more_to_hide(monkeypatch):
    from proteus_edge.core import ort_session

    monkeypatch.setattr(ort_session, "cpu_flags", lambda: {"avx", "avx2", "fma"})
    assert bench.isas_for("auto") == ["native"]
    assert bench.isas_for("avx2") == ["avx2"]
    monkeypatch.setattr(ort_session, "cpu_flags", lambda: {"avx2", "avx512f"})
    monkeypatch.setattr(bench.hide_avx512, "build", lambda: (_ for _ in ()).throw(
        bench.hide_avx512.Unavailable("no CPUID faulting")))
    assert bench.isas_for("auto") == ["native"]
    monkeypatch.setattr(bench.hide_avx512, "build", lambda: Path("shim.so"))
    assert bench.isas_for("auto") == ["native", "avx2"]

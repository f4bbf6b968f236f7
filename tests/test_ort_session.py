"""ONNX Runtime sessions compute int8 products exactly on any CPU (core/ort_session.py):
the fast x86 kernel saturates without VNNI, so the same bundle would give other numbers on an
AVX2-only robot than where export validated it."""
from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from proteus_edge.core.ort_session import exact_int8_for, int8_pairs_saturate, session_options


def matmul_integer(weights: np.ndarray) -> bytes:
    """y = a @ weights, a uint8 [N, K], weights an int8 initializer [K, M], y int32."""
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["a", "w"], ["y"])], "mm",
        [helper.make_tensor_value_info("a", TensorProto.UINT8, [None, weights.shape[0]])],
        [helper.make_tensor_value_info("y", TensorProto.INT32, [None, weights.shape[1]])],
        [numpy_helper.from_array(weights, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def run(model: bytes, a: np.ndarray, opts) -> np.ndarray:
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"]).run(
        None, {"a": a})[0]


def large_operands(low_w: int, high_w: int):
    rng = np.random.default_rng(0)
    a = rng.integers(200, 256, (8, 64)).astype(np.uint8)
    w = rng.integers(low_w, high_w, (64, 16)).astype(np.int8)
    return a, w, a.astype(np.int64) @ w.astype(np.int64)


def test_our_sessions_multiply_8bit_weights_exactly_on_this_cpu():
    """Products of large activations and 8-bit weights: pairs of them overflow 16 bits (255 *
    127 * 2 > 32767), which the fast kernel saturates on x86 without VNNI."""
    a, w, exact = large_operands(100, 128)
    assert np.array_equal(run(matmul_integer(w), a, session_options()), exact)


def test_7bit_weights_are_exact_even_with_the_fast_kernel():
    """Why export quantizes weights to 7 bits: 255 * 64 * 2 fits 16 bits, so ONNX Runtime's
    default kernel is exact on every CPU, without the slower exact path."""
    a, w, exact = large_operands(-64, 64)
    assert np.array_equal(run(matmul_integer(w), a, ort.SessionOptions()), exact)


def test_export_quantizes_weights_to_7_bits_by_default():
    from proteus_edge.export.quantize import QuantSettings
    assert QuantSettings().reduce_range


@pytest.mark.parametrize("machine,flags,saturates", [
    ("x86_64", "fpu sse2 avx avx2 fma", True),                # AVX2 only (e.g. AMD Zen 2/3)
    ("x86_64", "fpu avx2 avx512f avx512_vnni", False),        # AVX-512 VNNI
    ("x86_64", "fpu avx2 avx_vnni", False),                   # AVX-VNNI (Alder Lake on)
    ("aarch64", "fp asimd asimddp", False),                   # ARM: exact dot products
])
def test_saturating_cpus_are_told_from_their_flags(tmp_path, machine, flags, saturates):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n")
    assert int8_pairs_saturate(info, machine) is saturates


def test_unreadable_cpu_flags_keep_the_default_kernels(tmp_path):
    assert int8_pairs_saturate(tmp_path / "missing", "x86_64") is False
    (tmp_path / "empty").write_text("processor\t: 0\n")
    assert int8_pairs_saturate(tmp_path / "empty", "x86_64") is False


def test_session_options_set_the_exact_kernels_only_where_they_are_needed(monkeypatch):
    import proteus_edge.core.ort_session as mod
    monkeypatch.setattr(mod, "int8_pairs_saturate", lambda: True)
    opts = mod.session_options(3)
    assert opts.intra_op_num_threads == 3 and opts.inter_op_num_threads == 1
    assert opts.get_session_config_entry("session.x64quantprecision") == "1"
    monkeypatch.setattr(mod, "int8_pairs_saturate", lambda: False)
    with pytest.raises(RuntimeError, match="x64quantprecision"):   # ORT: no such entry
        mod.session_options(3).get_session_config_entry("session.x64quantprecision")


def test_a_bundle_with_7_bit_weights_runs_the_fast_kernel_on_any_cpu():
    # export's default (reduce_range): the fast kernel cannot saturate, so nothing asks for
    # the slower exact one; an 8-bit or unrecorded bundle is left to the CPU; forcing wins
    assert exact_int8_for({"reduce_range": True, "method": "percentile"}) is False
    assert exact_int8_for({"reduce_range": False}) is None
    assert exact_int8_for(None) is None and exact_int8_for({}) is None
    assert exact_int8_for({"reduce_range": True}, forced=True) is True
    assert exact_int8_for(None, forced=False) is False

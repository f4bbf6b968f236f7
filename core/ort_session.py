"""ONNX Runtime session options shared by the edge runtime, export and training (no torch).

int8 on x86 CPUs without VNNI: ONNX Runtime's fast U8S8 kernel adds each pair of u8 x s8
products in 16 bits (vpmaddubsw), which saturates when both factors are large; CPUs with VNNI,
and ARM, add them exactly. The same int8 model then gives other numbers on an AVX2-only robot
than on the machine where export validated it. On an AVX2-only AMD EPYC the lowest cosine of
the demo's stage-1 descriptors with fp32 fell to 0.987 (0.998 with the exact kernels), and the
tiny preset's int8 export lost 12 points of R@1. Two guards, so a bundle computes the same
numbers on every CPU:
- export quantizes weights to 7 bits (export/quantize.py), so no pair can saturate;
- here, `session.x64quantprecision` = 1 makes ONNX Runtime use its exact kernels on such CPUs,
  for any model (an 8-bit-weight bundle, a user's own int8 stage 1), but not for a bundle whose
  manifest says its weights are 7-bit (`exact_int8_for`): there the fast kernel is exact too,
  and the exact one only slower."""
from __future__ import annotations

import os
import platform
from pathlib import Path

VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
X86 = ("x86_64", "amd64")


# set by bench/hide_avx512.c, which hides these flags from the process's CPUID (and so from
# ONNX Runtime's kernel choice) while the kernel's /proc/cpuinfo still lists them
HIDDEN_FLAGS_ENV = "PROTEUS_HIDDEN_CPU_FLAGS"


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo"), less_hidden: bool = True
              ) -> set[str] | None:
    """The first CPU's feature flags as this process sees them: the kernel's list (x86 `flags`,
    ARM `Features`) less any the CPUID shim hides (unless `less_hidden` is False); None where
    it cannot be read."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        key, _, val = line.partition(":")
        if key.strip() in ("flags", "Features"):
            hidden = os.environ.get(HIDDEN_FLAGS_ENV, "") if less_hidden else ""
            return set(val.split()) - set(hidden.split())
    return None


def int8_pairs_saturate(cpuinfo: Path = Path("/proc/cpuinfo"), machine: str | None = None
                        ) -> bool:
    """True on an x86 CPU without VNNI (read from the CPU flags; False where they cannot be
    read, e.g. off Linux)."""
    if (machine or platform.machine()).lower() not in X86:
        return False
    flags = cpu_flags(cpuinfo)
    return flags is not None and not flags & VNNI_FLAGS


def exact_int8_for(quantization: dict | None, forced: bool | None = None) -> bool | None:
    """The `exact_int8` choice for a bundle: `forced` when given; False when the manifest's
    `quantization` records 7-bit weights (`reduce_range`, both models; a 7-bit weight times a
    u8 activation, paired, stays below 2**15, so the fast kernel cannot saturate); else None,
    by the CPU."""
    if forced is not None:
        return forced
    if isinstance(quantization, dict) and quantization.get("reduce_range") is True:
        return False
    return None


def runs_exact_int8(exact_int8: bool | None = None) -> bool:
    """Whether sessions made with this `exact_int8` choice run the exact int8 kernels."""
    return int8_pairs_saturate() if exact_int8 is None else bool(exact_int8)


def session_options(threads: int = 1, exact_int8: bool | None = None):
    """Options for every inference session: `threads` intra-op threads, one inter-op, full
    graph optimization, exact int8 on CPUs whose fast kernel saturates. `exact_int8` True or
    False forces the exact kernels on or off (None: by the CPU), so their cost can be measured;
    off is safe only for models whose pairs cannot saturate (export's 7-bit weights)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if runs_exact_int8(exact_int8):
        opts.add_session_config_entry("session.x64quantprecision", "1")
    return opts

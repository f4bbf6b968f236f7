"""bench/hide_avx512: a command run under the shim sees no AVX-512 or VNNI through CPUID, the
runtime's CPU report and kernel choice follow it, and a real crash still crashes."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import hide_avx512  # noqa: E402


def shim_env():
    try:
        return hide_avx512.env_with_shim()
    except hide_avx512.Unavailable as e:
        pytest.skip(f"the CPUID shim cannot run here: {e}")


PROBE = """
import json
try:
    from numpy._core._multiarray_umath import __cpu_features__ as f
except ImportError:
    from numpy.core._multiarray_umath import __cpu_features__ as f
from proteus_edge.core.ort_session import int8_pairs_saturate
from proteus_edge.core.report import cpu_info
print(json.dumps({"cpuid": {k: f[k] for k in ("AVX2", "AVX512F", "AVX512VNNI")},
                  "saturate": int8_pairs_saturate(), "cpu": cpu_info()}))
"""


def probe(env=None) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_cpuid_hides_avx512_and_vnni_and_the_runtime_follows():
    env = shim_env()
    native, hidden = probe(), probe(env)
    assert hidden["cpuid"] == {"AVX2": native["cpuid"]["AVX2"], "AVX512F": False,
                               "AVX512VNNI": False}
    assert "avx512f" not in hidden["cpu"]["flags"] and "avx512_vnni" not in hidden["cpu"]["flags"]
    assert hidden["cpu"]["avx2"] == native["cpu"]["avx2"]
    # what /proc/cpuinfo lists and CPUID no longer says is named, and nothing else
    assert set(hidden["cpu"]["hidden_flags"]) == set(native["cpu"]["flags"]) - set(
        hidden["cpu"]["flags"])
    assert native["cpu"]["hidden_flags"] == []
    assert hidden["saturate"] is True        # an x86 CPU without VNNI: exact kernels by default
    if native["cpuid"]["AVX512F"]:
        assert "avx512f" in hidden["cpu"]["hidden_flags"]


def test_a_real_segfault_still_crashes_under_the_shim():
    env = shim_env()
    r = subprocess.run([sys.executable, "-c", "import ctypes; ctypes.string_at(0)"], env=env,
                       capture_output=True, timeout=60)
    assert r.returncode == -11


def test_a_machine_without_cpuid_faulting_is_named(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 hypervisor\n")
    with pytest.raises(hide_avx512.Unavailable, match="no CPUID faulting"):
        hide_avx512.check_supported(info)
    info.write_text("processor\t: 0\nFeatures\t: fp asimd\n")
    with pytest.raises(hide_avx512.Unavailable, match="not an x86 CPU"):
        hide_avx512.check_supported(info)


def test_the_command_line_runs_the_command_under_the_shim():
    env = shim_env()
    del env["LD_PRELOAD"]       # the CLI adds it
    r = subprocess.run([sys.executable, str(Path(hide_avx512.__file__)), sys.executable, "-c",
                        "import os; print(os.environ['PROTEUS_HIDDEN_CPU_FLAGS'].split()[0])"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "avx512f", r.stderr


def test_a_bench_asked_for_avx2_runs_itself_again_under_the_shim(tmp_path):
    shim_env()
    script = tmp_path / "bench_like.py"
    script.write_text(
        "import os, sys\n"
        f"sys.path.insert(0, {str(Path(hide_avx512.__file__).parent)!r})\n"
        "from hide_avx512 import rerun_hidden\n"
        "print('started', flush=True)\n"
        "rerun_hidden(sys.argv[1])\n"
        "try:\n"
        "    from numpy._core._multiarray_umath import __cpu_features__ as f\n"
        "except ImportError:\n"
        "    from numpy.core._multiarray_umath import __cpu_features__ as f\n"
        "print(sys.argv[1], 'hidden' if os.environ.get('PROTEUS_HIDDEN_CPU_FLAGS') else 'as is',"
        " f['AVX512F'])\n")
    runs = {isa: subprocess.run([sys.executable, str(script), isa], capture_output=True,
                                text=True, timeout=60) for isa in ("native", "avx2")}
    native = probe()["cpuid"]["AVX512F"]
    assert runs["native"].stdout.split("\n")[:2] == ["started", f"native as is {native}"]
    # the script started twice: once as asked, once again under the shim
    assert runs["avx2"].stdout.split("\n")[:3] == ["started", "started", "avx2 hidden False"]

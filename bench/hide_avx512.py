"""Run a command as if this x86 CPU had no AVX-512, VNNI or AMX: the kernels ONNX Runtime and
numpy pick on an AVX2-only robot computer, measured on a machine that has more.

    python bench/hide_avx512.py CMD [ARGS...]
    python bench/hide_avx512.py python bench/edge_latency.py       (the same as its --isa avx2)

The benches take `--isa avx2` for the same (they re-run themselves under it). The shim
(bench/hide_avx512.c, compiled once into .cache/hide-avx512/) is preloaded into the command and
its children; it uses the CPU's CPUID faulting, which Linux offers where /proc/cpuinfo lists
`cpuid_fault`. The core, its clocks and its caches stay this machine's: the figures are the
AVX2 code path here, not an older AVX2-only core (docs/experiments.md compares the two)."""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

from proteus_edge.core.ort_session import HIDDEN_FLAGS_ENV   # what the shim sets

REPO = Path(__file__).resolve().parents[1]
SOURCE = Path(__file__).with_suffix(".c")
CACHE = REPO / ".cache" / "hide-avx512"


class Unavailable(RuntimeError):
    """The shim cannot work here (not x86 Linux, no CPUID faulting, no C compiler)."""


def check_supported(cpuinfo: Path = Path("/proc/cpuinfo")) -> None:
    """Raise Unavailable, saying why, where the shim cannot hide anything."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        raise Unavailable(f"{cpuinfo} cannot be read (the shim needs x86 Linux)") from None
    flags = next((line.partition(":")[2].split() for line in text.splitlines()
                  if line.startswith("flags")), None)
    if flags is None:
        raise Unavailable("not an x86 CPU (no 'flags' line in /proc/cpuinfo)")
    if "cpuid_fault" not in flags:
        raise Unavailable("this CPU or hypervisor offers no CPUID faulting (no cpuid_fault in "
                          "/proc/cpuinfo); measure on an AVX2-only machine instead")
    if shutil.which(os.environ.get("CC", "cc")) is None:
        raise Unavailable("no C compiler: install one (apt-get install gcc) or set CC")


def build() -> Path:
    """The compiled shim, built once per source version."""
    check_supported()
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:12]
    lib = CACHE / f"hide_avx512-{digest}.so"
    if not lib.is_file():
        CACHE.mkdir(parents=True, exist_ok=True)
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        r = subprocess.run([os.environ.get("CC", "cc"), "-O2", "-shared", "-fPIC", "-o", str(tmp),
                            str(SOURCE)], capture_output=True, text=True)
        if r.returncode != 0:
            raise Unavailable(f"compiling {SOURCE.name} failed: {r.stderr.strip()[:300]}")
        tmp.replace(lib)
    return lib


def hidden() -> bool:
    """Whether this process runs under the shim."""
    return bool(os.environ.get(HIDDEN_FLAGS_ENV))


def env_with_shim(env: dict | None = None) -> dict:
    env = dict(os.environ if env is None else env)
    env["LD_PRELOAD"] = " ".join(filter(None, [str(build()), env.get("LD_PRELOAD", "")]))
    return env


def add_isa_option(ap) -> None:
    """The benches' `--isa native|avx2` option (argparse); call `rerun_hidden` with its value."""
    ap.add_argument("--isa", choices=("native", "avx2"), default="native",
                    help="avx2: the kernels of an AVX2-only CPU (ONNX Runtime's, numpy's, "
                         "faiss's), AVX-512/VNNI hidden from the run and its children")


def rerun_hidden(isa: str) -> None:
    """For a bench's `--isa`: 'native' does nothing; 'avx2' re-runs this script under the shim
    (returns at once when already under it); exits with one line where it cannot."""
    if isa == "native" or hidden():
        return
    try:
        env = env_with_shim()
    except Unavailable as e:
        sys.exit(f"--isa avx2: {e}")
    os.execve(sys.executable, [sys.executable, *sys.argv], env)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    try:
        env = env_with_shim()
    except Unavailable as e:
        print(f"hide_avx512: {e}", file=sys.stderr)
        return 3
    return subprocess.run(argv, env=env).returncode


if __name__ == "__main__":
    sys.exit(main())

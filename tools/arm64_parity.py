"""The bundle under an aarch64 Python on this x86 machine: `make test-arm64`.

    python tools/arm64_parity.py setup                 # the arm64 root, cached
    python tools/arm64_parity.py run BUNDLE OUT [--key PUB] [--cpu cortex-a76 ...]

`setup` builds an arm64 root from Debian's packages (mmdebstrap, variant extract: python3 and
the C++ runtime the wheels link, unpacked without running any arm64 maintainer script) in
.cache/arm64-root, and installs into it PyPI's aarch64 wheels of the edge runtime's
dependencies at the versions this venv has (so what differs is the platform, not a release).
pip runs here, with --platform, into a plain folder: an arm64 venv's ensurepip starts a
subprocess, which under user-mode emulation needs a binfmt_misc registration the host may not
have (this one has none). A second setup with the same versions does nothing.

`run` writes the x86 parity record of BUNDLE here (`proteus-edge selftest --parity-record`),
installs this checkout into the root (--no-deps: no torch), and runs `proteus-edge selftest
--parity` on a copy of the bundle inside the root, chrooted, through qemu-aarch64-static
(user-mode emulation, Debian's qemu-user-static) once per --cpu: the selftest's health check
(its latency under emulation is reported, not judged) and the comparison. OUT gets x86.json,
aarch64-CPU.json (each selftest report with its parity), aarch64-CPU.record.json (that
machine's record) and parity.json (the summary). Needs root (chroot); no binfmt_misc
registration is needed: the static qemu binary runs the interpreter itself.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO / ".cache" / "arm64-root"
SUITE = "bookworm"                     # python3.11, as the wheels' cp311 tag below
DEBS = ["python3", "libstdc++6", "libgcc-s1"]
# the edge runtime's dependencies (pyproject's base list, torch-free)
WHEELS = ["numpy", "onnxruntime", "opencv-python-headless", "mcap", "mcap-protobuf-support",
          "foxglove-schemas-protobuf", "protobuf", "pyserial", "pyyaml", "rich", "cryptography",
          "jsonschema", "threadpoolctl"]
PLATFORMS = ["manylinux_2_28_aarch64", "manylinux_2_17_aarch64", "manylinux2014_aarch64"]
QEMU = "/usr/bin/qemu-aarch64-static"


def fail(msg: str) -> None:
    print(f"arm64_parity: {msg}", file=sys.stderr)
    sys.exit(1)


def sh(*cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], check=True, **kw)


def pinned() -> list[str]:
    return [f"{name}=={metadata.version(name)}" for name in WHEELS]


def setup(root: Path = ROOT) -> Path:
    for tool, pkg in ((QEMU, "qemu-user-static"), ("/usr/bin/mmdebstrap", "mmdebstrap")):
        if not Path(tool).exists():
            fail(f"{tool} is missing (apt-get install {pkg})")
    if os.geteuid() != 0:
        fail("needs root (mmdebstrap and chroot)")
    want = hashlib.sha256(json.dumps([SUITE, DEBS, pinned(), PLATFORMS]).encode()).hexdigest()
    stamp = root / ".ready"
    if stamp.is_file() and stamp.read_text().strip() == want:
        return root
    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    sh("mmdebstrap", "--quiet", "--arch=arm64", "--variant=extract",
       "--include=" + ",".join(DEBS), SUITE, tmp)
    shutil.copy2(QEMU, tmp / "usr/bin/qemu-aarch64-static")
    sh(sys.executable, "-m", "pip", "install", "--quiet", "--no-cache-dir", "--target",
       tmp / "opt/deps", *[f"--platform={p}" for p in PLATFORMS], "--python-version=3.11",
       "--implementation=cp", "--abi=cp311", "--only-binary=:all:", *pinned())
    (tmp / ".ready").write_text(want + "\n")
    shutil.rmtree(root, ignore_errors=True)
    tmp.rename(root)
    print(f"arm64 root {root}: {SUITE} {' '.join(DEBS)} + {len(WHEELS)} aarch64 wheels "
          f"({time.monotonic() - t:.0f} s)")
    return root


def install_checkout(target: Path) -> None:
    """This checkout, without its dependencies (the root has the torch-free ones)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    # the venv's setuptools when it has one (no download), else pip's isolated build
    isolation = ["--no-build-isolation"] if importlib.util.find_spec("setuptools") else []
    with tempfile.TemporaryDirectory(prefix="proteus-arm64-") as tmp:
        # built from a copy: pip's in-tree build would leave build/ and egg-info here
        src = Path(tmp) / "src"
        shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
            ".git", ".venv", ".cache", "build", "demo-out", "*.egg-info", "__pycache__"))
        sh(sys.executable, "-m", "pip", "install", "--quiet", "--no-cache-dir", "--no-deps",
           *isolation, "--target", target, src, env=env, stdout=subprocess.DEVNULL)


def qemu_version() -> str:
    out = subprocess.run([QEMU, "--version"], capture_output=True, text=True).stdout
    return out.splitlines()[0].strip() if out else "qemu-aarch64-static"


def host_cpu() -> str:
    from proteus_edge.core.report import cpu_info

    return cpu_info()["model"]


def run(bundle: Path, out: Path, key: Path | None, cpus: list[str], root: Path = ROOT) -> dict:
    if not (root / ".ready").is_file():
        fail(f"no arm64 root in {root} (run: python tools/arm64_parity.py setup)")
    out.mkdir(parents=True, exist_ok=True)
    trust = ["--key", str(key)] if key else ["--allow-unsigned"]
    cli = [sys.executable, "-m", "proteus_edge.cli"]
    sh(*cli, "selftest", "--bundle", bundle, *trust, "--repeat", "3",
       "--parity-record", out / "x86.json", "--json", out / "x86-selftest.json",
       "--parity-label", f"{host_cpu()}, native")
    # one folder per run inside the root: runs side by side do not share files
    (root / "work").mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="run-", dir=root / "work"))
    try:
        return _run_in(root, work, bundle, out, key, cpus)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _run_in(root: Path, work: Path, bundle: Path, out: Path, key: Path | None,
            cpus: list[str]) -> dict:
    inside = "/" + work.relative_to(root).as_posix()       # the same folder, seen in the root
    install_checkout(work / "proteus")
    shutil.copytree(bundle, work / "bundle")
    shutil.copy2(out / "x86.json", work / "x86.json")
    if key:
        shutil.copy2(key, work / "key.pub")
    env = {"PATH": "/usr/bin:/bin", "HOME": "/work", "LANG": "C.UTF-8",
           "PYTHONPATH": f"{inside}/proteus:/opt/deps", "PYTHONNOUSERSITE": "1",
           "PYTHONDONTWRITEBYTECODE": "1", "PROTEUS_NO_PROGRESS": "1"}
    runs = []
    for cpu in cpus:
        label = f"{qemu_version()}, -cpu {cpu}, on {host_cpu()}"
        report = f"aarch64-{cpu}.json"
        t, cpu0 = time.monotonic(), resource.getrusage(resource.RUSAGE_CHILDREN)
        proc = subprocess.run(
            [shutil.which("chroot", path=os.environ.get("PATH", "") + ":/usr/sbin:/sbin") or
             "chroot", root, "/usr/bin/qemu-aarch64-static", "-cpu", cpu, "/usr/bin/python3",
             "-m", "proteus_edge.cli", "selftest", "--bundle", f"{inside}/bundle",
             *(["--key", f"{inside}/key.pub"] if key else ["--allow-unsigned"]),
             "--repeat", "1", "--ignore-latency", "--parity", f"{inside}/x86.json",
             "--parity-label", label, "--json", f"{inside}/{report}",
             "--parity-record", f"{inside}/{report[:-5]}.record.json"],
            env=env, capture_output=True, text=True)
        wall = time.monotonic() - t
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu_s = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
        print(proc.stdout, end="")
        # ONNX Runtime's cpuinfo cannot read /proc or /sys in the bare root and says so;
        # its kernels are chosen from the CPU's hwcaps, which qemu sets for -cpu
        noise = ("cpuinfo", "telemetry", "Unknown CPU vendor")
        err = [ln for ln in proc.stderr.splitlines() if not any(n in ln for n in noise)]
        if err:
            print("\n".join(err), file=sys.stderr)
        got = work / report
        if not got.is_file():
            fail(f"the aarch64 selftest ({cpu}) wrote no report (exit {proc.returncode})")
        shutil.copy2(got, out / report)
        shutil.copy2(work / f"{report[:-5]}.record.json", out)
        st = json.loads(got.read_text())
        runs.append({**(st["parity"] or {}), "cpu": cpu, "exit": proc.returncode,
                     "healthy": st["healthy"], "problems": st["problems"],
                     "wall_s": round(wall, 1), "cpu_s": round(cpu_s, 1),
                     "latency_p50_ms": st["latency_p50_ms"]})
    summary = {"bundle": str(bundle), "host_cpu": host_cpu(), "qemu": qemu_version(),
               "passed": all(r["exit"] == 0 and r.get("passed") for r in runs), "runs": runs}
    (out / "parity.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("setup")
    r = sub.add_parser("run")
    r.add_argument("bundle", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("--key", type=Path, help="the public key the bundle is signed with")
    # a Cortex-A72 (Raspberry Pi 4) has no dot-product instructions, a Cortex-A76 (Raspberry
    # Pi 5) has them: ONNX Runtime's int8 matrix kernels differ between the two
    r.add_argument("--cpu", action="append", help="qemu -cpu (default: cortex-a72, cortex-a76)")
    args = ap.parse_args()
    if args.cmd == "setup":
        setup()
        return 0
    summary = run(args.bundle.resolve(), args.out.resolve(),
                  args.key.resolve() if args.key else None,
                  args.cpu or ["cortex-a72", "cortex-a76"])
    for r in summary["runs"]:
        print(f"aarch64 ({r['cpu']}): {'OK' if r['exit'] == 0 else 'FAILED'} in {r['wall_s']} s "
              f"({r['cpu_s']} s of CPU)")
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

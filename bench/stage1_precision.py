"""Stage-1 latency at batch 1, fp32 vs int8 ONNX Runtime, one thread and two, per CPU kind, with
the accuracy each precision gives (from the bundle's export parity).

    python bench/stage1_precision.py [--bundle demo-out/bundle] [--models M] [--isa auto]
        [--json PATH]

The int8 model is the bundle's stage1.onnx, run with the kernels the runtime picks for it; the
fp32 one is exported from the models folder (default: the one `make demo` trained) into a
temporary directory. `--isa auto` (default) times this CPU as it is and, where it has AVX-512
and bench/hide_avx512.py works, also as an AVX2-only CPU; `native` or `avx2` one of them. Each
CPU kind runs in its own process (the kernels are chosen when ONNX Runtime loads), and the
processes take turns in blocks of runs, so every configuration sees the same machine load."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hide_avx512  # noqa: E402

BLOCK = 10          # runs per turn


def serve(fp32: Path, int8: Path, exact_int8: str, shape: list[int]) -> int:
    """Worker: first the CPU as this process sees it (JSON), then read "precision threads runs"
    lines and answer each with its times (ms, JSON)."""
    import onnxruntime as ort

    from proteus_edge.core.ort_session import session_options
    from proteus_edge.core.report import cpu_info

    print(json.dumps(cpu_info()), flush=True)

    exact = {"auto": None, "on": True, "off": False}[exact_int8]
    x = np.random.default_rng(0).random((1, 3, *shape), dtype=np.float32)
    sessions = {}
    for line in sys.stdin:
        precision, threads, runs = line.split()
        key = (precision, int(threads))
        if key not in sessions:
            sessions[key] = ort.InferenceSession(
                str(fp32 if precision == "fp32" else int8),
                session_options(int(threads), exact if precision == "int8" else None),
                providers=["CPUExecutionProvider"])
            for _ in range(5):
                sessions[key].run(None, {"image": x})
        t = []
        for _ in range(int(runs)):
            t0 = time.perf_counter()
            sessions[key].run(None, {"image": x})
            t.append((time.perf_counter() - t0) * 1e3)
        print(json.dumps(t), flush=True)
    return 0


def isas_for(choice: str) -> list[str]:
    if choice != "auto":
        return [choice]
    from proteus_edge.core.ort_session import cpu_flags

    if "avx512f" not in (cpu_flags() or set()):
        return ["native"]                   # an AVX2-only CPU (or not x86): native is all there is
    try:
        hide_avx512.build()
    except hide_avx512.Unavailable as e:
        print(f"stage1_precision: AVX2-only kernels not timed: {e}", file=sys.stderr)
        return ["native"]
    return ["native", "avx2"]


def start_worker(isa: str, fp32: Path, int8: Path, exact_int8: str, shape
                 ) -> tuple[subprocess.Popen, dict]:
    """(the worker process, the CPU report as it sees it)."""
    env = hide_avx512.env_with_shim() if isa == "avx2" else None
    worker = subprocess.Popen([sys.executable, __file__, "--worker", str(fp32), str(int8),
                               exact_int8, *map(str, shape)], env=env, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    return worker, _answer(worker)


def _answer(worker: subprocess.Popen):
    line = worker.stdout.readline()
    if not line:
        sys.exit(f"stage1_precision: a timing worker stopped (exit {worker.wait()})")
    return json.loads(line)


def ask(worker: subprocess.Popen, precision: str, threads: int, runs: int) -> list[float]:
    worker.stdin.write(f"{precision} {threads} {runs}\n")
    worker.stdin.flush()
    return _answer(worker)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, default=Path("demo-out/bundle"))
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--isa", choices=("auto", "native", "avx2"), default="auto",
                    help="which CPU kinds to time: this CPU, as an AVX2-only one, or both (auto)")
    ap.add_argument("--worker", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        fp32, int8, exact, h, w = args.worker
        return serve(Path(fp32), Path(int8), exact, [int(h), int(w)])
    manifest_path = args.bundle / "manifest.json"
    if not manifest_path.is_file():
        sys.exit(f"stage1_precision: {args.bundle} is not a bundle (run `make demo` first)")
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("precision") != "int8":
        sys.exit(f"stage1_precision: {args.bundle} is {manifest.get('precision')}, not int8")
    from proteus_edge.core.ort_session import exact_int8_for
    from proteus_edge.export.onnx_export import export_stage1
    from proteus_edge.model.stage1 import load_stage1

    crop = manifest["crop"]
    shape = [crop["height"], crop["width"]]
    exact = {None: "auto", True: "on", False: "off"}[exact_int8_for(manifest.get("quantization"))]
    isas = isas_for(args.isa)
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = export_stage1(load_stage1(args.models), Path(tmp) / "stage1.fp32.onnx", tuple(shape))
        int8 = args.bundle / "stage1.onnx"
        started = {isa: start_worker(isa, fp32, int8, exact, shape) for isa in isas}
        workers = {isa: w for isa, (w, _) in started.items()}
        times = {(isa, p, t): [] for isa in isas for p in ("fp32", "int8") for t in (1, 2)}
        for threads in (1, 2):
            for done in range(0, args.runs, BLOCK):   # turns: every configuration, a block each
                for isa in isas:
                    for precision in ("fp32", "int8"):
                        times[isa, precision, threads] += ask(
                            workers[isa], precision, threads, min(BLOCK, args.runs - done))
        for w in workers.values():
            w.stdin.close()
            w.wait()
        result = {"input": shape, "runs": args.runs, "int8_kernels_exact": exact, "by_isa": {}}
        for isa in isas:
            row = {}
            for threads in (1, 2):
                for precision in ("fp32", "int8"):
                    row[f"{precision}_ms_{threads}t"] = float(np.median(
                        times[isa, precision, threads]))
                row[f"speedup_{threads}t"] = row[f"fp32_ms_{threads}t"] / row[f"int8_ms_{threads}t"]
            result["by_isa"][isa] = {**row, "cpu": started[isa][1]}
        result["fp32_mb"] = fp32.stat().st_size / 2**20
    result["int8_mb"] = int8.stat().st_size / 2**20
    parity = manifest.get("parity", {})
    result["r1_fp32"] = parity.get("fp32", {}).get("r1")
    result["r1_int8"] = parity.get("int8", {}).get("r1")
    result["r5_fp32"] = parity.get("fp32", {}).get("r5")
    result["r5_int8"] = parity.get("int8", {}).get("r5")
    files = manifest["files"]
    result["bundle_mb"] = sum(f["size"] for f in files.values()) / 2**20
    result["map_mb_per_1000_crops"] = files["map.npz"]["size"] / 2**20 * 1000 / manifest["map"]["n"]
    export_report = args.bundle.parent / "export.json"
    if export_report.is_file():
        result["export_s"] = json.loads(export_report.read_text()).get("times", {}).get("total_s")
    from proteus_edge.core.report import git_commit
    for k, v in result.items():
        if k != "by_isa":
            print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
    print(f"{'cpu kind':34s} {'fp32 1t':>8} {'int8 1t':>8} {'x':>5} {'fp32 2t':>8} {'int8 2t':>8} "
          f"{'x':>5}  (ms, median of {args.runs})")
    for isa, row in result["by_isa"].items():
        cpu = row["cpu"]
        flags = set(cpu["flags"])
        kind = "AVX-512" if "avx512f" in flags else "AVX2" if cpu["avx2"] else cpu["machine"]
        kind = f"{isa} ({kind}{', VNNI' if flags & {'avx512_vnni', 'avx_vnni'} else ''})"
        print(f"{kind[:34]:34s} {row['fp32_ms_1t']:8.2f} {row['int8_ms_1t']:8.2f} "
              f"{row['speedup_1t']:5.2f} {row['fp32_ms_2t']:8.2f} {row['int8_ms_2t']:8.2f} "
              f"{row['speedup_2t']:5.2f}")
    print(f"cpu: {next(iter(result['by_isa'].values()))['cpu']['model']}")
    result |= git_commit(Path(__file__).resolve().parents[1])
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Stage-1 latency at batch 1, fp32 vs int8 ONNX Runtime, one thread and two, measured side by
side in one run, with the accuracy each precision gives (from the bundle's export parity).

    python bench/stage1_precision.py [--bundle demo-out/bundle] [--models M] [--isa avx2] [--json PATH]

The int8 model is the bundle's stage1.onnx; the fp32 one is exported from the models folder
(default: the one `make demo` trained) into a temporary directory."""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def time_session(path: Path, x: np.ndarray, threads: int, runs: int) -> float:
    from proteus_edge.export.quantize import session

    s = session(path, threads)
    for _ in range(5):
        s.run(None, {"image": x})
    t = []
    for _ in range(runs):
        t0 = time.perf_counter()
        s.run(None, {"image": x})
        t.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(t))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, default=Path("demo-out/bundle"))
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--isa", choices=("native", "avx2"), default="native",
                    help="avx2: the kernels of an AVX2-only CPU, AVX-512/VNNI hidden from the run")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from hide_avx512 import rerun_hidden
    rerun_hidden(args.isa)
    manifest_path = args.bundle / "manifest.json"
    if not manifest_path.is_file():
        sys.exit(f"stage1_precision: {args.bundle} is not a bundle (run `make demo` first)")
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("precision") != "int8":
        sys.exit(f"stage1_precision: {args.bundle} is {manifest.get('precision')}, not int8")
    from proteus_edge.export.onnx_export import export_stage1
    from proteus_edge.model.stage1 import load_stage1

    crop = manifest["crop"]
    x = np.random.default_rng(0).random((1, 3, crop["height"], crop["width"]), dtype=np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = export_stage1(load_stage1(args.models), Path(tmp) / "stage1.fp32.onnx",
                             (crop["height"], crop["width"]))
        int8 = args.bundle / "stage1.onnx"
        result = {"input": [crop["height"], crop["width"]], "runs": args.runs}
        # Interleaved so both precisions see the same machine load.
        for threads in (1, 2):
            result[f"fp32_ms_{threads}t"] = time_session(fp32, x, threads, args.runs)
            result[f"int8_ms_{threads}t"] = time_session(int8, x, threads, args.runs)
            result[f"speedup_{threads}t"] = result[f"fp32_ms_{threads}t"] / result[f"int8_ms_{threads}t"]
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
    from proteus_edge.core.report import cpu_info, git_commit
    for k, v in result.items():
        print(f"{k:24s} {v:.3f}" if isinstance(v, float) else f"{k:24s} {v}")
    result |= {"cpu": cpu_info(), **git_commit(Path(__file__).resolve().parents[1])}
    hidden = ", hidden: " + " ".join(result["cpu"]["hidden_flags"]) \
        if result["cpu"]["hidden_flags"] else ""
    print(f"{'cpu':24s} {result['cpu']['model']} ({' '.join(result['cpu']['flags'])}{hidden})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

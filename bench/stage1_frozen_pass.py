"""Stage-1 frozen pass (what `proteus-edge train` caches): torch vs ONNX Runtime, side by side.

    python bench/stage1_frozen_pass.py [--data .cache/vessel-demo-7] [--crops 64] [--batch 32]
                                       [--rounds 2] [--json PATH]

Times the frozen part of EfficientNet-Lite0 (stem + all blocks, normalization included, as
model/encode.py runs it with the default trainable_blocks = 0) on the same decoded survey
crops: torch as it was (NCHW, no_grad), torch with an explicit set_num_threads, torch
channels-last + inference_mode (the fallback), and ONNX Runtime (model/frozen_onnx.py, one
intra-op thread per core). Variants are interleaved round by round so each sees the same
machine load; each figure is the median over rounds. CPU seconds and the load average are
reported beside wall times (the machine is shared). Without the demo vessel, random images.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(".cache/vessel-demo-7"))
    ap.add_argument("--crops", type=int, default=64)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import torch

    from proteus_edge.model.data import crop_table, load_survey, load_view
    from proteus_edge.model.encode import SplitStage1, descriptors_features, to_tensor
    from proteus_edge.model.frozen_onnx import FrozenRunner, torch_frozen_acts
    from proteus_edge.model.stage1 import Stage1Model
    from proteus_edge.core.report import progress

    default_threads = torch.get_num_threads()
    result = {"size": args.size, "crops": args.crops, "batch": args.batch, "rounds": args.rounds,
              "cpu_count": os.cpu_count(), "torch_default_threads": default_threads}
    t0 = time.perf_counter()
    if (args.data / "survey").is_dir() or args.data.is_dir():
        ds = load_survey(args.data)
        all_views = crop_table(ds).views      # spread over the survey, every deck and yaw
        views = all_views[:: max(1, len(all_views) // args.crops)][:args.crops]
        x = to_tensor([load_view(ds, v, args.size) for v in views])
        result["data"] = str(args.data)
        result["decode_ms_per_crop"] = (time.perf_counter() - t0) * 1e3 / len(x)
    else:
        x = torch.rand(args.crops, 3, args.size, args.size)
        result["data"] = "random (no dataset at --data)"
    model = Stage1Model("efficientnet_lite0", input_size=args.size).eval()
    split = SplitStage1(model, 0)

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        runner = FrozenRunner(split, args.size, tmp)
        result["onnx_export_s"] = time.perf_counter() - t0
        if runner.backend != "onnxruntime":
            sys.exit("stage1_frozen_pass: the frozen part did not export to ONNX")

        def torch_plain(xb):
            with torch.no_grad():
                return split.frozen((xb - model.mean) / model.std)

        def torch_threads(xb):
            torch.set_num_threads(os.cpu_count() or 1)
            try:
                return torch_plain(xb)
            finally:
                torch.set_num_threads(default_threads)

        variants = {"torch": torch_plain, "torch_set_threads": torch_threads,
                    "torch_channels_last": lambda xb: torch_frozen_acts(split, xb),
                    "onnxruntime": runner}
        for fn in variants.values():          # warm-up (first-call allocations, ORT arenas)
            fn(x[:2])
        times = {k: [] for k in variants}
        outs = {}
        jobs = [(r, k) for r in range(args.rounds) for k in variants]
        for r, name in progress(jobs, total=len(jobs), description="frozen pass bench"):
            load0 = os.getloadavg()[0]
            w0, c0 = time.perf_counter(), time.process_time()
            out = torch.cat([variants[name](x[s:s + args.batch]) for s in range(0, len(x), args.batch)])
            times[name].append((time.perf_counter() - w0, time.process_time() - c0, load0))
            outs[name] = out
    ref = outs["torch"]
    d_ref, _ = descriptors_features(split, ref.half())
    for name, t in times.items():
        wall = float(np.median([a for a, _, _ in t]))
        result[name] = {"ms_per_crop": wall * 1e3 / len(x),
                        "cpu_s_per_crop": float(np.median([b for _, b, _ in t])) / len(x),
                        "load_avg_1m": float(np.mean([c for _, _, c in t])),
                        "max_abs_diff_vs_torch": float((outs[name] - ref).abs().max())}
        d, _ = descriptors_features(split, outs[name].half())
        result[name]["min_descriptor_cosine_vs_torch"] = float(
            ((d * d_ref).sum(1) / (np.linalg.norm(d, axis=1) * np.linalg.norm(d_ref, axis=1))).min())
    for name in ("torch", "torch_set_threads", "torch_channels_last"):
        result[f"speedup_onnxruntime_vs_{name}"] = (result[name]["ms_per_crop"]
                                                    / result["onnxruntime"]["ms_per_crop"])
    result["demo_survey_7380_crops_s"] = {k: result[k]["ms_per_crop"] * 7.38 for k in variants}
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`proteus-edge selftest --bundle B`: the health check a robot runs after a flash (and at boot).

Loads both models through the real runtime path (bundle verification, ONNX Runtime sessions,
map), localizes the recorded frames the bundle carries (`selftest/` in the manifest: for a
360° camera survey panoramas, cut into every retrieval view as its frames are; for a
perspective camera, and in older bundles, single crops) until stage 2 has its history, and
checks the result and the per-frame latency against the manifest's budget (export: the 5 Hz
frame period; a p99 over the manifest's target, 50 ms, is reported in the OK line and the
report, not failed). Exit 0 healthy, 1 unhealthy (the last line says why), 2 bad input.

`--parity-record FILE` writes this machine's parity record of the bundle; `--parity FILE`
compares this machine's with one written elsewhere (deploy/parity.py) and fails the check when
they differ: the bundle on an ARM64 board against the x86 machine that exported it."""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.edge.cli import add_trust_options

MAX_ERROR_M = 5.0          # a recorded survey frame must land near its own place


def register(sub) -> None:
    p = sub.add_parser("selftest", help="health check of an installed bundle (used by flash)")
    p.add_argument("--bundle", type=Path, required=True)
    add_trust_options(p)
    p.add_argument("--repeat", type=int, default=20, help="timed localizations (default 20)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="write the health report to PATH")
    p.add_argument("--parity", type=Path, metavar="RECORD",
                   help="compare this machine's descriptors, top-1 references and positions "
                        "with a parity record made elsewhere (--parity-record)")
    p.add_argument("--parity-record", type=Path, metavar="FILE",
                   help="write this machine's parity record of the bundle to FILE")
    p.add_argument("--parity-label", metavar="TEXT",
                   help="what this machine is, for the parity record (e.g. 'Raspberry Pi 5')")
    p.add_argument("--ignore-latency", action="store_true",
                   help="report the latency but do not fail on its budget (an emulator)")
    p.set_defaults(func=run_selftest)


def selftest(bundle_path: Path, key: Path | None = None, repeat: int = 20,
             threads: int = 1, trust_dir: Path | None = None,
             allow_unsigned: bool = False, parity: Path | None = None,
             parity_record: Path | None = None, parity_label: str | None = None,
             ignore_latency: bool = False) -> dict:
    from proteus_edge.core.bundle import load_bundle, trust_source
    from proteus_edge.edge.localizer import Localizer
    from proteus_edge.edge.sources import Frame
    from proteus_edge.core.xhz import read_image
    from proteus_edge.deploy import parity as par

    reference = par.read_record(parity) if parity is not None else None
    t0 = time.monotonic()
    bundle = load_bundle(bundle_path, trust_source(trust_dir, key), allow_unsigned)
    frames_meta = bundle.manifest.get("selftest") or []
    if not frames_meta:
        raise UserError(f"{bundle_path}: the manifest lists no selftest frames (re-export it)")
    # Recorded panoramas come from the survey, whose yaw 0 is the map's azimuth 0, whatever
    # mount yaw the robot's own camera has (crops: "kind" "crop", or absent in older bundles).
    panos = [f.get("kind") == "pano" for f in frames_meta]
    localizer = Localizer(bundle, threads=threads, pano_yaw_deg=0.0 if any(panos) else None)
    load_s = time.monotonic() - t0
    images = [read_image(bundle.file(f["image"])) for f in frames_meta]
    problems, estimates, latencies = [], [], []

    def frames(rnd: int) -> list:
        return [Frame(t_ns=int(meta["t_ms"]) * 1_000_000 + rnd, image=img,
                      kind="pano" if panos[k] else "perspective",
                      azimuth_deg=float(meta["azimuth_deg"]), seq=k)
                for k, (img, meta) in enumerate(zip(images, frames_meta))]

    # Round 0 is checked but not timed: its first calls pay ONNX Runtime's one-time allocations
    # and the remap tables of each view (computed on the first panorama), which the running
    # device pays once at start.
    for rnd in range(1 + max(1, repeat // len(images))):
        localizer.reset()
        for frame in frames(rnd):
            t = time.perf_counter()
            est = localizer.localize(frame)
            if rnd > 0:
                latencies.append((time.perf_counter() - t) * 1e3)
            if rnd == 0:
                estimates.append(est)
    last, meta = estimates[-1], frames_meta[-1]
    error = math.hypot(last.x - meta["x"], last.y - meta["y"])
    if not all(math.isfinite(e.x) and math.isfinite(e.y) for e in estimates):
        problems.append("non-finite position")
    # The machinery must work end to end: stage 2 ran on the last frame (its history full).
    # A low confidence ("coarse" after stage 2) is the model's business, not a broken install.
    if not last.stage2_ran or last.status == "lost":
        problems.append(f"last recorded frame gave status {last.status} (stage 2 did not run)")
    if error > MAX_ERROR_M:
        problems.append(f"recorded frame localized {error:.1f} m from where it was taken")
    if last.deck != meta["deck"]:
        problems.append(f"deck {last.deck} instead of {meta['deck']}")
    budget = float(bundle.manifest.get("latency_budget_ms") or math.inf)
    p99 = float(np.percentile(latencies, 99))
    target = float(bundle.manifest.get("latency_target_ms") or budget)
    if p99 > budget and not ignore_latency:
        problems.append(f"localize p99 {p99:.1f} ms over the {budget:.0f} ms budget on "
                        f"{threads} thread{'s' if threads > 1 else ''}")
    record = comparison = None
    if parity is not None or parity_record is not None:
        record = par.record(localizer, frames(0), frames_meta, parity_label)
    if parity_record is not None:
        write_json(parity_record, record)
    if reference is not None:
        comparison = par.compare(reference, record)
        problems += [f"parity with {comparison['reference_platform']['machine']}: {p}"
                     for p in comparison["problems"]]
    return {"bundle": str(bundle_path), "release": bundle.id, "healthy": not problems,
            "problems": problems, "load_s": round(load_s, 3), "error_m": error,
            "status": last.status, "deck": last.deck, "latency_p50_ms": float(np.median(latencies)),
            "latency_p99_ms": p99, "latency_budget_ms": budget, "latency_target_ms": target,
            "over_target": p99 > target, "timed_frames": len(latencies),
            # what was exercised: the crops the last frame was retrieved with
            "views": last.views, "threads": int(threads), "trust": bundle.trust,
            "parity": comparison}


def run_selftest(args) -> int:
    report = selftest(args.bundle, args.key, args.repeat, args.threads, args.trust_dir,
                      args.allow_unsigned, args.parity, args.parity_record, args.parity_label,
                      args.ignore_latency)
    write_json(args.json, report)
    if report["healthy"]:
        path = "panorama, %d views" % report["views"] if report["views"] > 1 else "one crop"
        print(f"selftest OK: release {report['release']} ({path}), "
              f"error {report['error_m']:.2f} m, "
              f"localize p99 {report['latency_p99_ms']:.1f} ms on {report['threads']} "
              f"thread{'s' if report['threads'] > 1 else ''} "
              f"(budget {report['latency_budget_ms']:.0f} ms"
              + (f"; over the {report['latency_target_ms']:.0f} ms target" if report["over_target"]
                 else "") + ")")
        if report["parity"] is not None:
            print(parity_line(report["parity"]))
        return 0
    print(f"selftest FAILED: {'; '.join(report['problems'])}", file=sys.stderr)
    return 1


def parity_line(c: dict) -> str:
    ref, here = c["reference_platform"], c["platform"]
    return (f"parity {here['machine']} vs {ref['machine']}: {'OK' if c['passed'] else 'FAILED'}, "
            f"descriptor cosine min {c['descriptor_cos_min']:.6f} ({c['descriptors']} "
            f"descriptors), top-1 {c['top1_agree']}/{c['top1_total']}, position diff max "
            f"{c['position_diff_m_max'] * 1000:.2f} mm")

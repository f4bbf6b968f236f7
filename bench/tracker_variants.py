"""Tracker variants side by side on one trained vessel, without retraining: each protocol's
queries are prepared once (`model.evaluate.prepare`) and walked with every variant.

    python bench/tracker_variants.py --data VESSEL --models MODELS
        [--variants 'name={"deck_switch_frames": 3}' ...] [--protocols closed-loop:val,separate-run]
        [--cache .cache/model] [--json PATH]

A variant is `name=JSON` with core.tracker.TrackerConfig overrides (`default` is added first).
Compare variants on development vessels only (docs/experiments.md, "Selection protocol"): the
survey's val split walked in closed loop and the inspection runs (separate-run). Per variant and
protocol: deck right, wrong-deck frames, stage-2 mean over decks, the tracker's reference walked
alone, and the frames sent "ok" (share, worst error, on a wrong deck).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import cpu_info, git_commit, write_json
from proteus_edge.core.tracker import TrackerConfig


def parse_variant(text: str) -> tuple[str, dict]:
    name, eq, body = text.partition("=")
    try:
        over = json.loads(body) if eq else None
    except json.JSONDecodeError as exc:
        raise UserError(f"--variants {text!r}: not JSON after '=' ({exc.msg})") from None
    if not name or not isinstance(over, dict):
        raise UserError(f"--variants {text!r}: give name={{\"field\": value, ...}}")
    fields = {f.name for f in dataclasses.fields(TrackerConfig)}
    unknown = sorted(set(over) - fields)
    if unknown:
        raise UserError(f"--variants {name}: {unknown[0]!r} is no TrackerConfig field")
    return name, over


def parse_protocols(text: str) -> list[tuple[str, str]]:
    out = []
    for item in text.split(","):
        protocol, _, split = item.strip().partition(":")
        if protocol == "closed-loop" and split in ("", "val", "test"):
            out.append((protocol, split or "val"))
        elif protocol == "separate-run" and split in ("", "test"):
            out.append((protocol, "test"))
        else:
            raise UserError(f"--protocols {item!r}: closed-loop[:val|test] or separate-run")
    return out


def figures(report: dict) -> dict:
    mean = report["mean_over_decks"]
    ok = report.get("status_ok") or {}
    return {"deck_right_pct": report["deck_right"], "wrong_deck_frames": report["n_wrong_deck"],
            "stage2_mean_m": mean["stage2_mean"], "own_ref_mean_m": mean.get("own_ref_mean"),
            "ok_share": ok.get("share"), "ok_max_m": ok.get("max_m"),
            "ok_wrong_deck": ok.get("n_wrong_deck")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the vessel (sim output)")
    ap.add_argument("--models", type=Path, required=True, help="its trained models folder")
    ap.add_argument("--variants", nargs="*", default=[], help='name={"field": value}')
    ap.add_argument("--protocols", default="closed-loop:val,separate-run")
    ap.add_argument("--cache", type=Path, default=Path(".cache") / "model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    try:
        variants = [("default", {})] + [parse_variant(v) for v in args.variants]
        protocols = parse_protocols(args.protocols)
        from proteus_edge.model.evaluate import prepare, score_prepared

        cpu, commit = cpu_info(), git_commit()
        print(f"CPU: {cpu['model']}; commit {commit['commit'] or 'unknown'}", flush=True)
        rows = []
        for protocol, split in protocols:
            print(f"preparing {protocol} ({split}) …", flush=True)
            prep = prepare(args.data, args.models, protocol, args.cache, split)
            for name, over in variants:
                cfg = dataclasses.replace(TrackerConfig(), **over)
                f = figures(score_prepared(prep, cfg))
                rows.append({"variant": name, "overrides": over, "protocol": protocol,
                             "split": split, **f})
                fmt = lambda v, d=3: "–" if v is None else f"{v:.{d}f}"
                print(f"{name:>16} {protocol}:{split}  deck right {f['deck_right_pct']:.1f} % "
                      f"({f['wrong_deck_frames']} wrong)  stage 2 {fmt(f['stage2_mean_m'])} m  "
                      f"reference {fmt(f['own_ref_mean_m'])} m  ok {fmt(f['ok_share'], 2)} "
                      f"max {fmt(f['ok_max_m'], 2)} m, {f['ok_wrong_deck']} on a wrong deck",
                      flush=True)
    except UserError as exc:
        print(f"tracker_variants: error: {exc}", file=sys.stderr)
        return 2
    write_json(args.json, {"data": str(args.data), "models": str(args.models), "cpu": cpu,
                           **commit, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

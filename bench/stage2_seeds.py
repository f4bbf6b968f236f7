"""Stage-2 variants over several training seeds, side by side: the paper's ablations and the
training options, each trained on one shared stage 1 and scored under `xhz` and `closed-loop`.

    python bench/stage2_seeds.py [--data .cache/vessel-demo-7] [--models .cache/models-demo-7]
        [--variants full,geo,loc,azi] [--seeds 3] [--epochs 3] [--json PATH]

One seed's stage-2 figure moves by tens of percent on the demo vessel (208 test queries, a
3-epoch CPU schedule), so an ordering of variants is only read from means over seeds. A
variant is an ablation name (geo, loc, azi), `full`, or `name=JSON` with stage-2 config
overrides, e.g. `rollout={"history": "rollout"}` or `single={"view_offsets": [0]}` (the
retrieval views: each variant is trained and scored with its own). A "tracker" key holds
edge.tracker.TrackerConfig overrides for the scored closed-loop walks instead (training's
rollouts keep the defaults), e.g. `nogate={"tracker": {"ref_gate_m": 0.0}}`. The stage-1
model of --models is used as it is (its features through the frozen-activation cache). Closed
loop is scored on the test split and, as `closed-loop-val`, on the val split (where defaults
are chosen), each also split into the frames the survey mapped and the others
(`stage2_on_map`, `stage2_off_map`: the eval's `coverage`; a third of the demo's val frames lie
off the map and carry most of its error, against 16 of 208 test frames). The column closed/xhz is the closed-loop over xhz ratio of
stage 2 (the models' target: at most 1.25). xhz hands stage 2 the raw top-1, the closed loop the
tracker's choice (its reference gate), so the last column sets the closed loop beside the same
walk with the true positions as the tracker's history (`closed-loop-true-history`): how much
stage 2 loses to its own history, like for like. The JSON summary gives mean, median, min and
max over the seeds: one seed that lands far off moves the mean of a few seeds.
`paired_with_first` compares each variant with the first one seed by seed (mean difference, and
on how many seeds it is lower; val on the map too) and counts the seeds whose closed loop is
below the tracker's reference walked alone.
`--keep DIR` writes each trained variant and seed as a models folder (DIR/NAME-seedK, stage 1
copied from --models, no confidence model) that `proteus-edge eval` and scratch probes can load
without training again."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ABLATIONS = ("geo", "loc", "azi")


def parse_variant(text: str) -> tuple[str, dict]:
    if "=" in text:
        name, cfg = text.split("=", 1)
        return name, json.loads(cfg)
    if text == "full":
        return text, {}
    if text in ABLATIONS:
        return f"w/o {text}", {"ablate": text}
    raise SystemExit(f"stage2_seeds: unknown variant {text!r} (full, geo, loc, azi or name=JSON)")


def spread(v: np.ndarray) -> dict:
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()),
            "max": float(v.max())}


def keep_models(root: Path, name: str, stage1_dir: Path, model, norm, rep: dict) -> Path:
    """A models folder for one trained variant: stage 1 as it is, stage 2 as trained."""
    from proteus_edge.model.stage2 import save_stage2
    from proteus_edge.model.train import copy_stage1

    out = root / name.replace("/", "_").replace(" ", "_")
    out.mkdir(parents=True, exist_ok=True)
    copy_stage1(stage1_dir, out)
    save_stage2(model, out, norm.to_dict(),
                {"view_offsets": [int(v) for v in rep["cfg"]["view_offsets"]]})
    return out


# (label, protocol, figure): stage 2's mean under each protocol, and on the val frames the
# survey mapped (the val split's off-map stretches carry most of its closed-loop error)
PAIRED = (("xhz", "xhz", "stage2_mean"), ("closed-loop", "closed-loop", "stage2_mean"),
          ("closed-loop-val", "closed-loop-val", "stage2_mean"),
          ("closed-loop-val-on-map", "closed-loop-val", "stage2_on_map"))


def paired_with_first(runs: list[dict], names: list[str]) -> dict:
    """Each variant against the first, seed by seed (the same seed initializes and draws the
    same way): mean difference and on how many seeds it is lower, per figure. Also, per
    variant, on how many seeds stage 2's closed loop is below the tracker's reference."""
    by = {(r["variant"], r["seed"]): r for r in runs}
    seeds = sorted({r["seed"] for r in runs})
    out = {}
    for name in names:
        closed = [by[(name, k)]["closed-loop"] for k in seeds]
        entry = {"below_reference": sum(c["stage2_mean"] < c["own_ref_mean"] for c in closed
                                        if "own_ref_mean" in c)}
        if name != names[0]:
            for label, protocol, figure in PAIRED:
                d = np.array([by[(name, k)][protocol].get(figure, np.nan)
                              - by[(names[0], k)][protocol].get(figure, np.nan) for k in seeds])
                entry[label] = {"mean_diff": float(d.mean()), "lower_on": int((d < 0).sum())}
        out[name] = entry
    return out


def on_off_map(summary: dict) -> dict:
    """Stage 2's mean error over the frames the survey mapped and over the others."""
    c = summary["coverage"]
    both = {"stage2_on_map": c["on_map_mean"]["stage2"],
            "stage2_off_map": c["off_map_mean"]["stage2"]}
    return {k: v for k, v in both.items() if v is not None}     # None: no such frame


def split_variants(text: str) -> list[str]:
    """Split on the commas that are not inside a JSON object or list."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch in "{[") - (ch in "}]")
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return parts + [cur]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(".cache/vessel-demo-7"))
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--variants", default="full,geo,loc,azi", help="comma-separated")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=3,
                    help="stage-2 epochs for variants that do not set their own")
    ap.add_argument("--cache", type=Path, default=None, help="frozen-activation cache")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--keep", type=Path, help="write each variant and seed as a models folder here")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not (args.models / "stage1.json").is_file():
        sys.exit(f"stage2_seeds: {args.models} has no stage 1 (run `make demo` or "
                 "`proteus-edge train` first)")
    variants = [parse_variant(p) for p in split_variants(args.variants)]

    import torch

    torch.set_num_threads(args.threads)
    from proteus_edge.core.ship import CoordNorm
    from proteus_edge.core.tracker import TrackerConfig
    from proteus_edge.model import evaluate as E
    from proteus_edge.model.data import crop_table, load_survey
    from proteus_edge.model.encode import DEFAULT_CACHE
    from proteus_edge.model.stage2 import read_stage2_config
    from proteus_edge.model.encode import survey_features
    from proteus_edge.model.train_stage2 import train_stage2
    from proteus_edge.core.report import progress, write_json

    ds = load_survey(args.data)
    table = crop_table(ds)
    desc, feats = survey_features(args.models, ds, table, args.cache or DEFAULT_CACHE)
    norm = CoordNorm.from_dict(read_stage2_config(args.models)["coord_norm"])   # as trained
    queries = {}        # per retrieval views
    runs = []
    jobs = [(name, cfg, seed) for name, cfg in variants for seed in range(args.seeds)]
    for name, cfg, seed in progress(jobs, total=len(jobs), description="stage-2 variants"):
        t0 = time.time()
        cfg = dict(cfg)
        tracker = TrackerConfig(**cfg.pop("tracker", {}))
        model, rep = train_stage2(table, desc, feats, norm,
                                  {"epochs": args.epochs} | cfg | {"seed": seed}, log=lambda *a: None)
        row = {"variant": name, "seed": seed, "train_s": round(time.time() - t0, 1),
               "best_epoch": rep["best_epoch"]}
        if args.keep is not None:
            row["models"] = str(keep_models(args.keep, f"{name}-seed{seed}", args.models, model,
                                            norm, rep))
        runner = E.Stage2Runner.from_model(model, norm)
        views = tuple(rep["cfg"]["view_offsets"])
        if views not in queries:
            queries[views] = {split: E.survey_queries(table, desc, feats, split, views)
                              for split in ("test", "val")}
        Q = queries[views]["test"]
        row["view_offsets"] = list(views)
        for protocol in ("xhz", "closed-loop"):
            s, _ = E.score(protocol, table, feats, runner, Q, tracker)
            m = s["mean_over_decks"]
            row[protocol] = {k: m[k] for k in ("stage1_mean", "stage2_mean", "stage2_p90",
                                               "pinit_mean", "extrap_mean", "own_pinit_mean",
                                               "own_extrap_mean", "own_ref_mean") if k in m}
            if protocol == "closed-loop":
                row[protocol]["last_first"] = s["over_time"]["stage2"]["ratio_last_first"]
                row[protocol] |= on_off_map(s)
        s, _ = E.score("closed-loop", table, feats, runner, queries[views]["val"], tracker,
                       own_track_baselines=False)
        row["closed-loop-val"] = {"stage2_mean": s["mean_over_decks"]["stage2_mean"]} \
            | on_off_map(s)
        row["ratio_closed_loop_xhz"] = row["closed-loop"]["stage2_mean"] / row["xhz"]["stage2_mean"]
        s, _ = E.score("closed-loop", table, feats, runner, Q, tracker, own_track_baselines=False,
                       true_history=True)
        row["closed-loop-true-history"] = {"stage2_mean": s["mean_over_decks"]["stage2_mean"]}
        row["ratio_closed_loop_true_history"] = \
            row["closed-loop"]["stage2_mean"] / row["closed-loop-true-history"]["stage2_mean"]
        runs.append(row)

    summary = {}
    for name, _ in variants:
        rows = [r for r in runs if r["variant"] == name]
        entry = {}
        for protocol in ("xhz", "closed-loop", "closed-loop-val", "closed-loop-true-history"):
            for key in rows[0][protocol]:
                v = np.array([r[protocol][key] for r in rows])
                entry[f"{protocol}/{key}"] = spread(v)
        for ratio in ("ratio_closed_loop_xhz", "ratio_closed_loop_true_history"):
            entry[ratio] = spread(np.array([r[ratio] for r in rows]))
        summary[name] = entry
    print(f"{'variant':16s} {'xhz stage-2':>20s} {'closed-loop stage-2':>22s} "
          f"{'closed-loop p_init':>20s} {'own-track p_init':>20s} {'val closed-loop':>20s} "
          f"{'closed/xhz':>20s} {'closed/true-history':>20s}   "
          f"(mean over {args.seeds} seeds [min, max], metres)")
    for name, e in summary.items():
        cell = lambda k: f"{e[k]['mean']:.3f} [{e[k]['min']:.2f}, {e[k]['max']:.2f}]"
        print(f"{name:16s} {cell('xhz/stage2_mean'):>20s} {cell('closed-loop/stage2_mean'):>22s} "
              f"{cell('closed-loop/pinit_mean'):>20s} {cell('closed-loop/own_pinit_mean'):>20s} "
              f"{cell('closed-loop-val/stage2_mean'):>20s} {cell('ratio_closed_loop_xhz'):>20s} "
              f"{cell('ratio_closed_loop_true_history'):>20s}")
        med = lambda k: f"{e[k]['median']:.3f}"
        print(f"{'  median':16s} {med('xhz/stage2_mean'):>20s} "
              f"{med('closed-loop/stage2_mean'):>22s} {med('closed-loop/pinit_mean'):>20s} "
              f"{med('closed-loop/own_pinit_mean'):>20s} {med('closed-loop-val/stage2_mean'):>20s} "
              f"{med('ratio_closed_loop_xhz'):>20s} {med('ratio_closed_loop_true_history'):>20s}")
    names = [name for name, _ in variants]
    paired = paired_with_first(runs, names)
    n = args.seeds
    for name in names:
        e = paired[name]
        line = (f"{name:16s} closed loop below the tracker's reference on "
                f"{e['below_reference']} of {n} seeds")
        if name != names[0]:
            line += "; against " + names[0] + ", seed by seed: " + ", ".join(
                f"{label} {e[label]['mean_diff']:+.3f} m (lower on {e[label]['lower_on']} of {n})"
                for label, _, _ in PAIRED)
        print(line)
    write_json(args.json, {"data": str(args.data), "models": str(args.models),
                           "epochs": args.epochs, "seeds": args.seeds, "runs": runs,
                           "summary": summary, "paired_with_first": paired})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

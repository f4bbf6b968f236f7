"""How much of stage 1's failure is the vessel's look-alikes: for the yaw-0 queries of the
survey's val and test splits (the eval protocols' queries and databases, retrieving with the
models folder's views, or `--views`), where the top-1 reference lands and how much more similar
it is than the best map crop at the true place.

    python bench/lookalike.py [--data .cache/vessel-demo-7] [--models .cache/models-demo-7]
        [--views 0,180] [--json PATH]

Per split, pooled over the decks (eval's R@1 is the mean over decks):
- the share of queries whose top-1 is right (<= 0.5 m, the recall radius), on the same deck
  0.5-12 m away (the corridors repeat a 3 m door module), farther on the same deck, or on
  another deck (L1-L3 share one floor plan);
- a histogram of those same-deck distances in 1 m bins;
- the similarity gap of a wrong top-1: its cosine minus the best cosine of a map crop within
  0.5 m of the truth on its deck, beside (for scale) the top-1 minus the fifth-best cosine.
A gap near zero means the descriptor cannot tell the place from its look-alike: only the track
(the previous estimates) can.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from proteus_edge.model.metrics import POSITIVE_RADIUS_M as RIGHT_M, l2_normalize
NEAR_M = 12.0       # "a few modules away" on the same deck


def lookalike_summary(q_xy, q_deck, db_xy, db_deck, sims_all) -> dict:
    """`sims_all`: [n_query, n_db] cosines. Returns the shares, the histogram and the gaps."""
    top1 = np.argmax(sims_all, axis=1)
    err = np.hypot(*(db_xy[top1] - q_xy).T)
    same = db_deck[top1] == q_deck
    right = same & (err <= RIGHT_M)
    near = same & (err > RIGHT_M) & (err <= NEAR_M)
    far = same & (err > NEAR_M)
    at_truth = (np.hypot(*(db_xy[None] - q_xy[:, None]).transpose(2, 0, 1)) <= RIGHT_M) & \
        (db_deck[None] == q_deck[:, None])
    has_truth = at_truth.any(axis=1)
    best_true = np.where(at_truth, sims_all, -np.inf).max(axis=1)
    gap = (sims_all[np.arange(len(top1)), top1] - best_true)[has_truth & ~right]
    # for scale: how far the fifth-best crop's cosine lies below the top-1's
    spread = np.diff(np.sort(sims_all, axis=1)[:, [-5, -1]], axis=1)[:, 0]
    bins = np.arange(0.0, NEAR_M + 1.0, 1.0)
    hist, _ = np.histogram(err[near], bins=bins)
    share = lambda m: round(100.0 * float(m.mean()), 1) if len(m) else float("nan")
    q = (lambda p: round(float(np.quantile(gap, p)), 4)) if len(gap) else (lambda p: None)
    return {
        "n": int(len(top1)),
        "top1_right_pct": share(right),
        "top1_same_deck_near_pct": share(near),
        "top1_same_deck_far_pct": share(far),
        "top1_other_deck_pct": share(~same),
        "same_deck_near_hist_m": {f"{int(a)}-{int(a) + 1}": int(h)
                                  for a, h in zip(bins[:-1], hist)},
        "wrong_with_truth_in_map": int(len(gap)),
        "gap_median": q(0.5), "gap_p90": q(0.9),
        "top1_minus_top5_median": round(float(np.median(spread)), 4),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path(".cache/vessel-demo-7"))
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--cache", type=Path, default=None, help="frozen-activation cache")
    ap.add_argument("--views", help="retrieval view offsets, e.g. 0 (the single crop) or 0,180 "
                                    "(default: the models folder's)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not (args.models / "stage1.json").is_file():
        sys.exit(f"lookalike: {args.models} has no stage 1 (run `make demo` or "
                 "`proteus-edge train` first)")
    from proteus_edge.model import evaluate as E
    from proteus_edge.model.data import crop_table, load_survey
    from proteus_edge.model.encode import DEFAULT_CACHE
    from proteus_edge.model.stage2 import read_stage2_config, view_offsets
    from proteus_edge.model.encode import survey_features
    from proteus_edge.core.report import write_json
    from proteus_edge.core.views import parse_offsets

    try:
        views = parse_offsets(args.views) if args.views else \
            view_offsets(read_stage2_config(args.models))
    except ValueError as exc:
        sys.exit(f"lookalike: {exc}")

    ds = load_survey(args.data)
    table = crop_table(ds)
    desc, feats = survey_features(args.models, ds, table, args.cache or DEFAULT_CACHE)
    report = {"data": str(args.data), "models": str(args.models), "view_offsets": list(views),
              "splits": {}}
    print(f"retrieval views: {list(views)}")
    for split in ("val", "test"):
        Q = E.survey_queries(table, desc, feats, split, views)
        s = lookalike_summary(Q["q_xy"], Q["q_deck"], Q["db_xy"], Q["db_deck"],
                              l2_normalize(Q["q_desc"]) @ l2_normalize(Q["db_desc"]).T)
        report["splits"][split] = s
        print(f"{split}: n {s['n']}  top-1 right {s['top1_right_pct']} %, same deck "
              f"0.5-{NEAR_M:.0f} m {s['top1_same_deck_near_pct']} %, farther "
              f"{s['top1_same_deck_far_pct']} %, other deck {s['top1_other_deck_pct']} %")
        print(f"  same-deck distances (1 m bins): {list(s['same_deck_near_hist_m'].values())}")
        print(f"  wrong top-1 with the true place in the map: {s['wrong_with_truth_in_map']}, "
              f"similarity gap median {s['gap_median']}, p90 {s['gap_p90']} (top-1 minus "
              f"fifth-best cosine, median over all queries: {s['top1_minus_top5_median']})")
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""model.targets checks the accuracy targets on eval reports, with paired block-bootstrap
intervals built from the reports' per-query errors."""
from __future__ import annotations

import numpy as np

from proteus_edge.model import metrics, targets


def report(errors: dict, deck, seq, order, protocol: str) -> dict:
    """An eval report as `proteus-edge eval` writes it, from per-query errors."""
    deck = np.asarray(deck)
    decks = {}
    for d in sorted(set(deck.tolist())):
        sel = deck == d
        decks[d] = {"n": int(sel.sum())} | {
            f"{k}_{s}": f(np.asarray(v)[sel]) for k, v in errors.items()
            for s, f in (("mean", np.mean), ("p90", lambda a: np.quantile(a, 0.9)))}
    mean = {k: float(np.mean([e[k] for e in decks.values()])) for k in next(iter(decks.values()))}
    return {"protocol": protocol, "decks": decks, "mean_over_decks": mean,
            "per_query": {"deck": list(deck), "seq": list(seq), "order": [int(o) for o in order],
                          "errors_m": {k: list(map(float, v)) for k, v in errors.items()}}}


def walk(n=240, seed=0):
    rng = np.random.default_rng(seed)
    deck = np.repeat(["L1", "L2"], n // 2)
    seq = np.repeat(["s1", "s2"], n // 2)
    order = np.tile(np.arange(n // 2), 2)
    return rng, deck, seq, order


def test_clear_results_are_decided_and_a_close_one_is_not():
    rng, deck, seq, order = walk()
    n = len(deck)
    stage1 = rng.exponential(2.0, n)
    xhz_s2 = rng.exponential(0.4, n)
    xhz = report({"stage1": stage1, "stage2": xhz_s2}, deck, seq, order, "xhz")
    # the closed loop is the same walk: 1.26 times xhz's error frame by frame plus noise
    closed_s2 = 1.26 * xhz_s2 + rng.normal(0, 0.05, n).clip(-0.1, 0.1)
    closed = report({"stage1": stage1, "stage2": closed_s2, "own_ref": closed_s2 + 0.5},
                    deck, seq, order, "closed-loop")
    closed["over_time"] = {"stage2": {"ratio_last_first": 0.8}}
    rows = {r["target"]: r for r in targets.check({"xhz": xhz, "closed-loop": closed})}
    gain = rows["xhz: stage-2 mean / stage-1 mean"]
    assert gain["met"] and gain["decided"] and gain["interval"][1] < 0.4
    ratio = rows["closed-loop stage-2 mean / xhz stage-2 mean"]
    assert not ratio["met"] and ratio["decided"] is False        # 1.26 against 1.25: noise
    assert ratio["interval"][0] < 1.25 < ratio["interval"][1]
    ref = rows["closed-loop: stage 2 − the tracker's reference walked alone"]
    assert ref["met"] and ref["decided"] and ref["value"] < 0
    assert rows["closed-loop: last-quarter / first-quarter mean"]["met"]
    md = targets.markdown(list(rows.values()))
    assert "missed (interval spans the limit)" in md and "| met |" in md


def test_protocols_are_paired_by_frame_not_by_position():
    rng, deck, seq, order = walk()
    n = len(deck)
    xhz_s2 = rng.exponential(0.4, n)
    closed_s2 = 2.0 * xhz_s2                      # exactly twice, frame by frame
    xhz = report({"stage1": xhz_s2 * 5, "stage2": xhz_s2}, deck, seq, order, "xhz")
    perm = rng.permutation(n)                     # the other report lists its frames shuffled
    closed = report({"stage1": xhz_s2[perm], "stage2": closed_s2[perm]}, deck[perm], seq[perm],
                    order[perm], "closed-loop")
    row = next(r for r in targets.check({"xhz": xhz, "closed-loop": closed})
               if r["target"].startswith("closed-loop stage-2 mean"))
    # paired frame by frame, every resample gives 2.0; paired by position it would scatter
    assert abs(row["value"] - 2.0) < 1e-9
    assert abs(row["interval"][0] - 2.0) < 1e-9 and abs(row["interval"][1] - 2.0) < 1e-9


def test_reports_without_per_query_errors_give_no_interval():
    rng, deck, seq, order = walk()
    xhz = report({"stage1": rng.exponential(2.0, len(deck)),
                  "stage2": rng.exponential(0.4, len(deck))}, deck, seq, order, "xhz")
    del xhz["per_query"]
    rows = targets.check({"xhz": xhz})
    assert rows and all(r["interval"] is None and r["decided"] is None for r in rows)
    assert "| – |" in targets.markdown(rows)
    # the mean of the per-deck means: (0.5 + 3) / 2
    assert metrics.mean_over_decks(np.arange(4.0), [np.array([0, 1]), np.array([3])]) == 1.75

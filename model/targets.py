"""The models' accuracy targets checked on one set of `proteus-edge eval` reports (the demo's
xhz, closed-loop and separate-run JSONs), each with a 90 % block-bootstrap interval where the
reports' per-query errors allow one, so a reader can tell a miss from the noise of a small
test split. numpy only (the demo report imports it).

An interval resamples the test queries (blocks of consecutive frames, within each deck) for
one trained model: it says how much the figure would move on another walk of the same vessel,
not how much it moves with another training seed (bench/stage2_seeds.py measures that).
"""
from __future__ import annotations

import numpy as np

from proteus_edge.model import metrics

XHZ_GAIN = 0.4            # stage-2 mean at most this times stage 1's (the paper: -61 %)
P90_SLACK_M = 0.05        # stage-2 p90 at most stage 1's + this, on every deck
CLOSED_LOOP_RATIO = 1.25  # closed-loop stage-2 mean at most this times the xhz protocol's
DRIFT_RATIO = 1.5         # last-quarter mean at most this times the first quarter's
BASELINES = {"extrap": "extrapolation on stage 2's track", "pinit": "p_init on stage 2's track",
             "own_extrap": "extrapolation walked alone", "own_pinit": "p_init walked alone",
             "own_ref": "the tracker's reference walked alone"}


def _queries(report: dict | None):
    """(deck, seq, order, {name: errors}) of a report's per-query block, or None."""
    pq = (report or {}).get("per_query")
    if not pq:
        return None
    return (np.asarray(pq["deck"]), np.asarray(pq["seq"]), np.asarray(pq["order"]),
            {k: np.asarray(v, np.float64) for k, v in pq["errors_m"].items()})


def _paired(a: dict | None, b: dict | None):
    """Two reports' queries matched by (sequence, order): the same frames under two protocols.
    Returns (deck, seq, order, errors of a, errors of b) on the common frames, or None."""
    qa, qb = _queries(a), _queries(b)
    if qa is None or qb is None:
        return None
    index_b = {(s, int(o)): i for i, (s, o) in enumerate(zip(qb[1], qb[2]))}
    ia, ib = [], []
    for i, (s, o) in enumerate(zip(qa[1], qa[2])):
        j = index_b.get((s, int(o)))
        if j is not None:
            ia.append(i)
            ib.append(j)
    if not ia:
        return None
    ia, ib = np.array(ia), np.array(ib)
    return (qa[0][ia], qa[1][ia], qa[2][ia], {k: v[ia] for k, v in qa[3].items()},
            {k: v[ib] for k, v in qb[3].items()})


def _row(target: str, value: float, limit: float, interval=None, unit: str = "",
         strict: bool = False) -> dict:
    """One target: met when value <= limit (< with `strict`); `decided` when the interval
    lies wholly on one side of the limit."""
    below = (lambda v: v < limit) if strict else (lambda v: v <= limit)
    met = bool(np.isfinite(value) and below(value))
    decided = None
    if interval is not None and all(np.isfinite(interval)):
        decided = bool(below(interval[1]) or not below(interval[0]))
    return {"target": target, "value": float(value), "limit": float(limit), "strict": strict,
            "interval": None if interval is None else [float(interval[0]), float(interval[1])],
            "unit": unit, "met": met, "decided": decided}


def check(evals: dict, level: float = 0.9, n_boot: int = 2000, block: int = 10) -> list[dict]:
    """The targets that `evals` ({protocol: report or None}) can tell, one row each."""
    rows = []
    boot = dict(level=level, n_boot=n_boot, block=block)
    xhz, closed, sep = (evals.get(p) for p in ("xhz", "closed-loop", "separate-run"))
    if xhz:
        m = xhz["mean_over_decks"]
        q = _queries(xhz)
        iv = None if q is None else metrics.bootstrap_interval(
            lambda s: metrics.mean_over_decks(q[3]["stage2"], s)
            / metrics.mean_over_decks(q[3]["stage1"], s), *q[:3], **boot)
        rows.append(_row("xhz: stage-2 mean / stage-1 mean", m["stage2_mean"] / m["stage1_mean"],
                         XHZ_GAIN, iv, "×"))
        worst = max(xhz["decks"].items(), key=lambda kv: kv[1]["stage2_p90"] - kv[1]["stage1_p90"])
        rows.append(_row(f"xhz: stage-2 p90 − stage-1 p90, worst deck ({worst[0]})",
                         worst[1]["stage2_p90"] - worst[1]["stage1_p90"], P90_SLACK_M, None, "m"))
    if xhz and closed:
        ratio = closed["mean_over_decks"]["stage2_mean"] / xhz["mean_over_decks"]["stage2_mean"]
        p = _paired(closed, xhz)
        iv = None if p is None else metrics.bootstrap_interval(
            lambda s: metrics.mean_over_decks(p[3]["stage2"], s)
            / metrics.mean_over_decks(p[4]["stage2"], s), *p[:3], **boot)
        rows.append(_row("closed-loop stage-2 mean / xhz stage-2 mean", ratio, CLOSED_LOOP_RATIO,
                         iv, "×"))
    for protocol, report in (("closed-loop", closed), ("separate-run", sep)):
        if not report:
            continue
        m, q = report["mean_over_decks"], _queries(report)
        for name, words in BASELINES.items():
            if f"{name}_mean" not in m:
                continue
            iv = None if q is None else metrics.bootstrap_interval(
                lambda s, name=name: metrics.mean_over_decks(q[3]["stage2"], s)
                - metrics.mean_over_decks(q[3][name], s), *q[:3], **boot)
            rows.append(_row(f"{protocol}: stage 2 − {words}",
                             m["stage2_mean"] - m[f"{name}_mean"], 0.0, iv, "m", strict=True))
        drift = (report.get("over_time") or {}).get("stage2", {}).get("ratio_last_first")
        if drift is not None:
            rows.append(_row(f"{protocol}: last-quarter / first-quarter mean", drift,
                             DRIFT_RATIO, None, "×"))
    return rows


def markdown(rows: list[dict], level: float = 0.9) -> str:
    """The rows as a table: target, limit, measured, interval, verdict."""
    out = [f"| target | limit | measured | {round(100 * level)} % interval | verdict |",
           "|---|---|---|---|---|"]
    for r in rows:
        digits, sep = (3, " ") if r["unit"] == "m" else (2, "")
        f = lambda v: f"{v:.{digits}f}{sep}{r['unit']}"
        iv = "–" if r["interval"] is None else f"[{f(r['interval'][0])}, {f(r['interval'][1])}]"
        verdict = "met" if r["met"] else "missed"
        if r["decided"] is False:
            verdict += " (interval spans the limit)"
        bound = "<" if r["strict"] else "≤"
        out.append(f"| {r['target']} | {bound} {f(r['limit'])} | {f(r['value'])} | {iv} | "
                   f"{verdict} |")
    return "\n".join(out)

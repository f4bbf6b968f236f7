"""The paper's evaluation metrics, torch-free (numpy only) so export/ can score ONNX models with
the same code.

- Retrieval: maximum cosine similarity (descriptors are L2-normalized, so a dot product), top-K
  (core/retrieval.py, as the edge picks them).
- R@1 / R@5 (%): a query is a hit when one of its top-K references lies within 0.5 m (2D).
- Errors (m): stage 1 (retrieved coordinates as the estimate), stage 2, and the baselines
  (constant-velocity extrapolation, similarity-weighted centroid p_init), each as mean and
  90 % quantile, per deck and averaged over decks.
- Intervals: a block bootstrap over the queries (blocks of consecutive frames of one walk,
  resampled within each deck), for any statistic of one selection (model/targets.py).
"""
from __future__ import annotations

import numpy as np

from proteus_edge.core.retrieval import l2_normalize, retrieve  # noqa: F401 (callers use metrics.*)

POSITIVE_RADIUS_M = 0.5
DECKS = ("L0", "L1", "L2", "L3")
ERROR_KEYS = ("stage1", "stage2", "extrap", "pinit")


def best_per_group(query_desc: np.ndarray, db_desc: np.ndarray, db_group: np.ndarray,
                   chunk: int = 4096) -> tuple[list, np.ndarray, np.ndarray]:
    """The best database row of every group (deck) for every query, by cosine similarity:
    (groups, rows [Q, G], sims [Q, G])."""
    q, db = l2_normalize(query_desc), l2_normalize(db_desc)
    db_group = np.asarray(db_group)
    groups = sorted(set(db_group.tolist()))
    members = [np.flatnonzero(db_group == g) for g in groups]
    rows = np.empty((len(q), len(groups)), np.int64)
    sims = np.empty((len(q), len(groups)), np.float32)
    for s in range(0, len(q), chunk):
        sim = q[s:s + chunk] @ db.T
        for j, m in enumerate(members):
            best = np.argmax(sim[:, m], axis=1)
            rows[s:s + chunk, j] = m[best]
            sims[s:s + chunk, j] = sim[np.arange(len(best)), m[best]]
    return groups, rows, sims


def recall_at(query_xy: np.ndarray, db_xy: np.ndarray, topk: np.ndarray, k: int,
              radius: float = POSITIVE_RADIUS_M) -> np.ndarray:
    """Per query: True when one of the first k retrieved references is within `radius`."""
    d = np.linalg.norm(db_xy[topk[:, :k]] - query_xy[:, None], axis=-1)
    return (d <= radius).any(axis=1)


def on_map(query_xy: np.ndarray, query_deck: np.ndarray, db_xy: np.ndarray, db_deck: np.ndarray,
           radius: float = POSITIVE_RADIUS_M) -> np.ndarray:
    """Per query: True when a mapped place lies on the query's deck within `radius` (the recall
    radius). Give as the database the panoramas the survey mapped whole (every crop of theirs
    in the database), so some crop of theirs looks the query's way: the paper's protocol keeps
    the other yaws of the query split's own panoramas in the database, and a crop turned 60
    degrees away from the query is no map of what it sees."""
    out = np.zeros(len(query_xy), bool)
    for deck in np.unique(query_deck):
        q, d = np.flatnonzero(query_deck == deck), np.flatnonzero(db_deck == deck)
        for s in range(0, len(q) if len(d) else 0, 256):    # bounded memory on a big survey
            rows = q[s:s + 256]
            near = np.linalg.norm(db_xy[d][None] - query_xy[rows][:, None], axis=-1) <= radius
            out[rows] = near.any(axis=1)
    return out


def coverage(mapped: np.ndarray, errors: dict[str, np.ndarray]) -> dict:
    """Mean error of every system over the frames on the map and over those off it (`on_map`),
    pooled over the decks: off-map frames gather on a few decks."""
    part = lambda sel: {k: float(np.mean(e[sel])) if sel.any() else None
                        for k, e in errors.items()}
    return {"radius_m": POSITIVE_RADIUS_M, "n_on_map": int(mapped.sum()),
            "n_off_map": int((~mapped).sum()), "on_map_mean": part(mapped),
            "off_map_mean": part(~mapped)}


def coverage_markdown(c: dict | None) -> str:
    """One line of a report: errors on the map and off it (`coverage`'s output)."""
    if not c:
        return ""
    names = (("stage2", "stage 2"), ("stage1", "stage 1"), ("own_ref", "the tracker's reference"))
    part = lambda m: ", ".join(f"{label} {m[k]:.3f} m" for k, label in names
                               if m.get(k) is not None) or "–"
    return (f"On the map ({c['n_on_map']} frames with a survey panorama within "
            f"{c['radius_m']} m): {part(c['on_map_mean'])}; off it ({c['n_off_map']} frames): "
            f"{part(c['off_map_mean'])} (means over the frames).")


def error_stats(err: np.ndarray) -> tuple[float, float]:
    err = np.asarray(err, np.float64)
    err = err[np.isfinite(err)]
    if not len(err):
        return float("nan"), float("nan")
    return float(err.mean()), float(np.quantile(err, 0.9))


def summarize(deck: np.ndarray, hit1: np.ndarray, hit5: np.ndarray, errors: dict[str, np.ndarray]
              ) -> dict:
    """{"decks": {deck: entry}, "mean_over_decks": entry}; entry = n, r1, r5 and
    <name>_mean / <name>_p90 for every error array in `errors` (metres)."""
    out = {}
    for name in sorted(set(deck.tolist())):
        sel = deck == name
        entry = {"n": int(sel.sum()), "r1": 100.0 * float(hit1[sel].mean()),
                 "r5": 100.0 * float(hit5[sel].mean())}
        for key, err in errors.items():
            entry[f"{key}_mean"], entry[f"{key}_p90"] = error_stats(err[sel])
        out[name] = entry
    mean = {}
    if out:
        keys = [k for k in next(iter(out.values())) if k != "n"]
        mean = {"n": int(sum(e["n"] for e in out.values()))}
        mean |= {k: float(np.nanmean([e[k] for e in out.values()])) for k in keys}
    return {"decks": out, "mean_over_decks": mean}


def quarter_errors(order_key: np.ndarray, group: np.ndarray, err: np.ndarray) -> dict:
    """Error over time along each sequence (group = run/scene): mean of the first and the last
    quarter of each sequence, pooled."""
    first, last = [], []
    for g in np.unique(group):
        sel = np.flatnonzero(group == g)
        sel = sel[np.argsort(order_key[sel], kind="stable")]
        q = max(1, len(sel) // 4)
        first.append(err[sel[:q]])
        last.append(err[sel[-q:]])
    f = float(np.mean(np.concatenate(first))) if first else float("nan")
    l_ = float(np.mean(np.concatenate(last))) if last else float("nan")
    return {"first_quarter_mean": f, "last_quarter_mean": l_,
            "ratio_last_first": l_ / f if f > 0 else float("nan")}


def reliability(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> dict:
    """Reliability curve: per confidence bin, mean stated confidence vs observed accuracy;
    expected calibration error (ECE) weighted by bin size."""
    confidence = np.clip(np.asarray(confidence, np.float64), 0, 1)
    correct = np.asarray(correct, np.float64)
    edges = np.linspace(0, 1, bins + 1)
    rows, ece = [], 0.0
    for i in range(bins):
        sel = (confidence >= edges[i]) & ((confidence < edges[i + 1]) | (i == bins - 1))
        if not sel.any():
            continue
        c, a = float(confidence[sel].mean()), float(correct[sel].mean())
        rows.append({"lo": float(edges[i]), "hi": float(edges[i + 1]), "n": int(sel.sum()),
                     "confidence": c, "accuracy": a})
        ece += sel.mean() * abs(c - a)
    return {"bins": rows, "ece": float(ece)}


def deck_blocks(deck: np.ndarray, seq: np.ndarray, order: np.ndarray, block: int = 10
                ) -> dict[str, list[np.ndarray]]:
    """Per deck, the query indices cut into blocks of `block` consecutive frames of one
    sequence: the units a block bootstrap draws, since errors along a walk are correlated
    (a retrieval burst spans several frames) and single frames are not independent."""
    deck, seq, order = np.asarray(deck), np.asarray(seq), np.asarray(order)
    out = {}
    for name in sorted(set(deck.tolist())):
        blocks = []
        for s in sorted(set(seq[deck == name].tolist())):
            idx = np.flatnonzero((deck == name) & (seq == s))
            idx = idx[np.argsort(order[idx], kind="stable")]
            blocks += [idx[i:i + block] for i in range(0, len(idx), max(1, block))]
        out[name] = blocks
    return out


def bootstrap_interval(stat, deck, seq, order, level: float = 0.9, n_boot: int = 2000,
                       block: int = 10, seed: int = 0) -> tuple[float, float]:
    """Block-bootstrap interval of `stat(selection)`, where a selection is a list of index
    arrays, one per deck (resampled within each deck, so every deck keeps its share of a
    mean over decks). Statistics computed on one selection are paired: a ratio or difference
    of two errors of the same queries. Seeded, so a report gives the same interval twice."""
    blocks = deck_blocks(deck, seq, order, block)
    rng = np.random.default_rng(seed)
    values = []
    for _ in range(n_boot):
        sel = []
        for bl in blocks.values():
            n = sum(len(b) for b in bl)
            picked, size = [], 0
            while size < n:
                b = bl[rng.integers(len(bl))]
                picked.append(b)
                size += len(b)
            sel.append(np.concatenate(picked)[:n])
        values.append(stat(sel))
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if not len(values):
        return float("nan"), float("nan")
    tail = (1.0 - level) / 2.0
    return float(np.quantile(values, tail)), float(np.quantile(values, 1.0 - tail))


def mean_over_decks(err: np.ndarray, selection: list[np.ndarray]) -> float:
    """The reports' headline figure on one selection: the mean of the per-deck means."""
    return float(np.mean([np.asarray(err)[s].mean() for s in selection if len(s)]))


# ---------------------------------------------------------------- tables (paper layout)
def _fmt(v, digits=3):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.1f}" if digits == 1 else f"{v:.{digits}f}"


def paper_table(rows: list[tuple[str, str, dict]], stat: str = "mean") -> str:
    """Markdown table in the layout of the paper's Tables (method x mode rows; per deck
    R@1, R@5, Stage1, Stage2, plus our baselines Extrap and p_init). rows: (method, mode,
    report["decks"]). stat: "mean" or "p90"."""
    head = "| Method | Mode |" + "".join(
        f" {d} R@1 | {d} R@5 | {d} Stage1 | {d} Stage2 | {d} Extrap | {d} p_init |" for d in DECKS)
    sep = "|---|---|" + "---|" * (6 * len(DECKS))
    lines = [f"Errors in metres ({'mean' if stat == 'mean' else '90 % quantile'}); recalls in %.",
             "", head, sep]
    for method, mode, decks in rows:
        cells = []
        for d in DECKS:
            e = decks.get(d)
            if e is None:
                cells += ["–"] * 6
                continue
            cells += [_fmt(e["r1"], 1), _fmt(e["r5"], 1)] + [
                _fmt(e.get(f"{k}_{stat}")) for k in ERROR_KEYS]
        lines.append(f"| {method} | {mode} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ablation_table(rows: list[tuple[str, dict]], stat: str = "mean") -> str:
    """Rows: (variant name, report["decks"]); cells: stage-2 error per deck."""
    lines = [f"Stage-2 error in metres ({'mean' if stat == 'mean' else '90 % quantile'}).", "",
             "| Model | " + " | ".join(f"layer {d[1]}" for d in DECKS) + " |",
             "|---|" + "---|" * len(DECKS)]
    for name, decks in rows:
        lines.append(f"| {name} | " + " | ".join(
            _fmt(decks.get(d, {}).get(f"stage2_{stat}")) for d in DECKS) + " |")
    return "\n".join(lines) + "\n"

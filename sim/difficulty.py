"""How hard is the vessel? A simple global descriptor as a yardstick.

Each perspective crop becomes a 16x8 grayscale thumbnail, zero-mean and unit-norm; queries are
matched to the database by cosine similarity (the paper's protocol through
`XHZDataset.query_database("test")`). Reported per deck: the share of yaw-0 test queries whose
nearest database image lies more than 0.5 m away (= 1 - R@1 of this descriptor), R@5, and the
share whose nearest image is on another deck. Inspection runs are also matched against the
whole survey (all yaws) — queries from another time of day, other lamps, another walker.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from proteus_edge.core.xhz import View, XHZDataset, YAWS, read_image

THUMB = (16, 8)          # width, height
POSITIVE_M = 0.5


def thumbnail(path: Path) -> np.ndarray:
    img = read_image(path, cv2.IMREAD_REDUCED_GRAYSCALE_4)
    t = cv2.resize(img, THUMB, interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    t -= t.mean()
    return t / max(float(np.linalg.norm(t)), 1e-6)


def _describe(ds, views) -> np.ndarray:
    return np.stack([thumbnail(ds.view_path(v)) for v in views])


def _match(q_desc, q_views, db_desc, db_views, top_k: int = 5, exclude_self: bool = True) -> dict:
    sims = q_desc @ db_desc.T
    top = np.argsort(-sims, axis=1)[:, :top_k]
    qxy = np.array([[v.frame.x, v.frame.y] for v in q_views])
    dxy = np.array([[v.frame.x, v.frame.y] for v in db_views])
    ddeck = np.array([v.frame.deck for v in db_views])
    dist = np.linalg.norm(dxy[top] - qxy[:, None, :], axis=2)
    # is there a positive at all among the other frames (not the query's own other yaws)?
    dkey = np.array([v.frame.key for v in db_views])
    qkey = np.array([v.frame.key for v in q_views])
    full = np.linalg.norm(dxy[None, :, :] - qxy[:, None, :], axis=2)
    if exclude_self:
        full[qkey[:, None] == dkey[None, :]] = np.inf
    has_pos = full.min(axis=1) <= POSITIVE_M
    per_deck = {}
    qdeck = np.array([v.frame.deck for v in q_views])
    for deck in sorted(set(qdeck)):
        m = qdeck == deck
        far = dist[m, 0] > POSITIVE_M
        per_deck[deck] = {
            "queries": int(m.sum()),
            "nearest_farther_than_0.5m": round(float(far.mean()), 4),
            "r_at_1": round(float(1 - far.mean()), 4),
            "r_at_5": round(float((dist[m] <= POSITIVE_M).any(axis=1).mean()), 4),
            "cross_deck": round(float((ddeck[top[m, 0]] != deck).mean()), 4),
            "median_error_m": round(float(np.median(dist[m, 0])), 2),
            "positive_in_other_frames": round(float(has_pos[m].mean()), 4),
        }
    far = dist[:, 0] > POSITIVE_M
    return {"per_deck": per_deck,
            "all": {"queries": int(len(q_views)),
                    "nearest_farther_than_0.5m": round(float(far.mean()), 4),
                    "r_at_1": round(float(1 - far.mean()), 4),
                    "cross_deck": round(float((ddeck[top[:, 0]] != qdeck).mean()), 4)}}


def report(out: Path, inspection_runs: list[str] = ()) -> dict:
    out = Path(out)
    survey = XHZDataset.load(out / "survey")
    q, db = survey.query_database("test")
    db_desc = _describe(survey, db)
    result = {"descriptor": f"grayscale thumbnail {THUMB[0]}x{THUMB[1]} of the crop, zero-mean, "
                            f"unit-norm, cosine", "positive_threshold_m": POSITIVE_M,
              "survey_test": _match(_describe(survey, q), q, db_desc, db)}
    if inspection_runs:
        full_db = [View(f, yaw) for f in survey.frames() for yaw in YAWS]
        full_desc = _describe(survey, full_db)
        result["inspection_vs_survey"] = {}
        for name in inspection_runs:
            run = XHZDataset.load(out / "runs" / name)
            rq = [View(f, 0) for f in run.frames()]
            result["inspection_vs_survey"][name] = _match(_describe(run, rq), rq, full_desc, full_db)
    return result


def format_table(diff: dict) -> str:
    lines = [f"difficulty ({diff['descriptor']}):",
             "  set                 deck  queries  nearest>0.5m  R@5    cross-deck"]

    def rows(name, m):
        for deck, r in m["per_deck"].items():
            lines.append(f"  {name:<19} {deck:<5} {r['queries']:>7}  {r['nearest_farther_than_0.5m']:>11.1%}"
                         f"  {r['r_at_5']:>5.1%}  {r['cross_deck']:>9.1%}")
        a = m["all"]
        lines.append(f"  {name:<19} all   {a['queries']:>7}  {a['nearest_farther_than_0.5m']:>11.1%}"
                     f"         {a['cross_deck']:>9.1%}")
    rows("survey test", diff["survey_test"])
    for name, m in diff.get("inspection_vs_survey", {}).items():
        rows(f"{name} vs survey", m)
    return "\n".join(lines)

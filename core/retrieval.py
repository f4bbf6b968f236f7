"""Top-K retrieval: the best K of a similarity array, best first, and the batched cosine search
over descriptor arrays. The edge's map search (core/map_search.py, one query per frame) picks
with top_k; the evaluations (model/metrics.py, core/vpr.py) search with retrieve."""
from __future__ import annotations

import numpy as np


def top_k(sims: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The `k` largest similarities along the last axis of `sims` ([M] or [Q, M]), best first:
    (indices, similarities), each [..., min(k, M)]."""
    k = max(1, min(int(k), sims.shape[-1]))
    top = np.argpartition(-sims, k - 1, axis=-1)[..., :k]
    part = np.take_along_axis(sims, top, axis=-1)
    order = np.argsort(-part, axis=-1)
    return np.take_along_axis(top, order, axis=-1), np.take_along_axis(part, order, axis=-1)


def l2_normalize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def retrieve(query_desc: np.ndarray, db_desc: np.ndarray, k: int = 5, chunk: int = 4096
             ) -> tuple[np.ndarray, np.ndarray]:
    """Top-k database rows by cosine similarity for every query: (indices [Q,k], sims [Q,k])."""
    q = l2_normalize(query_desc)
    db = l2_normalize(db_desc)
    idx, sims = [], []
    for s in range(0, len(q), chunk):
        top, part = top_k(q[s:s + chunk] @ db.T, k)
        idx.append(top)
        sims.append(part)
    return np.concatenate(idx), np.concatenate(sims)

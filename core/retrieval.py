"""Top-K retrieval: the best K of a similarity array, best first. The edge localizer (one query
per frame) and the evaluation's batched cosine search (model/metrics.py) pick them with this."""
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

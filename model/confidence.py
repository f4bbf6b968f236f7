"""Fitting the calibrated confidence of each stage-2 estimate (beyond the paper): P(stage-2
error <= threshold) from a logistic model on cues the device has at run time (the cues and the
model's evaluation live in core/policy.py, where the edge and the eval both run them):
    top-1 cosine similarity, top-1 minus top-2 similarity (retrieval margin),
    log distance between r1 and the history centroid (reference spread / disagreement),
    log distance between the estimate and p_init, max similarity weight w_sim.
Fitted on the survey's val split walked in closed loop (as the device runs), saved as
M/confidence.json {"features", "mean", "std", "weights", "bias", "threshold_m"}; the eval report
shows its reliability curve on the test queries (ECE = expected calibration error).

A models folder that retrieves with several panorama views (proteus_edge.core.views) gets a second
model under "single_view", fitted on the same val walk retrieved with the boresight crop alone:
a perspective camera and `--single-view` retrieve that way, and their similarities and error
rates are not the views' (the views' model overstates single-crop retrieval badly; measured in
docs/experiments.md, "Confidence and status").
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from proteus_edge.core.policy import FEATURES

THRESHOLD_M = 0.5
# Ridge strength on the standardized cues. The val walk is small (~190 estimates on the demo
# vessel) and its success rate is not the test's, so the fit is pulled toward the mean
# (docs/experiments.md, "Confidence and status").
L2 = 10.0
MIN_FIT_ESTIMATES = 10      # fewer stage-2 estimates on the val walk: no confidence model


def fit(x: np.ndarray, correct: np.ndarray, l2: float = L2, iters: int = 200) -> dict:
    """Logistic regression by Newton's method on standardized cues."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    z = np.c_[(x - mean) / std, np.ones(len(x))]
    y = correct.astype(np.float64)
    w = np.zeros(z.shape[1])
    for _ in range(iters):
        p = 1 / (1 + np.exp(-np.clip(z @ w, -30, 30)))
        grad = z.T @ (p - y) + l2 * np.r_[w[:-1], 0]
        hess = (z * (p * (1 - p))[:, None]).T @ z + l2 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return {"features": list(FEATURES), "mean": mean.tolist(), "std": std.tolist(),
            "weights": w[:-1].tolist(), "bias": float(w[-1]), "threshold_m": THRESHOLD_M,
            "n_fit": int(len(x)), "fit_accuracy_rate": float(y.mean())}


def save(model: dict, models_dir) -> None:
    (Path(models_dir) / "confidence.json").write_text(json.dumps(model, indent=2) + "\n")


def load(models_dir) -> dict | None:
    path = Path(models_dir) / "confidence.json"
    return json.loads(path.read_text()) if path.is_file() else None

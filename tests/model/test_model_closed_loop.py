"""The closed-loop protocol's baselines: besides the one-step figures on stage 2's track, each
baseline also walks the loop as a system of its own (its estimates become its history)."""
from __future__ import annotations

import numpy as np

from proteus_edge.model import evaluate as E


def l_shaped_walk(n_leg: int = 20, step: float = 0.25):
    """A database surveyed along an L (east, then north) and a query walk 5 cm beside it whose
    descriptors retrieve the right database row every frame."""
    east = np.stack([np.arange(n_leg) * step, np.zeros(n_leg)], 1)
    north = np.stack([np.full(n_leg, east[-1, 0]), (np.arange(n_leg) + 1) * step], 1)
    db_xy = np.concatenate([east, north])
    n = len(db_xy)
    rng = np.random.default_rng(0)
    db_desc = rng.normal(size=(n, 32))
    db_desc /= np.linalg.norm(db_desc, axis=1, keepdims=True)
    feats = rng.normal(size=(n, 8)).astype(np.float32)
    return {"q": None, "q_xy": db_xy + 0.05, "q_feat": feats, "q_deck": np.full(n, "L0"),
            "q_yaw": np.zeros(n, np.float32), "q_desc": db_desc.copy(),
            "seq": np.full(n, "walk"), "order": np.arange(n),
            "db_xy": db_xy, "db_feat": feats, "db_yaw": np.zeros(n, np.float32),
            "db_deck": np.full(n, "L0"), "db_desc": db_desc}


def test_own_track_baselines_walk_their_own_estimates():
    Q = l_shaped_walk()
    # "stage 2" here is the reference itself, so its own-track reference baseline is the same
    # system and must give the same errors
    summary, per = E.score("closed-loop", None, Q["db_feat"], E.reference_output, Q)
    m = summary["mean_over_decks"]
    assert np.isclose(m["own_ref_mean"], m["stage2_mean"])
    assert np.isclose(m["stage2_mean"], np.hypot(0.05, 0.05))
    # one step of constant velocity on the (right) reference track errs only at the corner;
    # walking on its own estimates it carries on east past the corner and errs far more
    assert m["extrap_mean"] < 0.3
    assert m["own_extrap_mean"] > 2 * m["extrap_mean"]
    for key in ("own_extrap_mean", "own_pinit_mean", "own_ref_mean", "own_pinit_p90"):
        assert np.isfinite(m[key])


def test_training_validation_skips_the_own_track_walks():
    Q = l_shaped_walk()
    summary, _ = E.score("closed-loop", None, Q["db_feat"], E.reference_output, Q,
                         own_track_baselines=False)
    assert "own_pinit_mean" not in summary["mean_over_decks"]
    assert "pinit_mean" in summary["mean_over_decks"]


def test_true_history_walk_keeps_the_true_positions_as_the_history():
    # the tracker's walk with the truth as its history (the bench's like-for-like figure
    # beside the closed loop): the history stage 2 gets is the previous two true positions
    Q = l_shaped_walk()
    _, per = E.score("closed-loop", None, Q["db_feat"], E.extrapolation_output, Q,
                     own_track_baselines=False, true_history=True)
    ran = np.flatnonzero(~per["coarse"])
    assert len(ran) > 30
    assert np.allclose(per["hist"][ran, 0], Q["q_xy"][ran - 1])
    assert np.allclose(per["hist"][ran, 1], Q["q_xy"][ran - 2])
    # so constant velocity errs only at the corner, where on its own estimates it runs on east
    _, own = E.score("closed-loop", None, Q["db_feat"], E.extrapolation_output, Q,
                     own_track_baselines=False)
    assert per["err"]["stage2"].mean() < own["err"]["stage2"].mean() / 2

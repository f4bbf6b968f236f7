"""model.metrics computes the paper's metrics (numpy only: export/ scores ONNX models with it,
an import contract in .importlinter keeps it so)."""
from __future__ import annotations

import numpy as np
import pytest

from proteus_edge.model import metrics


def test_retrieve_recall_and_summary():
    rng = np.random.default_rng(0)
    db = rng.normal(size=(50, 8))
    db[11] = db[10] + 0.05 * rng.normal(size=8)     # row 11 (0.3 m from query 2) looks alike
    db_xy = np.stack([np.arange(50) * 1.0, np.zeros(50)], 1)
    q = db[[3, 10, 20]] + 0.01 * rng.normal(size=(3, 8))
    q_xy = db_xy[[3, 10, 20]] + np.array([[0.2, 0], [0.7, 0], [0.0, 0.4]])
    top, sims = metrics.retrieve(q, db, k=5)
    assert list(top[:, 0]) == [3, 10, 20]
    assert (np.diff(sims, axis=1) <= 1e-6).all()                   # sorted by similarity
    hit1 = metrics.recall_at(q_xy, db_xy, top, 1)
    assert list(hit1) == [True, False, True]                       # 0.2 m, 0.7 m, 0.4 m
    hit5 = metrics.recall_at(q_xy, db_xy, top, 5)
    assert 11 in top[1] and hit5.all()              # R@5 finds row 11 within 0.5 m
    err = np.linalg.norm(db_xy[top[:, 0]] - q_xy, axis=1)
    s = metrics.summarize(np.array(["L0", "L0", "L3"]), hit1, hit5,
                          {"stage1": err, "stage2": err / 2, "extrap": err, "pinit": err})
    assert s["decks"]["L0"]["n"] == 2 and s["decks"]["L0"]["r1"] == pytest.approx(50.0)
    assert s["decks"]["L0"]["stage1_mean"] == pytest.approx(0.45)
    assert s["decks"]["L0"]["stage1_p90"] == pytest.approx(np.quantile([0.2, 0.7], 0.9))
    assert s["mean_over_decks"]["stage2_mean"] == pytest.approx((0.225 + 0.2) / 2)
    table = metrics.paper_table([("lite0", "tra", s["decks"])])
    assert "| lite0 | tra | 50.0 |" in table and table.count("–") == 6 * 2   # L1, L2 missing


def test_quarters_and_reliability():
    err = np.r_[np.ones(4), np.full(4, 3.0)]
    q = metrics.quarter_errors(np.arange(8), np.zeros(8), err)
    assert q["first_quarter_mean"] == 1.0 and q["last_quarter_mean"] == 3.0
    conf = np.r_[np.full(100, 0.9), np.full(100, 0.2)]
    correct = np.r_[np.ones(90), np.zeros(10), np.ones(20), np.zeros(80)]
    rel = metrics.reliability(conf, correct)
    assert rel["ece"] == pytest.approx(0.0, abs=1e-9)
    assert metrics.reliability(conf, 1 - correct)["ece"] > 0.5


def test_confidence_fit_is_calibrated_on_held_out_data():
    from proteus_edge.core.policy import FEATURES, predict
    from proteus_edge.model import confidence

    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, len(FEATURES)))
    p_true = 1 / (1 + np.exp(-(1.5 * x[:, 0] - 2.0 * x[:, 2] + 0.3)))
    y = rng.random(4000) < p_true
    model = confidence.fit(x[:2000], y[:2000])
    p = predict(model, x[2000:])
    assert metrics.reliability(p, y[2000:])["ece"] < 0.05
    assert np.corrcoef(p, p_true[2000:])[0, 1] > 0.97
    # a constant guess is badly calibrated on the same data: the check can fail
    assert metrics.reliability(np.full(2000, 0.9), y[2000:])["ece"] > 0.2


def test_best_per_group_finds_every_decks_best_row():
    from proteus_edge.model.metrics import best_per_group

    rng = np.random.default_rng(0)
    db = rng.normal(size=(50, 8)).astype(np.float32)
    group = np.array(["L1", "L2"] * 25)
    q = rng.normal(size=(7, 8)).astype(np.float32)
    groups, rows, sims = best_per_group(q, db, group, chunk=3)
    assert groups == ["L1", "L2"]
    cos = (q / np.linalg.norm(q, axis=1, keepdims=True)) @ \
        (db / np.linalg.norm(db, axis=1, keepdims=True)).T
    for j, g in enumerate(groups):
        m = np.flatnonzero(group == g)
        assert np.array_equal(rows[:, j], m[np.argmax(cos[:, m], axis=1)])
        assert np.allclose(sims[:, j], cos[:, m].max(axis=1), atol=1e-6)


def test_block_bootstrap_keeps_decks_and_blocks_and_narrows_with_more_walk():
    deck = np.array(["L0"] * 30 + ["L1"] * 20)
    seq = np.array(["a"] * 15 + ["b"] * 15 + ["c"] * 20)
    order = np.concatenate([np.arange(15)[::-1], np.arange(15), np.arange(20)])
    blocks = metrics.deck_blocks(deck, seq, order, block=10)
    # blocks never cross a sequence and follow the walk's order
    assert [len(b) for b in blocks["L0"]] == [10, 5, 10, 5] and len(blocks["L1"]) == 2
    assert list(order[blocks["L0"][0]]) == list(range(10))
    seen = []

    def stat(sel):
        seen.append([len(s) for s in sel])
        return float(np.concatenate(sel).mean())
    metrics.bootstrap_interval(stat, deck, seq, order, n_boot=50)
    assert all(sizes == [30, 20] for sizes in seen)     # every deck keeps its size
    # i.i.d. errors: the interval holds the mean, repeats with its seed, and halves when the
    # walk is four times as long
    rng = np.random.default_rng(1)

    def interval(n):
        err = rng.exponential(0.5, n)
        d, s, o = np.array(["L0"] * n), np.array(["w"] * n), np.arange(n)
        iv = metrics.bootstrap_interval(lambda sel: metrics.mean_over_decks(err, sel), d, s, o,
                                        n_boot=400, block=5)
        again = metrics.bootstrap_interval(lambda sel: metrics.mean_over_decks(err, sel), d, s,
                                           o, n_boot=400, block=5)
        assert iv == again and iv[0] < err.mean() < iv[1]
        return iv[1] - iv[0]
    short, long_ = interval(200), interval(800)
    assert 0.35 < long_ / short < 0.7


def test_on_map_needs_a_mapped_place_on_the_deck_within_the_recall_radius():
    db_xy = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.0]])
    db_deck = np.array(["L1", "L1", "L2"])
    q_xy = np.array([[0.4, 0.0], [0.6, 0.0], [5.2, 0.1], [2.5, 0.0], [0.1, 0.0]])
    q_deck = np.array(["L1", "L1", "L2", "L1", "L3"])
    mapped = metrics.on_map(q_xy, q_deck, db_xy, db_deck)
    # within 0.5 m; 0.6 m off; on its deck; between two mapped places; a deck with no map
    assert mapped.tolist() == [True, False, True, False, False]
    err = {"stage2": np.array([0.1, 2.0, 0.3, 4.0, 6.0])}
    c = metrics.coverage(mapped, err)
    assert (c["n_on_map"], c["n_off_map"]) == (2, 3)
    assert c["on_map_mean"]["stage2"] == pytest.approx(0.2)
    assert c["off_map_mean"]["stage2"] == pytest.approx(4.0)
    assert metrics.coverage(np.ones(5, bool), err)["off_map_mean"]["stage2"] is None

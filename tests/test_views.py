"""Place descriptors (proteus_edge.core.views): partner rows, the mean-of-cosines property, missing
and unavailable views, and the evaluation database that never carries a query image."""
from __future__ import annotations

import numpy as np
import pytest

from proteus_edge.core.views import check_offsets, parse_offsets, partner_rows, place_descriptors, query_place


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_partner_rows_wrap_and_mark_missing():
    key = np.array(["a", "a", "a", "b", "b"])
    yaw = np.array([0, 180, 300, 60, 240])
    p = partner_rows(key, yaw, (0, 180))
    assert p.tolist() == [[0, 1], [1, 0], [2, -1], [3, 4], [4, 3]]   # 300 + 180 = 120: none


def test_place_cosine_is_the_mean_of_the_view_cosines():
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((4, 8)).astype(np.float32) * rng.uniform(0.5, 3, (4, 1))
    places = place_descriptors(desc, np.array([[0, 1], [2, 3]]))
    u = _unit(desc)
    assert places.shape == (2, 16)
    assert places[0] @ places[1] == pytest.approx(0.5 * (u[0] @ u[2] + u[1] @ u[3]), abs=1e-6)
    assert np.allclose(query_place(desc[:2]), places[0], atol=1e-6)
    # one view: the plain normalized crop descriptor
    assert np.allclose(place_descriptors(desc, np.arange(4)[:, None]), u, atol=1e-6)


def test_missing_or_unavailable_views_contribute_nothing():
    rng = np.random.default_rng(1)
    desc = rng.standard_normal((3, 8)).astype(np.float32)
    u = _unit(desc)
    missing = place_descriptors(desc, np.array([[0, -1]]))[0]
    assert np.allclose(missing[:8], u[0], atol=1e-6) and not missing[8:].any()
    hidden = place_descriptors(desc, np.array([[0, 2]]), available=np.array([True, True, False]))
    assert np.allclose(hidden, missing, atol=1e-6)


def test_parse_offsets():
    assert parse_offsets("0,180") == (0, 180) and parse_offsets("0") == (0,)
    assert parse_offsets("0,-120,120") == (0, 240, 120)
    for bad in ("", "180", "0,0", "0,x"):
        with pytest.raises(ValueError):
            parse_offsets(bad)
    assert check_offsets([0, 540]) == (0, 180)
    for bad in ([], [90], [0, 360], None):
        with pytest.raises(ValueError):
            check_offsets(bad)


def test_survey_database_places_never_use_a_query_crop():
    """xhz/closed-loop on the test split: test yaw-0 crops are the queries; a test frame's
    yaw-180 crop is in the database but its place must not borrow the query image behind it."""
    pytest.importorskip("torch")
    from proteus_edge.model.data import CropTable
    from proteus_edge.model.evaluate import survey_queries

    yaws = [0, 60, 120, 180, 240, 300]
    n = 2 * 6
    table = CropTable(views=[None] * (3 * n), xy=np.zeros((3 * n, 2)),
                      deck=np.array(["L2"] * (3 * n)), yaw=np.array(yaws * 6),
                      scene=np.array(["008"] * (3 * n)), index=np.repeat(np.arange(6), 6),
                      split=np.repeat(np.array(["train", "train", "val", "val", "test",
                                                "test"]), 6))
    rng = np.random.default_rng(2)
    desc = rng.standard_normal((len(table.yaw), 8)).astype(np.float32)
    feats = np.zeros((len(desc), 4), np.float32)
    Q = survey_queries(table, desc, feats, "test", (0, 180))
    assert Q["q_desc"].shape == (2, 16) and Q["db_desc"].shape[1] == 16
    db_rows = np.flatnonzero((table.yaw != 0) | (table.split != "test"))
    test180 = [k for k, r in enumerate(db_rows) if table.split[r] == "test" and table.yaw[r] == 180]
    assert len(test180) == 2
    for k in test180:
        assert not Q["db_desc"][k, 8:].any()      # the view behind is the query: left out
    train0 = [k for k, r in enumerate(db_rows) if table.split[r] == "train" and table.yaw[r] == 0]
    assert all(Q["db_desc"][k, 8:].any() for k in train0)
    single = survey_queries(table, desc, feats, "test")
    assert np.allclose(single["q_desc"], _unit(desc[Q["q"]]), atol=1e-6)


def test_survey_coverage_counts_only_panoramas_mapped_whole():
    """A test query is on the map only where a panorama with every crop in the database lies
    within the recall radius: its own panorama's and the other test panoramas' other yaws
    are in the database (the paper's protocol), but none of them looks the query's way."""
    pytest.importorskip("torch")
    from proteus_edge.model import metrics
    from proteus_edge.model.data import CropTable
    from proteus_edge.model.evaluate import survey_queries

    yaws = [0, 60, 120, 180, 240, 300]
    frames = np.array([[0.0, 0.0], [10.0, 0.0], [0.3, 0.0], [10.0, 0.2]])   # train, train, test, test
    table = CropTable(views=[None] * 24, xy=np.repeat(frames, 6, axis=0),
                      deck=np.array(["L2"] * 24), yaw=np.array(yaws * 4),
                      scene=np.array(["008"] * 12 + ["009"] * 12),
                      index=np.repeat(np.array([0, 1, 0, 1]), 6),
                      split=np.repeat(np.array(["train", "train", "test", "test"]), 6))
    table.xy[18:] = [40.0, 0.0]          # the second test frame: no train panorama near it
    desc = np.random.default_rng(3).standard_normal((24, 8)).astype(np.float32)
    Q = survey_queries(table, desc, np.zeros((24, 4), np.float32), "test", (0, 180))
    whole = Q["db_mapped"]
    assert whole.sum() == 12                     # the two train panoramas, all six crops each
    mapped = metrics.on_map(Q["q_xy"], Q["q_deck"], Q["db_xy"][whole], Q["db_deck"][whole])
    assert mapped.tolist() == [True, False]      # 0.3 m from a train panorama; only itself

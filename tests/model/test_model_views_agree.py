"""The eval's views' agreement (model/evaluate.py) is the device's rule (core/policy.py): the
view behind, searched alone against the database's crops, must find its best one near the
chosen reference, on its deck; a survey query's own panorama is not part of that search."""
from __future__ import annotations

import numpy as np

from proteus_edge.core.policy import sent_as_ok, views_agree
from proteus_edge.model.evaluate import further_views_agree


def unit(v):
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_views_agree_needs_the_same_deck_and_the_radius():
    ref = np.array([10.0, 5.0])
    assert views_agree([[10.3, 5.0]], [2], ref, 2, radius_m=0.5)
    assert not views_agree([[10.6, 5.0]], [2], ref, 2, radius_m=0.5)
    assert not views_agree([[10.0, 5.0]], [1], ref, 2, radius_m=0.5)
    # arrays of frames, every further view must agree
    xy = np.array([[[0.0, 0.0], [0.1, 0.0]], [[0.0, 0.0], [3.0, 0.0]]])
    assert views_agree(xy, np.zeros((2, 2), int), np.zeros((2, 2)), np.zeros(2, int)).tolist() \
        == [True, False]
    # a disagreeing frame is never ok, whatever else holds
    assert sent_as_ok(True, False, 0.99, 0.2, True)
    assert not sent_as_ok(True, False, 0.99, 0.2, False)


def test_the_eval_leaves_the_query_panorama_out_of_the_view_behind_search():
    e = np.eye(4, dtype=np.float32)
    # database rows: 0 = the query's own panorama's back crop (identical to its view behind),
    # 1 = a crop 0.3 m from the reference, 2 = the reference (its own crop), 3 = far away
    db_crops = unit([e[1], 0.9 * e[1] + 0.1 * e[2], e[0], e[3]])
    db_desc = np.concatenate([db_crops, np.zeros_like(db_crops)], axis=1)
    Q = {"q_desc": np.concatenate([unit([e[0]]), unit([e[1]])], axis=1),
         "db_desc": db_desc, "db_xy": np.array([[0.0, 0], [10.3, 0], [10.0, 0], [40.0, 0]]),
         "db_deck": np.array(["L2"] * 4), "q_frame": np.array(["s/7"]),
         "db_frame": np.array(["s/7", "s/8", "s/9", "s/10"])}
    ref = np.array([2])
    assert further_views_agree(Q, ref, 2).tolist() == [True]       # row 1, 0.3 m: agrees
    Q["db_xy"][1] = [20.0, 0]
    assert further_views_agree(Q, ref, 2).tolist() == [False]      # row 1 now 10 m off
    # without the panorama's id (another recording) row 0 is a crop like any other
    del Q["q_frame"]
    Q["db_xy"][0] = [10.1, 0]
    assert further_views_agree(Q, ref, 2).tolist() == [True]
    # a missing view (zeros) agrees with nothing; one view has nothing to agree with
    Q["q_desc"][:, 4:] = 0
    assert further_views_agree(Q, ref, 2).tolist() == [False]
    assert further_views_agree(Q, ref, 1).tolist() == [True]


def test_a_database_row_without_its_partner_does_not_weigh_more():
    # place descriptors as the eval builds them: a row with both views is [a | b] / √2, one
    # whose partner is missing [a | 0]; the view behind compares with each row's own crop
    e = np.eye(4, dtype=np.float32)
    near = unit(0.8 * e[1] + 0.6 * e[2])          # the best crop for the view behind (0.8)
    far = unit(0.75 * e[1] + 0.66 * e[3])          # a little less similar (0.75), no partner
    db_desc = np.stack([np.concatenate([near, e[0]]) / np.sqrt(2),
                        np.concatenate([far, np.zeros(4, np.float32)]),
                        np.concatenate([e[0], e[3]]) / np.sqrt(2)])
    Q = {"q_desc": np.concatenate([unit([e[0]]), unit([e[1]])], axis=1) / np.sqrt(2),
         "db_desc": db_desc, "db_xy": np.array([[10.2, 0.0], [30.0, 0.0], [10.0, 0.0]]),
         "db_deck": np.array(["L2"] * 3)}
    assert further_views_agree(Q, np.array([2]), 2).tolist() == [True]

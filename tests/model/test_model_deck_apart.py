"""The eval's deck margin (model/evaluate.py `reference_and_other_deck`): the chosen row's
cosine and the best of any other deck's rows, a survey query's own panorama left out, as the
device's place search gives them (core/policy.py `deck_told_apart`)."""
from __future__ import annotations

import numpy as np
import pytest

from proteus_edge.core import policy
from proteus_edge.model.evaluate import reference_and_other_deck


def test_the_eval_compares_with_the_best_place_of_another_deck():
    # rows 0, 1 on deck A, row 2 on deck B; query 0's own panorama (frame 7) is row 2's and
    # is left out, so it has no other-deck row; query 1's is not
    db = np.array([[1.0, 0.0], [0.8, 0.6], [0.6, 0.8]], np.float32)
    q = np.array([[0.8, 0.6], [0.6, 0.8]], np.float32)
    Q = {"q_desc": q, "db_desc": db, "db_deck": np.array(["A", "A", "B"]),
         "q_frame": np.array([7, 8]), "db_frame": np.array([5, 6, 7])}
    ref_sim, other = reference_and_other_deck(Q, np.array([1, 0]))
    assert ref_sim == pytest.approx([1.0, 0.6])
    assert other[0] == -np.inf
    assert other[1] == pytest.approx(1.0)                          # row 2, the query itself
    assert policy.deck_told_apart(ref_sim, other).tolist() == [True, False]

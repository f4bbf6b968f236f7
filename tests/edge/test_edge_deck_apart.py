"""The deck told apart (core/policy.py `deck_told_apart`): on a map whose two decks look the same
(one plan, the same images), a track agrees with itself on either, and the device never sends
such a frame "ok"; where the decks differ the same frames are "ok"."""
from __future__ import annotations

import numpy as np
import pytest

from edge_testkit import build_bundle, pano_image, truth_xy
from proteus_edge.core import policy
from proteus_edge.core.bundle import load_bundle
from proteus_edge.edge import localizer as localizer_module
from proteus_edge.edge.localizer import Localizer
from proteus_edge.edge.sources import Frame

N = 12
FRAMES = range(2, 9)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """(one corridor on L1 and another on L2, the same corridor on both decks)."""
    root = tmp_path_factory.mktemp("apart")
    xy = [truth_xy(i) for i in range(N)] * 2
    decks = ["L1"] * N + ["L2"] * N
    other = [pano_image(i) for i in range(N)] + [pano_image(100 + i) for i in range(N)]
    same = [pano_image(i) for i in range(N)] * 2
    return (build_bundle(root / "other", other, xy, decks, view_offsets=(0, 180)),
            build_bundle(root / "same", same, xy, decks, view_offsets=(0, 180)))


def _statuses(bundle) -> list[str]:
    loc = Localizer(load_bundle(bundle, contract=True))
    return [loc.localize(Frame(i * 200_000_000, pano_image(i), "pano")).status for i in FRAMES]


def test_a_look_alike_deck_is_never_ok(bundles, monkeypatch):
    other, same = bundles
    assert "ok" in _statuses(other)
    looks_alike = _statuses(same)
    assert "ok" not in looks_alike and "coarse" in looks_alike
    # the deck margin alone keeps them from "ok": without it the same frames would be
    monkeypatch.setattr(localizer_module, "deck_told_apart",
                        lambda ref, other: policy.deck_told_apart(ref, other, -np.inf))
    assert "ok" in _statuses(same)


def test_the_margin_threshold():
    told = policy.deck_told_apart(np.array([0.9, 0.9, 0.9]), np.array([0.8, 0.8995, 0.9]))
    assert told.tolist() == [True, False, False]
    assert policy.deck_told_apart(0.5, -np.inf)                     # no other deck on the map
    assert not policy.sent_as_ok(True, False, 0.9, 0.2, True, False)
    assert policy.sent_as_ok(True, False, 0.9, 0.2, True, True)

"""Ship frame: CAD scale, deck offsets, the paper's [-1, 1] normalization — round-trip properties."""
import json

import numpy as np
import pytest
import yaml
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from proteus_edge.core.ship import XHZ_DECKS, CoordNorm
from proteus_edge.calib.shipframe import ShipFrame
from proteus_edge.core.errors import UserError

coord = st.floats(-2000.0, 2000.0, allow_nan=False, allow_infinity=False)
points = arrays(np.float64, st.tuples(st.integers(2, 40), st.just(2)), elements=coord)
deck_names = st.sampled_from(XHZ_DECKS.names)


@settings(deadline=None)   # shared 2-core CI: no per-example time limit
@given(points)
def test_normalization_round_trip_and_range(xy):
    span = xy.max(axis=0) - xy.min(axis=0)
    assume(span.max() > 1e-3)
    norm = CoordNorm.fit(xy)
    n = norm.normalize(xy)
    # the larger axis spans exactly [-1, 1]; everything lies inside [-1, 1]
    big = int(np.argmax(span))
    assert n[:, big].min() == pytest.approx(-1.0, abs=1e-12)
    assert n[:, big].max() == pytest.approx(1.0, abs=1e-12)
    assert n[:, 1 - big].min() == pytest.approx(-1.0, abs=1e-12)
    assert np.all(n >= -1.0 - 1e-12) and np.all(n <= 1.0 + 1e-12)
    # one common scale: the smaller axis spans in proportion to its range
    assert n[:, 1 - big].max() + 1 == pytest.approx(2 * span[1 - big] / span[big], abs=1e-9)
    np.testing.assert_allclose(norm.denormalize(n), xy, atol=1e-9 * max(1.0, np.abs(xy).max()))


@settings(deadline=None)   # shared 2-core CI: no per-example time limit
@given(st.tuples(coord, coord), st.floats(1e-3, 1e4), arrays(np.float64, (7, 2),
       elements=st.floats(-1, 1)))
def test_denormalize_then_normalize(lo, scale, n):
    norm = CoordNorm(lo, scale)
    np.testing.assert_allclose(norm.normalize(norm.denormalize(n)), n,
                               atol=1e-9 * max(1.0, (abs(lo[0]) + abs(lo[1]) + scale) / scale))


def test_degenerate_normalization():
    norm = CoordNorm.fit(np.array([[3.0, -4.0], [3.0, -4.0]]))
    assert norm.scale == 1.0                      # no division by zero
    np.testing.assert_allclose(norm.normalize([3.0, -4.0]), [-1.0, -1.0])
    np.testing.assert_allclose(norm.denormalize([-1.0, -1.0]), [3.0, -4.0])


@settings(deadline=None)   # shared 2-core CI: no per-example time limit
@given(deck_names, st.tuples(coord, st.floats(-24.9, 24.9)))
def test_ship_local_round_trip_and_locate(deck, local):
    frame = ShipFrame()
    ship = XHZ_DECKS.to_ship(deck, local)
    assert ship[0] == local[0]
    assert ship[1] == pytest.approx(local[1] + XHZ_DECKS.by_name(deck).y_offset)
    np.testing.assert_allclose(XHZ_DECKS.to_local(deck, ship), local, atol=1e-9)
    # one position or an array of them alike
    many = np.array([local, (local[0] + 1.0, -local[1])])
    np.testing.assert_allclose(XHZ_DECKS.to_ship(deck, many)[0], ship)
    np.testing.assert_allclose(XHZ_DECKS.to_local(deck, XHZ_DECKS.to_ship(deck, many)), many,
                               atol=1e-9)
    found, back = frame.locate(ship)
    assert found == deck
    np.testing.assert_allclose(back, local, atol=1e-9)


@settings(deadline=None)   # shared 2-core CI: no per-example time limit
@given(st.floats(0.5, 1000.0), st.tuples(coord, coord), deck_names,
       arrays(np.float64, (5, 2), elements=st.floats(-5e4, 5e4)))
def test_cad_metres_round_trip(units_per_metre, origin, deck, cad):
    frame = ShipFrame(cad_units_per_metre=units_per_metre, cad_origin=origin)
    metres = frame.cad_to_metres(cad)
    np.testing.assert_allclose(metres * units_per_metre + np.array(origin), cad,
                               rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(frame.metres_to_cad(metres), cad, rtol=1e-12, atol=1e-8)
    np.testing.assert_allclose(frame.ship_to_cad(deck, frame.cad_to_ship(deck, cad)), cad,
                               rtol=1e-12, atol=1e-8)


def test_paper_cad_scale():
    frame = ShipFrame()
    assert frame.cad_units_per_metre == 80.0      # the paper: drawing units to metres at 80:1
    np.testing.assert_allclose(frame.cad_to_metres([800.0, -40.0]), [10.0, -0.5])
    # a point 10 m along, 2 m across on L1 (offset -25) from a drawing with its origin at (100, 50)
    frame = ShipFrame(cad_origin=(100.0, 50.0))
    np.testing.assert_allclose(frame.cad_to_ship("L1", [900.0, 210.0]), [10.0, -23.0])


@settings(max_examples=50, deadline=None)
@given(st.floats(0.5, 1000.0), st.tuples(coord, coord), points)
def test_ship_frame_dict_round_trip(units_per_metre, origin, xy):
    assume(np.ptp(xy, axis=0).max() > 1e-3)
    frame = ShipFrame(cad_units_per_metre=units_per_metre, cad_origin=origin).fit_norm(xy)
    d = frame.to_dict()
    # plain data: survives JSON (bundle manifest) and YAML (calib.yaml)
    for text in (json.dumps(d), yaml.safe_dump(d)):
        back = ShipFrame.from_dict(yaml.safe_load(text))
        assert back == frame
        np.testing.assert_allclose(back.normalize(xy), frame.normalize(xy))
    assert ShipFrame.from_dict(ShipFrame().to_dict()) == ShipFrame()


def test_normalize_without_fit_is_a_clear_error():
    with pytest.raises(UserError, match="fit_norm"):
        ShipFrame().normalize([0.0, 0.0])


@pytest.mark.parametrize("mangle, message", [
    (lambda d: d["cad"].update(units_per_metre=-80), "cad_units_per_metre must be a positive"),
    (lambda d: d["cad"].update(origin=[1.0]), "malformed 'cad'"),
    (lambda d: d["cad"].update(units_per_metre="eighty"), "malformed 'cad'"),
    (lambda d: d["decks"][0].pop("y_offset"), "malformed 'decks'"),
    (lambda d: d["decks"].append(dict(d["decks"][0])), "unique deck names"),
    (lambda d: d.update(norm={"min": [0, 0], "scale": 0}), "malformed 'norm'"),
    (lambda d: d.update(norm={"scale": 3}), "malformed 'norm'"),
])
def test_malformed_ship_frame_dict(mangle, message):
    d = ShipFrame().to_dict()
    mangle(d)
    with pytest.raises(UserError, match=message):
        ShipFrame.from_dict(d)
    with pytest.raises(UserError, match="expected a mapping"):
        ShipFrame.from_dict([1, 2])


def test_deck_exits_are_where_the_walk_changes_deck():
    from proteus_edge.core.ship import deck_exits

    # deck L0 along y = -75 to the stairs at x = 10, up to L1 (y = -25), back down, up again
    xy = [(x, -75.0) for x in range(11)] + [(10.0, -25.0), (9.0, -25.0), (10.0, -25.0)] + \
         [(10.5, -75.0), (10.0, -75.0)] + [(10.2, -25.0)]
    deck = ["L0"] * 11 + ["L1"] * 3 + ["L0"] * 2 + ["L1"]
    time_ms = np.arange(len(xy)) * 200
    shuffle = np.random.default_rng(0).permutation(len(xy))      # order comes from the time
    exits = deck_exits(np.array(xy)[shuffle], np.array(deck)[shuffle], time_ms[shuffle])
    assert set(exits) == {"L0", "L1"}
    assert np.allclose(exits["L0"], [[10.0, -75.0]])                 # three passes, one place
    assert np.allclose(exits["L1"], [[10.0, -25.0]])
    assert deck_exits(np.zeros((3, 2)), np.array(["L2"] * 3), np.arange(3)) == {}


def test_deck_exits_need_one_walk():
    from proteus_edge.core.ship import deck_exits

    # two decks recorded apart, both clocks starting at 0: no walk between them, no exits
    xy = np.array([(x, -75.0) for x in range(5)] + [(x, -25.0) for x in range(5)], float)
    deck = np.array(["L0"] * 5 + ["L1"] * 5)
    scene = np.array(["012"] * 5 + ["011"] * 5)
    overlap = np.concatenate([np.arange(5), np.arange(5)]) * 200
    assert deck_exits(xy, deck, overlap, scene) == {}
    # one walk: L0 then L1, 200 ms apart -> one exit on each deck
    walk = np.arange(10) * 200
    exits = deck_exits(xy, deck, walk, scene)
    assert np.allclose(exits["L0"], [[4.0, -75.0]]) and np.allclose(exits["L1"], [[0.0, -25.0]])
    # the same with an hour between the two recordings: not a walk
    apart = np.concatenate([np.arange(5) * 200, 3_600_000 + np.arange(5) * 200])
    assert deck_exits(xy, deck, apart, scene) == {}

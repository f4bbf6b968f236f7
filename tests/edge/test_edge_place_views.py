"""Retrieval over several panorama views on the edge (proteus_edge.core.views): two places whose
front views are the same image (a repeating corridor) are told apart by the view behind; a
perspective frame keeps the single crop; a bundle whose map lacks the views is refused."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from edge_testkit import build_bundle, crop_for_map, pano_image
from proteus_edge.core.bundle import load_bundle
from proteus_edge.edge.localizer import Localizer, LocalizerConfig
from proteus_edge.edge.sources import Frame
from proteus_edge.core.errors import UserError

W, H = 512, 256
BACK = 110       # columns at each edge of the pano: azimuths beyond ±(180 - 77)°, the view behind


def _alias_panos() -> list[np.ndarray]:
    """Pano 0 and pano 1 differ only behind the camera, so their yaw-0 crops are one image;
    pano 2 is elsewhere."""
    a, b = pano_image(300, W, H), pano_image(300, W, H)
    other = pano_image(301, W, H)
    b[:, :BACK], b[:, -BACK:] = other[:, :BACK], other[:, -BACK:]
    return [a, b, pano_image(302, W, H)]


POSITIONS = [(3.0, 25.0), (6.0, 25.0), (20.0, 25.0)]


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("views")
    panos = _alias_panos()
    return (build_bundle(root / "two", panos, POSITIONS, ["L2"] * 3, view_offsets=(0, 180)),
            build_bundle(root / "one", panos, POSITIONS, ["L2"] * 3))


def _pano(i: int, seq: int = 0) -> Frame:
    return Frame(seq * 200_000_000, _alias_panos()[i], "pano", None, None, seq)


def test_front_views_are_one_image_but_the_places_differ():
    panos = _alias_panos()
    assert np.array_equal(crop_for_map(panos[0], 0), crop_for_map(panos[1], 0))
    assert not np.array_equal(crop_for_map(panos[0], 180), crop_for_map(panos[1], 180))


def test_the_view_behind_tells_the_look_alikes_apart(bundles):
    two, one = bundles
    loc1 = Localizer(load_bundle(one, contract=True))
    loc2 = Localizer(load_bundle(two, contract=True))
    assert loc1.view_offsets == (0,) and loc1.places is None
    assert loc2.view_offsets == (0, 180) and loc2.places.shape[1] == 2 * loc2.descriptors.shape[1]
    for i in (0, 1):
        single = loc1.localize(_pano(i))
        # one crop: the two look-alikes' yaw-0 crops are the same image, a tie at the top
        tied = {loc1.source_ids[r] for r in np.flatnonzero(loc1._sims >= single.similarity - 1e-4)}
        assert tied == {"000000@yaw0", "000001@yaw0"}
        est = loc2.localize(_pano(i))
        assert est.reference_id == f"{i:06d}@yaw0"
        assert (est.coarse_x, est.coarse_y) == pytest.approx(POSITIONS[i], abs=1e-4)
        # the place similarity is the mean of the two views' cosines (1 and 1 here), and the
        # look-alike's is pulled down by its different view behind
        assert est.similarity == pytest.approx(1.0, abs=1e-3)
        alias = loc2.source_ids.index(f"{1 - i:06d}@yaw0")
        assert loc2._sims[alias] < est.similarity - 0.01
        # stage 1 ran on the view behind, cut as the map's yaw-180 crop; the track (and so
        # stage 2) keeps the boresight crop's feature
        back = cv2.cvtColor(crop_for_map(_alias_panos()[i], 180), cv2.COLOR_BGR2RGB) / 255.0
        assert np.allclose(loc2._input[1], back.transpose(2, 0, 1), atol=1e-6)
        fwd = loc2.stage1.run(["feature"], {"image": loc2._input[:1]})[0][0]
        assert np.allclose(loc2.tracker.history[-1][0], fwd, atol=1e-5)


def test_place_similarity_is_the_mean_of_the_view_cosines(bundles):
    two, _ = bundles
    loc = Localizer(load_bundle(two, contract=True))
    loc.localize(_pano(2))
    q = [loc.stage1.run(["descriptor"], {"image": loc._input[n:n + 1]})[0][0] for n in (0, 1)]
    q = [v / np.linalg.norm(v) for v in q]
    row0 = loc.source_ids.index("000000@yaw0")
    row180 = loc.source_ids.index("000000@yaw180")
    want = 0.5 * (loc.descriptors[row0] @ q[0] + loc.descriptors[row180] @ q[1])
    assert loc._sims[row0] == pytest.approx(want, abs=1e-4)


def test_a_perspective_frame_keeps_the_single_crop(bundles):
    two, _ = bundles
    loc = Localizer(load_bundle(two, contract=True))
    crop = crop_for_map(_alias_panos()[2], 0)          # a map-style crop: one view only
    est = loc.localize(Frame(0, crop, "perspective", None, None, 0))
    assert est.reference_id == "000002@yaw0"
    assert est.similarity == pytest.approx(1.0, abs=1e-3)    # a plain crop cosine


def test_single_view_config_retrieves_with_the_boresight_crop(bundles):
    two, _ = bundles
    loc = Localizer(load_bundle(two, contract=True), config=LocalizerConfig(single_view=True))
    est = loc.localize(_pano(1))
    tied = {loc.source_ids[r] for r in np.flatnonzero(loc._sims >= est.similarity - 1e-4)}
    assert tied == {"000000@yaw0", "000001@yaw0"}      # the look-alikes again


def test_a_map_without_the_views_is_refused(bundles, tmp_path):
    import shutil

    _, one = bundles
    b = tmp_path / "noviews"
    shutil.copytree(one, b)
    m = json.loads((b / "manifest.json").read_text())
    m["retrieval"] = {"view_offsets_deg": [0, 180]}
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UserError, match="view_partners must be") as err:
        Localizer(load_bundle(b, contract=True))
    assert "\n" not in str(err.value)
    m["retrieval"] = {"view_offsets_deg": [90, 180]}
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UserError, match="must list degrees starting with 0"):
        Localizer(load_bundle(b, contract=True))


def _confidence(bias: float) -> dict:
    return {"features": ["sim_top1", "margin", "log_r1_hist_dist", "log_est_pinit_dist",
                         "w_max"], "mean": [0.0] * 5, "std": [1.0] * 5,
            "weights": [0.0] * 5, "bias": bias, "threshold_m": 0.5}


def test_single_crop_retrieval_gets_its_own_calibrated_confidence(bundles, tmp_path):
    """The views' confidence model is fitted on place similarities; a frame retrieved with the
    boresight crop alone (single_view, a perspective camera) uses the manifest's single-view
    model, or the views' model when the manifest has none."""
    import shutil

    two, _ = bundles
    b = tmp_path / "conf"
    shutil.copytree(two, b)
    m = json.loads((b / "manifest.json").read_text())
    m["confidence"] = _confidence(3.0) | {"single_view": _confidence(-3.0)}
    (b / "manifest.json").write_text(json.dumps(m))
    views_p, single_p = 1 / (1 + np.exp(-3.0)), 1 / (1 + np.exp(3.0))

    def third(config=None, kind="pano"):
        loc = Localizer(load_bundle(b, contract=True), config=config)
        image = _alias_panos()[2] if kind == "pano" else crop_for_map(_alias_panos()[2], 0)
        out = [loc.localize(Frame(s * 200_000_000, image, kind, None, None, s)) for s in range(3)]
        assert out[2].stage2_ran
        return out[2]

    est = third()
    assert est.confidence == pytest.approx(views_p, abs=1e-6) and est.status == "ok"
    est = third(LocalizerConfig(single_view=True))
    assert est.confidence == pytest.approx(single_p, abs=1e-6) and est.status == "coarse"
    est = third(kind="perspective")
    assert est.confidence == pytest.approx(single_p, abs=1e-6)
    m["confidence"] = _confidence(3.0)
    (b / "manifest.json").write_text(json.dumps(m))
    assert third(LocalizerConfig(single_view=True)).confidence == pytest.approx(views_p, abs=1e-6)


def test_a_frame_whose_view_behind_finds_another_place_is_not_ok(tmp_path):
    """core/policy.py's views' agreement: the place is retrieved with both views, but the view
    behind, on its own, finds a crop elsewhere; stage 2 runs, the confidence is high, and the
    frame still goes out as "coarse" while the same place seen whole goes out "ok"."""
    import shutil

    a, b, c = (pano_image(s, W, H) for s in (310, 311, 312))
    rng = np.random.default_rng(0)
    # the map's C sees, behind it, nearly what A sees behind it
    for side in (slice(0, BACK), slice(W - BACK, W)):
        c[:, side] = np.clip(a[:, side].astype(int) + rng.integers(-6, 7, a[:, side].shape),
                             0, 255).astype(np.uint8)
    bundle = build_bundle(tmp_path / "map", [a, b, c], POSITIONS, ["L2"] * 3,
                          view_offsets=(0, 180))
    m = json.loads((bundle / "manifest.json").read_text())
    m["confidence"] = _confidence(3.0)
    (bundle / "manifest.json").write_text(json.dumps(m))
    query = c.copy()                   # C ahead, exactly A behind
    for side in (slice(0, BACK), slice(W - BACK, W)):
        query[:, side] = a[:, side]

    def third(image):
        loc = Localizer(load_bundle(bundle, contract=True))
        out = [loc.localize(Frame(s * 200_000_000, image, "pano", None, None, s))
               for s in range(3)]
        assert out[2].stage2_ran and out[2].confidence > 0.9
        return loc, out[2]

    loc, whole = third(c)
    assert whole.reference_id == "000002@yaw0" and whole.status == "ok"
    loc, est = third(query)
    assert est.reference_id == "000002@yaw0"         # both views together: C
    behind = loc.stage1.run(["descriptor"], {"image": loc._input[1:2]})[0][0]
    back = loc._searcher(1).search(behind / np.linalg.norm(behind), 1)[0][0]
    assert loc.source_ids[back] == "000000@yaw180"   # the view behind alone: A, 17 m away
    assert est.status == "coarse"

"""The localizer on ONNX Runtime against a tiny contract-honouring bundle: retrieval, the
two-frame history fed to stage 2, coarse before the history fills, deck hysteresis,
confidence/lost, perspective cameras, and bundles refused at start."""
from __future__ import annotations

import json

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from edge_testkit import build_bundle, pano_image
from proteus_edge.core.bundle import load_bundle
from proteus_edge.core.tracker import DeckVote
from proteus_edge.edge.localizer import Localizer, LocalizerConfig
from proteus_edge.edge.sources import Frame
from proteus_edge.core.errors import UserError

N_L2, N_L3 = 8, 3
# a walk: consecutive places ~1 m apart, so the tracker (gate 3 m) accepts them as one track
POSITIONS = [(1.0 * i, 25.0 + 0.4 * i) for i in range(N_L2)] + \
            [(10.0 + 1.0 * i, 75.0) for i in range(N_L3)]
DECKS = ["L2"] * N_L2 + ["L3"] * N_L3


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    panos = [pano_image(100 + i) for i in range(N_L2 + N_L3)]
    return build_bundle(tmp_path_factory.mktemp("bundle") / "b", panos, POSITIONS, DECKS)


def _frame(i: int, seq: int = 0) -> Frame:
    return Frame(seq * 200_000_000, pano_image(100 + i), "pano", None, None, seq)


def test_retrieval_history_and_stage2_wiring(bundle_dir):
    loc = Localizer(load_bundle(bundle_dir, contract=True))
    estimates = [loc.localize(_frame(i, i)) for i in range(5)]
    for i, est in enumerate(estimates):
        assert est.reference_id == f"{i:06d}@yaw0"            # the same place, the same view
        assert (est.coarse_x, est.coarse_y) == pytest.approx(POSITIONS[i], abs=1e-4)
        assert est.deck == "L2" and est.deck_index == 2
        assert set(est.latency_ms) >= {"crop", "stage1", "retrieval", "stage2"}
    assert [e.status for e in estimates] == ["coarse", "coarse", "ok", "ok", "ok"]
    # coarse frames output the stage-1 position itself
    assert (estimates[1].x, estimates[1].y) == pytest.approx(POSITIONS[1], abs=1e-4)
    # stage 2 (the test graph: 0.5 retrieved + 0.3 previous + 0.2 the one before) gets the
    # *estimated* positions of the previous frames, most recent first
    for t in (2, 3, 4):
        want = 0.5 * np.array(POSITIONS[t]) + 0.3 * np.array([estimates[t - 1].x, estimates[t - 1].y]) \
            + 0.2 * np.array([estimates[t - 2].x, estimates[t - 2].y])
        assert (estimates[t].x, estimates[t].y) == pytest.approx(tuple(want), abs=1e-3)
    assert all(e.confidence > 0.5 for e in estimates)
    loc.reset()
    assert loc.localize(_frame(5, 5)).status == "coarse"


def test_numpy_blas_runs_on_the_localizer_threads(bundle_dir):
    """The retrieval matmul's BLAS is pinned to the localizer's thread count, clamped to 1."""
    blas = lambda: {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    if not blas():
        pytest.skip("numpy has no BLAS that threadpoolctl can see")
    with threadpool_limits(limits=None):         # puts numpy's own setting back afterwards
        Localizer(load_bundle(bundle_dir, contract=True), threads=2)
        assert blas() == {2}
        Localizer(load_bundle(bundle_dir, contract=True), threads=0)
        assert blas() == {1}


def test_map_features_stay_half_precision_and_reach_stage2_exactly(bundle_dir):
    loc = Localizer(load_bundle(bundle_dir, contract=True))
    stored = np.load(bundle_dir / "map.npz")["features"]
    assert stored.dtype == np.float16 and loc.features.dtype == np.float16   # no f32 copy
    for i in range(3):
        est = loc.localize(_frame(i, i))
    assert est.status == "ok"                # stage 2 ran on this frame
    row = loc._rf[0, 0]                      # the retrieved crop's feature, as stage 2 got it
    assert row.dtype == np.float32
    assert np.array_equal(row, stored[est.reference_index].astype(np.float32))


def test_calibrated_confidence_from_the_manifest(bundle_dir, tmp_path):
    """The logistic confidence of model/confidence.py, carried in the manifest, replaces the
    retrieval heuristic once stage 2 runs; below ok_confidence the status stays coarse."""
    b = _copy(bundle_dir, tmp_path / "cal")
    model = {"features": ["sim_top1", "margin", "log_r1_hist_dist", "log_est_pinit_dist",
                          "w_max"], "mean": [0.0] * 5, "std": [1.0] * 5,
             "weights": [4.0, 0.0, 0.0, 0.0, 2.0], "bias": -3.0, "threshold_m": 0.5}
    _rewrite_manifest(b, lambda m: m.update(confidence=model))
    loc = Localizer(load_bundle(b, contract=True))
    assert loc.calibrated is not None
    est = [loc.localize(_frame(i, i)) for i in range(3)]
    want = 1.0 / (1.0 + np.exp(-(4.0 * est[2].similarity + 2.0 * 0.5 - 3.0)))   # w_max = 0.5
    assert est[2].status == "ok" and est[2].confidence == pytest.approx(want, abs=1e-5)
    assert est[0].confidence != pytest.approx(want, abs=1e-3)   # coarse frames: heuristic
    model["bias"] = -30.0
    _rewrite_manifest(b, lambda m: m.update(confidence=model))
    loc = Localizer(load_bundle(b, contract=True))
    est = [loc.localize(_frame(i, i)) for i in range(3)]
    assert est[2].status == "coarse" and est[2].confidence < 0.01


def test_one_odd_frame_does_not_flip_the_deck(bundle_dir):
    loc = Localizer(load_bundle(bundle_dir, contract=True),
                    config=LocalizerConfig(top_k=40, deck_switch_frames=3))
    seq = [0, 1, 2, 8, 3, 9, 10, 8, 4]
    out = [loc.localize(_frame(i, s)) for s, i in enumerate(seq)]
    decks = [e.deck for e in out]
    assert decks == ["L2", "L2", "L2", "L2", "L2", "L2", "L2", "L3", "L3"]
    assert out[3].reference_id.split("@")[0] != "000008"      # held deck: best L2 reference
    assert out[7].deck_switched and out[7].status == "coarse"   # history cleared on the switch
    assert out[7].reference_id == "000008@yaw0"


def test_a_deck_in_doubt_is_never_ok_and_caps_the_confidence(bundle_dir):
    loc = Localizer(load_bundle(bundle_dir, contract=True),
                    config=LocalizerConfig(top_k=40, doubt_frames=5, doubt_confidence=0.4))
    seq = [0, 1, 2, 8, 3, 4, 5, 6, 7]       # one frame whose top-1 is on L3
    out = [loc.localize(_frame(i, s)) for s, i in enumerate(seq)]
    assert [e.deck for e in out] == ["L2"] * 9
    # the L3 frame is lost (another place clearly better), the track restarts, and stage 2
    # runs again while that vote is among the last 5: not ok, confidence capped
    assert [e.status for e in out] == ["coarse", "coarse", "ok", "lost", "coarse", "coarse",
                                       "coarse", "coarse", "ok"]
    assert out[6].stage2_ran and out[7].stage2_ran
    assert all(e.confidence <= 0.4 for e in out[3:8]) and out[8].confidence > 0.5


def test_deck_vote_hysteresis():
    vote = DeckVote(3)
    assert [vote.update(d)[0] for d in [1, 1, 2, 1, 2, 2, 2, 1]] == [1, 1, 1, 1, 1, 1, 2, 2]
    vote.hint(3)
    assert vote.update(2) == (3, False)


def test_an_unknown_view_is_lost_and_clears_the_history(bundle_dir):
    loc = Localizer(load_bundle(bundle_dir, contract=True),
                    config=LocalizerConfig(min_similarity=0.95))
    for i in range(3):
        loc.localize(_frame(i, i))
    rng = np.random.default_rng(7)
    noise = rng.integers(0, 255, (256, 512, 3), dtype=np.uint8)
    est = loc.localize(Frame(0, noise, "pano", None, None, 9))
    assert est.status == "lost" and len(loc.history) == 0
    assert loc.localize(_frame(3, 10)).status == "coarse"


def test_perspective_frame_goes_through_the_camera_calibration(bundle_dir):
    loc = Localizer(load_bundle(bundle_dir, contract=True))
    image = np.full((240, 320, 3), 90, np.uint8)
    image[:, :160] = 200
    crop, azimuth = loc.make_query(Frame(0, image, "perspective", None, None, 0))
    assert crop.shape == (64, 64, 3) and azimuth == 0.0
    assert crop[32, 20, 0] == 200 and crop[32, 44, 0] == 90      # left stays left
    assert crop[32, 1].max() == 0        # a 90° camera does not see the 120° crop's edges
    # an image already in the map's crop geometry (dataset crops, selftest frames) passes as is
    ready = np.full((64, 64, 3), 7, np.uint8)
    same, az = loc.make_query(Frame(0, ready, "perspective", 60.0, None, 0))
    assert same is ready and az == 60.0
    with pytest.raises(UserError, match="calib.yaml is for 320x240"):
        loc.make_query(Frame(0, np.zeros((100, 100, 3), np.uint8), "perspective", None, None, 0))


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def _rewrite_manifest(path, change):
    m = json.loads((path / "manifest.json").read_text())
    change(m)
    (path / "manifest.json").write_text(json.dumps(m))


def test_bundles_are_refused_with_one_line(bundle_dir, tmp_path):
    b = _copy(bundle_dir, tmp_path / "changed")
    data = bytearray((b / "map.npz").read_bytes())
    data[200] ^= 1
    (b / "map.npz").write_bytes(bytes(data))
    cases = [(b, "sha256 differs")]
    b = _copy(bundle_dir, tmp_path / "missing")
    (b / "stage2.onnx").unlink()
    cases.append((b, "stage2.onnx is missing"))
    b = _copy(bundle_dir, tmp_path / "version")
    _rewrite_manifest(b, lambda m: m.update(format_version=7))
    cases.append((b, "unknown bundle format version 7"))
    b = _copy(bundle_dir, tmp_path / "contract")
    _rewrite_manifest(b, lambda m: m["contract"]["stage2"]["inputs"].pop("azimuths"))
    cases.append((b, r"contract.stage2: inputs are .*, the stage-2 contract needs"))
    for path, message in cases:
        with pytest.raises(UserError, match=message) as err:
            Localizer(load_bundle(path, contract=True))
        assert "\n" not in str(err.value)


def test_a_graph_whose_names_break_the_contract_is_refused(bundle_dir, tmp_path):
    """The manifest may promise the contract; the session's own names are checked too."""
    import onnx

    from proteus_edge.core.bundle import write_manifest

    b = _copy(bundle_dir, tmp_path / "names")
    model = onnx.load(str(b / "stage1.onnx"))
    for node in model.graph.node:
        node.output[:] = ["desc" if o == "descriptor" else o for o in node.output]
    model.graph.output[0].name = "desc"
    onnx.save(model, str(b / "stage1.onnx"))
    manifest = json.loads((b / "manifest.json").read_text())
    manifest.pop("files")
    write_manifest(b, manifest)
    with pytest.raises(UserError, match=r"stage1.onnx: no output named 'descriptor' \(outputs: "
                                        r"\['desc', 'feature'\]\)") as err:
        Localizer(load_bundle(b, contract=True))
    assert "\n" not in str(err.value)


def test_a_graph_that_does_not_match_the_manifest_crop_is_refused(bundle_dir, tmp_path):
    b = _copy(bundle_dir, tmp_path / "crop")
    _rewrite_manifest(b, lambda m: m["crop"].update(width=32, height=32))
    with pytest.raises(UserError, match=r"does not take the manifest's crop \[N, 3, 32, 32\]"):
        Localizer(load_bundle(b, contract=True))


def test_manifest_deck_exits_reach_the_tracker(bundle_dir, tmp_path):
    b = _copy(bundle_dir, tmp_path / "exits")
    _rewrite_manifest(b, lambda m: m.update(deck_exits={"L2": [[1.0, 2.0]],
                                                        "L3": [[1.0, 52.0], [4.0, 52.0]]}))
    loc = Localizer(load_bundle(b, contract=True))
    assert set(loc.tracker.exits) == {2, 3} and loc.tracker.exits[3].shape == (2, 2)
    assert Localizer(load_bundle(bundle_dir, contract=True)).tracker.exits is None  # no rule
    _rewrite_manifest(b, lambda m: m.update(deck_exits={"L9": [[0.0, 0.0]]}))
    with pytest.raises(UserError, match="deck_exits is unusable") as err:
        Localizer(load_bundle(b, contract=True))
    assert "\n" not in str(err.value)

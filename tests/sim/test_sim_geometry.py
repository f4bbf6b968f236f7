"""Rendered geometry agrees with the panorama/crop conventions and with the labels."""
import csv

import cv2
import numpy as np
import pytest

from proteus_edge.calib.equirect import CropSpec, crop, six_views
from proteus_edge.core.ship import XHZ_DECKS
from proteus_edge.sim import camera, generate, presets
from proteus_edge.sim.render import Lighting, RenderScene, render_pano
from proteus_edge.sim.runs import make_runs
from proteus_edge.sim.vessel import LEVEL_Z, SHAFT_HALF, Vessel, VesselParams

TINY_SEED = 3          # the seed of the session's tiny generation (conftest.py)


@pytest.fixture(scope="module")
def scene():
    v = Vessel(TINY_SEED, VesselParams(**presets.get("tiny")["vessel"]))
    return v, RenderScene(v, v.geometry()), Lighting(lamp_on=np.ones(len(v.lamps), bool), seed=v.seed)


def _log_lum(img):
    return np.log(img.mean(-1) + 1e-3)


def test_crop_equals_direct_perspective_render(scene):
    v, sc, light = scene
    cam = np.array([v.Lc / 2 + 0.4, 0.1, LEVEL_Z["L2"] + 1.7], np.float32)
    heading = 30.0
    pano = render_pano(sc, cam, heading, 1024, 512, light)
    h = np.radians(heading)
    R = np.array([[np.cos(h), -np.sin(h), 0], [np.sin(h), np.cos(h), 0], [0, 0, 1]], np.float32)
    spec = CropSpec(60.0, 0.0, 120.0, 96, 96)
    direct = sc.shade(cam, (spec.camera_rays().reshape(-1, 3) @ R.T).astype(np.float32), light,
                      2 * np.pi / 1024).reshape(96, 96, 3)
    same = np.corrcoef(_log_lum(crop(pano, spec)).ravel(), _log_lum(direct).ravel())[0, 1]
    other = np.corrcoef(_log_lum(crop(pano, CropSpec(120.0, 0.0, 120.0, 96, 96))).ravel(),
                        _log_lum(direct).ravel())[0, 1]
    assert same > 0.9 and same > other + 0.2, (same, other)


def test_known_object_appears_in_the_crop_whose_yaw_faces_it(scene):
    """The blue DECK 1 sign on the stairwell landing's side wall (+y of the camera): with the
    camera heading 150° the sign is at azimuth 150 - 90 = +60° (clockwise), i.e. in yaw_60."""
    v, sc, light = scene
    zb = LEVEL_Z["L1"]
    cam = (v.Lc + 0.75, SHAFT_HALF - 1.3, zb + 1.65)
    hdr = render_pano(sc, cam, 150.0, 1024, 512, light)
    img = camera.expose(hdr, camera.SensorSettings(read_noise=0, shot_noise=0), np.random.default_rng(0))
    views = six_views(img, 120.0, 128)
    blue = {}
    for yaw, view in views.items():
        patch = view[58:70, 58:70].astype(int).reshape(-1, 3).mean(0)      # BGR
        blue[yaw] = patch[0] - patch[2]
    assert max(blue, key=blue.get) == 60, blue
    # a mirrored azimuth convention would put it at yaw 300, a shifted one elsewhere
    assert blue[60] > 40 and blue[60] - blue[300] > 40 and blue[60] - blue[120] > 40, blue


def test_stored_panorama_is_reproduced_from_its_labels(tiny_sim, tmp_path):
    out, report = tiny_sim
    assert report["seed"] == TINY_SEED
    cfg = presets.get("tiny")
    v = Vessel(TINY_SEED, VesselParams(**cfg["vessel"]))
    runs = make_runs(v, cfg, TINY_SEED)
    run_dicts = [{"size": tuple(r.size), "doors": r.doors, "carts": r.carts, "sensor": r.sensor,
                  "lighting": r.lighting(v)} for r in runs]
    generate._worker_init(TINY_SEED, cfg["vessel"], run_dicts, cfg["crop_size"], tuple(cfg["survey_size"]))
    with open(out / "survey" / "008" / "labels.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    # a frame on the flat deck (the first ones are on the stairs up from L1)
    row = rows[len(rows) // 2]
    deck = XHZ_DECKS.by_name(row["deck"])
    x, y = XHZ_DECKS.to_local(deck.name, (float(row["x"]), float(row["y"])))
    z = float(row["cam_z"]) + LEVEL_Z[deck.name]
    frame, heading = int(row["frame"]), float(row["heading_deg"])
    stored = cv2.imread(str(out / "survey" / "008" / "pano" / row["image"])).astype(int)

    def rerender(h):
        _, _, data, *_ = generate._render_task((0, frame, "008", x, y, z, h, 0.0, 0.0, str(tmp_path)))
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).astype(int)

    assert np.abs(rerender(heading) - stored).mean() < 3.0
    assert np.abs(rerender(heading + 25.0) - stored).mean() > 8.0


def test_indoor_views_are_closed_and_see_no_hull_from_inside(scene):
    """From every indoor pose of the survey route no ray escapes to the sky and none hits the
    outer hull (which would mean a wall or a solid block's face inside a room)."""
    from proteus_edge.sim.render import world_dirs

    v, _, _ = scene
    sc = RenderScene(v, v.geometry({"L2.front": "closed", "L3.front": "closed"}))   # seal the house
    cfg = presets.get("tiny")
    survey = make_runs(v, cfg, TINY_SEED)[0]
    hull = v.materials["hull"]
    indoor = [p for p in survey.poses[::10] if p.x > 0.5 and abs(p.y) < 4.3]
    assert len(indoor) > 30
    for p in indoor:
        d = world_dirs(128, 64, p.heading_deg)
        _, prim = sc.cast(np.broadcast_to(np.array([p.x, p.y, p.z_cam], np.float32), d.shape), d)
        assert (prim >= 0).all(), (p.deck, p.x, p.y, p.z_cam)
        assert not (sc.face_material[prim] == hull).any(), (p.deck, p.x, p.y, p.z_cam)

"""The tiny preset's output: layout, labels, XHZ loading, floor plans, report, CLI cache."""
import csv
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from proteus_edge.core.ship import XHZ_DECKS
from proteus_edge.core.xhz import YAWS, XHZDataset

SCENES = {"008", "011", "012", "013", "014", "018"}


def _labels(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_layout_and_vessel_json(tiny_sim):
    out, report = tiny_sim
    for name in ("vessel.json", "report.json", "DONE", "recordings/survey.mcap",
                 "recordings/inspect_01.mcap", "recordings/inspect_02.mcap"):
        assert (out / name).is_file(), name
    for deck in ("L0", "L1", "L2", "L3"):
        img = cv2.imread(str(out / "floorplans" / f"{deck}.png"))
        assert img is not None and img.shape[0] > 100
        # the routes are drawn in colour on a grey floor plan
        assert (np.ptp(img.astype(int), axis=2) > 80).sum() > 200, deck
    vj = json.loads((out / "vessel.json").read_text())
    assert vj["preset"] == "tiny" and vj["decks"] == XHZ_DECKS.to_dict()
    assert vj["crop_hfov_deg"] == 120.0 and vj["sizes"]["crop"] == [128, 128]
    assert set(vj["runs"]) == {"survey", "inspect_01", "inspect_02"}
    night = vj["runs"]["inspect_02"]
    assert night["daylight"] is False and night["lamps_off"] > 0
    assert vj["runs"]["survey"]["lamps_off"] == 0
    assert {p.name for p in (out / "survey").iterdir()} == SCENES
    assert report["frames"]["survey"] == sum(
        len(_labels(out / "survey" / s / "labels.csv")) for s in SCENES)


def test_labels_columns_decks_and_time(tiny_sim):
    out, _ = tiny_sim
    rows = []
    for scene in SCENES:
        rs = _labels(out / "survey" / scene / "labels.csv")
        assert list(rs[0]) == ["image", "frame", "x", "y", "timestamp_ms", "deck", "heading_deg",
                               "cam_z", "run"]
        assert 4 <= len(rs) <= 90, (scene, len(rs))
        deck = XHZ_DECKS.for_scene(scene)
        for r in rs:
            assert r["deck"] == deck.name and r["run"] == "survey"
            assert r["image"] == f"{scene}_{int(r['frame']):06d}.jpg"
            # deck-local y stays within the hull: the deck offset is applied
            assert abs(float(r["y"]) - deck.y_offset) < 8.0
            assert -180.0 <= float(r["heading_deg"]) <= 180.0
        rows += rs
    rows.sort(key=lambda r: int(r["frame"]))
    t = np.array([int(r["timestamp_ms"]) for r in rows])
    # one continuous run at 5 Hz (every 8th sample rendered in the tiny preset)
    assert np.all(np.diff(t) == 1600)
    cam_z = np.array([float(r["cam_z"]) for r in rows])
    assert np.median(cam_z) == pytest.approx(1.70, abs=0.05)
    # every frame is on one deck only, and the survey visits all four, L0 first
    decks = [r["deck"] for r in rows]
    assert decks[0] == "L0" and decks[-1] == "L3"


def test_xhz_reader_loads_survey_and_runs(tiny_sim):
    out, _ = tiny_sim
    ds = XHZDataset.load(out / "survey")
    assert set(ds.scenes) == SCENES
    q, db = ds.query_database("test")
    assert q and all(v.yaw == 0 for v in q)
    img = cv2.imread(str(ds.view_path(q[0])))
    assert img.shape == (128, 128, 3)
    pano = cv2.imread(str(ds.pano_path(q[0].frame)))
    assert pano.shape == (256, 512, 3)
    for run in ("inspect_01", "inspect_02"):
        rds = XHZDataset.load(out / "runs" / run)
        assert rds.frames() and all(f.extra["run"] == run for f in rds.frames())
        # runs are at other times than the survey: no image is shared with the database
        assert min(f.timestamp_ms for f in rds.frames()) > max(f.timestamp_ms for f in ds.frames())
    # inspection_01 crosses decks (L1 -> stairs -> L2): frames filed under both scenes
    assert {"011", "008"} <= set(XHZDataset.load(out / "runs" / "inspect_01").scenes)


def test_report_has_difficulty_per_deck(tiny_sim):
    out, report = tiny_sim
    saved = json.loads((out / "report.json").read_text())
    diff = saved["difficulty"]["survey_test"]
    assert set(diff["per_deck"]) == {"L0", "L1", "L2", "L3"}
    for deck, r in diff["per_deck"].items():
        assert r["queries"] > 0
        assert 0.0 <= r["nearest_farther_than_0.5m"] <= 1.0 and 0.0 <= r["cross_deck"] <= 1.0
        assert r["r_at_1"] == pytest.approx(1 - r["nearest_farther_than_0.5m"], abs=1e-3)
    assert set(saved["difficulty"]["inspection_vs_survey"]) == {"inspect_01", "inspect_02"}
    assert saved["times_s"]["total"] > 0 and saved["frames_total"] == sum(saved["frames"].values())


def test_cli_skips_complete_output_and_rejects_bad_size(tiny_sim, tmp_path):
    out, _ = tiny_sim
    before = (out / "survey" / "011" / "labels.csv").stat().st_mtime_ns
    res = subprocess.run([sys.executable, "-m", "proteus_edge", "sim", "--preset", "tiny", "--seed",
                          "3", "--out", str(out), "--json", str(tmp_path / "r.json")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "already complete" in res.stdout and "survey test" in res.stdout
    assert (out / "survey" / "011" / "labels.csv").stat().st_mtime_ns == before
    assert json.loads((tmp_path / "r.json").read_text())["cached"] is True
    bad = subprocess.run([sys.executable, "-m", "proteus_edge", "sim", "--preset", "tiny",
                          "--out", str(tmp_path / "x"), "--size", "640x480"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "twice as wide as high" in bad.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_partial_output_is_regenerated(tiny_sim, tmp_path):
    """An interrupted generation (no DONE marker, half the files) is redone from scratch and
    ends identical to a complete one."""
    import shutil

    from proteus_edge.sim import generate

    out, report = tiny_sim
    partial = tmp_path / "tiny"
    shutil.copytree(out, partial)
    (partial / "DONE").unlink()
    (partial / "survey" / "011" / "labels.csv").write_text("image,frame\n")      # truncated
    shutil.rmtree(partial / "runs" / "inspect_02")
    (partial / "survey" / "011" / "pano" / "stale.jpg").write_bytes(b"old")
    again = generate.main("tiny", report["seed"], partial, workers=2, show_progress=False)
    assert again["cached"] is False and (partial / "DONE").is_file()
    assert not (partial / "survey" / "011" / "pano" / "stale.jpg").exists()
    for scene in SCENES:
        assert (partial / "survey" / scene / "labels.csv").read_bytes() == \
            (out / "survey" / scene / "labels.csv").read_bytes()
    assert XHZDataset.load(partial / "runs" / "inspect_02").frames()

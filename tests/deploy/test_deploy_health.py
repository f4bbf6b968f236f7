"""Flashing with the real health check: `proteus-edge selftest` on a bundle that localizes its
recorded frames (ONNX Runtime, the edge Localizer), and an automatic rollback when it fails."""
import json
import sys
from pathlib import Path

import cv2
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "edge"))
from edge_testkit import build_bundle, crop_for_map, pano_image, truth_xy  # noqa: E402

from proteus_edge.core.errors import UserError  # noqa: E402
from proteus_edge.deploy.flash import FlashRolledBack, Layout, flash, rollback  # noqa: E402
from proteus_edge.deploy.selftest import selftest  # noqa: E402
from proteus_edge.core.bundle import sign_bundle, write_manifest  # noqa: E402

N = 8


def real_bundle(out: Path, budget_ms: float, kind: str = "crop",
                target_ms: float | None = None, key: Path | None = None) -> Path:
    """The edge test bundle plus three recorded frames for selftest and a latency budget:
    `kind` "pano" records the panoramas (a bundle retrieving with front and back views, as the
    export writes for a survey with panoramas), "crop" the yaw-0 crops (one view); signed with
    `key`."""
    panos = [pano_image(i) for i in range(N)]
    build_bundle(out, panos, [truth_xy(i) for i in range(N)], ["L2"] * N,
                 view_offsets=(0, 180) if kind == "pano" else None)
    (out / "selftest").mkdir()
    frames = []
    for k, i in enumerate((3, 4, 5)):
        image = panos[i] if kind == "pano" else crop_for_map(panos[i], 0)
        cv2.imwrite(str(out / f"selftest/{k:03d}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        x, y = truth_xy(i)
        frames.append({"image": f"selftest/{k:03d}.jpg", "kind": kind, "x": x, "y": y,
                       "deck": "L2", "azimuth_deg": 0.0, "t_ms": 1000 + 200 * k})
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.pop("files")
    manifest.update(selftest=frames, latency_budget_ms=budget_ms)
    if target_ms is not None:
        manifest["latency_target_ms"] = target_ms
    write_manifest(out, manifest)
    if key is not None:
        sign_bundle(out, key)
    return out


@pytest.mark.parametrize("kind, views", [("crop", 1), ("pano", 2)])
def test_selftest_localizes_the_recorded_frames(tmp_path, kind, views, fleet_key):
    report = selftest(real_bundle(tmp_path / "b", budget_ms=1000.0, kind=kind, key=fleet_key[0]),
                      key=fleet_key[1], repeat=9)
    assert report["healthy"], report["problems"]
    assert report["status"] == "ok" and report["deck"] == "L2"
    assert report["error_m"] < 5.0 and report["timed_frames"] == 9
    # the panoramas ran the 360° camera's path: cut on the device, retrieved with both views
    assert report["views"] == views
    assert report["trust"]["signature_verified"] and report["trust"]["key"] == "fleet"


def test_the_health_check_runs_with_the_robots_threads(tmp_path, robot, fleet_key):
    """flash --threads: the robot's runtime threads, which the latency budget is judged on."""
    report = flash(real_bundle(tmp_path / "b", budget_ms=1000.0, key=fleet_key[0]), robot,
                   threads=2)
    assert report["health_check"]["ok"]
    assert "on 2 threads" in report["health_check"]["message"]
    assert selftest(tmp_path / "b", key=fleet_key[1], repeat=3, threads=2)["threads"] == 2


def test_a_p99_over_the_target_but_within_the_budget_is_reported_not_failed(tmp_path, robot,
                                                                             fleet_key):
    """The budget is the frame period (the loop would drop frames); the target is the edge's
    50 ms goal: a robot over it still localizes every frame, so the release stays."""
    report = flash(real_bundle(tmp_path / "b", budget_ms=1000.0, target_ms=0.001,
                               key=fleet_key[0]), robot)
    assert report["health_check"]["ok"] and report["current"] == report["release"]
    assert "over the 0 ms target" in report["health_check"]["message"]
    within = selftest(real_bundle(tmp_path / "c", budget_ms=1000.0, target_ms=1000.0),
                      allow_unsigned=True, repeat=3)
    assert within["healthy"] and not within["over_target"]


def test_flash_rolls_back_when_selftest_fails(tmp_path, robot, fleet_key):
    root = robot
    good = flash(real_bundle(tmp_path / "good", budget_ms=1000.0, key=fleet_key[0]), root)
    assert good["health_check"]["ok"] and "selftest OK" in good["health_check"]["message"]
    # A budget no machine meets: the real selftest fails on latency after the switch.
    with pytest.raises(FlashRolledBack,
                       match=r"localize p99 .* over the 0 ms budget on 1 thread") as err:
        flash(real_bundle(tmp_path / "slow", budget_ms=0.001, key=fleet_key[0]), root)
    assert err.value.report["rolled_back"]
    layout = Layout(root)
    assert layout.current_release() == good["release"]
    assert [p.name for p in layout.releases.iterdir()] == [good["release"]]
    assert layout.history() == [good["release"]]


def test_rollback_runs_the_selftest_on_the_target_before_switching(tmp_path, robot, fleet_key):
    """flash --rollback verifies the previous release and runs its selftest first: one that
    fails it is refused and the running release stays."""
    slow = flash(real_bundle(tmp_path / "slow", budget_ms=0.001, key=fleet_key[0]), robot,
                 health_check=None)["release"]                  # flashed --no-health-check
    good = flash(real_bundle(tmp_path / "good", budget_ms=1000.0, key=fleet_key[0]), robot)
    with pytest.raises(UserError, match=rf"health check of release {slow} failed .*over the 0 "
                                        rf"ms budget.*rollback refused"):
        rollback(robot)
    assert Layout(robot).current_release() == good["release"]
    newer = flash(real_bundle(tmp_path / "newer", budget_ms=900.0, key=fleet_key[0]), robot)
    assert newer["release"] != good["release"]
    back = rollback(robot)
    assert back["current"] == good["release"] and back["previous"] == newer["release"]
    assert back["health_check"]["ok"] and "selftest OK" in back["health_check"]["message"]
    assert Layout(robot).current_release() == good["release"]

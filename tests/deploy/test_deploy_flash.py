"""Flashing: atomic switch, verification before switching, rollback, and the failure cases,
each of which must leave the previous release running and intact."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proteus_edge.core.bundle import generate_keypair, load_bundle, pack_bundle, sign_bundle
from proteus_edge.core.errors import UserError
from proteus_edge.deploy.flash import FlashRolledBack, Layout, flash, rollback
from proteus_edge.deploy.trust import add_key

NO_HEALTH = dict(health_check=None)


def test_flash_switch_keep_and_rollback(tmp_path, robot, bundles, release_tag):
    root = robot
    ids = []
    for tag in "abcd":
        report = flash(bundles(tag), root, keep=2, **NO_HEALTH)
        ids.append(report["release"])
        assert release_tag(root) == tag
        assert os.readlink(root / "opt/proteus-edge/current") == f"releases/{report['release']}"
    layout = Layout(root)
    assert sorted(p.name for p in layout.releases.iterdir()) == sorted(ids[-2:])
    assert layout.history() == ids[-2:]
    report = rollback(root, **NO_HEALTH)
    assert (report["previous"], report["current"]) == (ids[3], ids[2])
    assert release_tag(root) == "c"
    with pytest.raises(UserError, match="no previous release"):
        rollback(tmp_path / "empty", **NO_HEALTH)


def test_tar_and_directory_give_the_same_release(tmp_path, robot, bundles, release_tag):
    b = bundles("t")
    tar1, tar2 = pack_bundle(b, tmp_path / "b1.tar"), pack_bundle(b, tmp_path / "b2.tar")
    assert tar1.read_bytes() == tar2.read_bytes()          # reproducible packing
    report = flash(tar1, robot, **NO_HEALTH)
    assert release_tag(robot) == "t" and report["release"] == load_bundle(b).id


def test_tampered_file_is_refused_before_switching(robot, bundles, release_tag):
    root = robot
    good = flash(bundles("good"), root, **NO_HEALTH)["release"]
    bad = bundles("bad")
    data = bytearray((bad / "stage2.onnx").read_bytes())
    data[3] ^= 0x01
    (bad / "stage2.onnx").write_bytes(bytes(data))
    with pytest.raises(UserError, match="stage2.onnx: sha256 differs"):
        flash(bad, root, **NO_HEALTH)
    layout = Layout(root)
    assert layout.current_release() == good and release_tag(root) == "good"
    assert [p.name for p in layout.releases.iterdir()] == [good]
    assert not any(layout.staging.iterdir())


def test_key_replaces_the_trust_store_for_one_flash(tmp_path, robot, bundles, release_tag):
    """--key PUB: this flash trusts that key instead of the store, and the report says so."""
    priv, pub = generate_keypair(tmp_path / "keys" / "lab")
    lab = bundles("lab", signed=False)
    sign_bundle(lab, priv)
    with pytest.raises(UserError, match="does not match any trusted key"):
        flash(lab, robot, **NO_HEALTH)
    report = flash(lab, robot, key=pub, **NO_HEALTH)
    assert release_tag(robot) == "lab"
    assert report["trust"]["trusted_by"] == f"--key {pub}" and report["trust"]["key"] == "lab"
    # ...and only that key: a bundle of the store's key is refused with --key
    with pytest.raises(UserError, match="signature does not match the key"):
        flash(bundles("fleet"), robot, key=pub, **NO_HEALTH)


def test_failing_health_check_rolls_back_by_itself(robot, bundles, release_tag):
    root = robot
    good = flash(bundles("good"), root, **NO_HEALTH)["release"]
    seen = []

    def health(release: Path):
        seen.append(json.loads((release / "manifest.json").read_text())["tag"])
        return False, "stage-1 p99 latency 80 ms over the 50 ms budget"

    with pytest.raises(FlashRolledBack, match="80 ms over the 50 ms budget") as err:
        flash(bundles("slow"), root, health_check=health)
    assert seen == ["slow"]                      # the check ran on the switched release
    assert err.value.report["rolled_back"] and err.value.report["current"] == good
    assert Layout(root).current_release() == good and release_tag(root) == "good"
    assert [p.name for p in Layout(root).releases.iterdir()] == [good]


def test_killed_copy_leaves_previous_release(robot, bundles, release_tag):
    root = robot
    good = flash(bundles("good"), root, **NO_HEALTH)["release"]
    big = bundles("big", payload_mb=200)
    proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "flash", str(big), "--root",
                             str(root), "--no-health-check"], stderr=subprocess.PIPE)
    staging = Layout(root).staging
    deadline = time.monotonic() + 60
    while not any(staging.glob("*/payload.bin")) and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert any(staging.iterdir()), "the kill should have landed mid-copy"
    assert Layout(root).current_release() == good and release_tag(root) == "good"
    # The next flash removes the partial copy and installs normally.
    report = flash(bundles("next"), root, **NO_HEALTH)
    assert report["stale_staging_removed"] and release_tag(root) == "next"
    assert not any(staging.iterdir())


def test_full_disk_leaves_previous_release(tmp_path, fleet_key, bundles, release_tag):
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.decode().strip()})")
    try:
        add_key(mnt, fleet_key[1])
        good = flash(bundles("good"), mnt, **NO_HEALTH)["release"]
        with pytest.raises(UserError, match="no space left on device.*untouched"):
            flash(bundles("huge", payload_mb=8), mnt, **NO_HEALTH)
        layout = Layout(mnt)
        assert layout.current_release() == good and release_tag(mnt) == "good"
        assert not any(layout.staging.iterdir())
        assert [p.name for p in layout.releases.iterdir()] == [good]
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_cli_errors_are_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "proteus_edge", "flash", str(tmp_path / "nope"),
                           "--root", str(tmp_path / "r")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"proteus-edge flash: error: bundle {tmp_path / 'nope'} does not exist"]


def _systemctl(tmp_path, state: str) -> Path:
    """A stand-in for systemctl (no systemd runs the test machine): it logs each call and
    answers is-active with `state`."""
    script = tmp_path / "systemctl"
    script.write_text(f'#!/bin/sh\necho "$@" >> {tmp_path / "systemctl.log"}\n'
                      f'[ "$1" = is-active ] && echo {state}\nexit 0\n')
    script.chmod(0o755)
    return script


def test_flash_restarts_the_service_and_rolls_back_when_it_does_not_come(tmp_path, robot,
                                                                           bundles, release_tag):
    good = flash(bundles("good"), robot, **NO_HEALTH, systemctl=str(_systemctl(tmp_path,
                                                                                "active")))
    assert good["service"] == "proteus-edge.service restarted, active"
    (tmp_path / "systemctl.log").unlink()
    with pytest.raises(FlashRolledBack, match="proteus-edge.service is failed after the restart; "
                                              f"rolled back to {good['release']}"):
        flash(bundles("bad"), robot, **NO_HEALTH,
              systemctl=str(_systemctl(tmp_path, "failed")))
    assert release_tag(robot) == "good" and Layout(robot).state()["pending"] is None
    # restarted on the new release, then again on the one rolled back to
    assert (tmp_path / "systemctl.log").read_text().split("\n").count(
        "restart proteus-edge.service") == 2

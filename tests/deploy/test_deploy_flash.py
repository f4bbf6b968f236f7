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

NO_HEALTH = dict(health_check=None)


def test_flash_switch_keep_and_rollback(tmp_path, bundles, release_tag):
    root = tmp_path / "robot"
    ids = []
    for tag in "abcd":
        report = flash(bundles(tag), root, keep=2, **NO_HEALTH)
        ids.append(report["release"])
        assert release_tag(root) == tag
        assert os.readlink(root / "opt/proteus-edge/current") == f"releases/{report['release']}"
    layout = Layout(root)
    assert sorted(p.name for p in layout.releases.iterdir()) == sorted(ids[-2:])
    assert layout.history() == ids[-2:]
    report = rollback(root)
    assert (report["previous"], report["current"]) == (ids[3], ids[2])
    assert release_tag(root) == "c"
    with pytest.raises(UserError, match="no previous release"):
        rollback(tmp_path / "empty")


def test_tar_and_directory_give_the_same_release(tmp_path, bundles, release_tag):
    b = bundles("t")
    tar1, tar2 = pack_bundle(b, tmp_path / "b1.tar"), pack_bundle(b, tmp_path / "b2.tar")
    assert tar1.read_bytes() == tar2.read_bytes()          # reproducible packing
    report = flash(tar1, tmp_path / "robot", **NO_HEALTH)
    assert release_tag(tmp_path / "robot") == "t" and report["release"] == load_bundle(b).id


def test_tampered_file_is_refused_before_switching(tmp_path, bundles, release_tag):
    root = tmp_path / "robot"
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


def test_signature_checked_with_the_given_key(tmp_path, bundles, release_tag):
    priv, pub = generate_keypair(tmp_path / "keys" / "signer")
    _, other_pub = generate_keypair(tmp_path / "keys" / "other")
    root = tmp_path / "robot"
    signed = bundles("signed")
    sign_bundle(signed, priv)
    first = flash(signed, root, key=pub, **NO_HEALTH)["release"]
    resigned = bundles("intruder")
    sign_bundle(resigned, tmp_path / "keys" / "other")
    with pytest.raises(UserError, match="signature does not match"):
        flash(resigned, root, key=pub, **NO_HEALTH)
    with pytest.raises(UserError, match="is not signed"):
        flash(bundles("unsigned"), root, key=other_pub, **NO_HEALTH)
    assert Layout(root).current_release() == first


def test_failing_health_check_rolls_back_by_itself(tmp_path, bundles, release_tag):
    root = tmp_path / "robot"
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


def test_killed_copy_leaves_previous_release(tmp_path, bundles, release_tag):
    root = tmp_path / "robot"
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


def test_full_disk_leaves_previous_release(tmp_path, bundles, release_tag):
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.decode().strip()})")
    try:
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

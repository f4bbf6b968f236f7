"""The robot's trust store and release numbers: `proteus-edge trust`, flash, selftest and run
accept only bundles signed with a trusted key (unsigned ones with --allow-unsigned, recorded),
and a robot never goes back to a lower release unless told."""
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from mcap.reader import make_reader

from proteus_edge.core import topics
from proteus_edge.core.bundle import (MANIFEST, SIGNATURE, TrustStore, generate_keypair,
                                      load_bundle, load_public_key, sign_bundle, write_manifest)
from proteus_edge.core.errors import UserError
from proteus_edge.deploy.flash import Layout, flash, rollback
from proteus_edge.deploy.trust import add_key

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "edge"))
from edge_testkit import build_bundle, pano_image, truth_xy, write_recording  # noqa: E402

NO_HEALTH = dict(health_check=None)


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "proteus_edge", *map(str, args)],
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PROTEUS_NO_PROGRESS="1"), **kw)


def error_line(proc) -> str:
    lines = [l for l in proc.stderr.splitlines() if ": error: " in l]   # flash logs its steps
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, \
        proc.stderr
    return lines[0]


# ------------------------------------------------------------------ proteus-edge trust
def test_trust_add_list_remove(tmp_path, fleet_key):
    root = tmp_path / "robot"
    proc = cli("trust", "add", fleet_key[1], "--root", root, "--json", tmp_path / "add.json")
    assert proc.returncode == 0, proc.stderr
    added = json.loads((tmp_path / "add.json").read_text())
    raw = load_public_key(fleet_key[1]).public_bytes(serialization.Encoding.Raw,
                                                    serialization.PublicFormat.Raw)
    fingerprint = hashlib.sha256(raw).hexdigest()[:16]
    store = root / "etc/proteus-edge/trusted"
    assert added == {"name": "fleet", "fingerprint": fingerprint, "added": True,
                     "file": str(store / "fleet.pub"), "store": str(store)}
    assert cli("trust", "add", fleet_key[1], "--root", root).stdout.startswith("already trusted")
    listed = cli("trust", "list", "--root", root, "--json", "-")
    assert json.loads(listed.stdout)["keys"] == [
        {"name": "fleet", "fingerprint": fingerprint, "file": str(store / "fleet.pub")}]
    assert fingerprint in cli("trust", "list", "--root", root).stdout
    # another key under a name taken is refused; under its own name it joins
    _, other = generate_keypair(tmp_path / "k" / "other")
    assert "another key" in error_line(cli("trust", "add", other, "--name", "fleet", "--root",
                                           root))
    assert cli("trust", "add", other, "--root", root).returncode == 0
    assert [k.name for k in TrustStore.under(root).keys()] == ["fleet", "other"]
    assert cli("trust", "remove", "other", "--root", root).returncode == 0
    assert "no trusted key named 'other'" in error_line(cli("trust", "remove", "other",
                                                            "--root", root))
    assert [k.name for k in TrustStore.under(root).keys()] == ["fleet"]


@pytest.mark.parametrize("content", [b"hello\n", b"00" * 31, b"-----BEGIN PUBLIC KEY-----\nxx\n"])
def test_a_file_that_is_no_ed25519_public_key_is_refused_in_one_line(tmp_path, content):
    bad = tmp_path / "fleet.pub"
    bad.write_bytes(content)
    line = error_line(cli("trust", "add", bad, "--root", tmp_path / "robot"))
    assert f"{bad} is not an ed25519 public key" in line
    assert not (tmp_path / "robot/etc/proteus-edge/trusted/fleet.pub").exists()


def test_a_private_key_is_not_a_public_key(tmp_path, fleet_key):
    line = error_line(cli("trust", "add", fleet_key[0], "--root", tmp_path / "robot"))
    assert "is not an ed25519 public key" in line


def test_a_broken_file_in_the_store_refuses_until_removed(robot, bundles):
    (robot / "etc/proteus-edge/trusted/junk.pub").write_text("junk\n")
    with pytest.raises(UserError, match=r"junk.pub is not an ed25519 public key.*trust remove "
                                        r"junk"):
        flash(bundles("a"), robot, **NO_HEALTH)
    assert cli("trust", "remove", "junk", "--root", robot).returncode == 0
    assert flash(bundles("b"), robot, **NO_HEALTH)["trust"]["key"] == "fleet"


# ------------------------------------------------------------------ what flash accepts
def test_no_trust_store_refuses_every_bundle_with_the_hint(tmp_path, bundles):
    root = tmp_path / "bare-robot"
    hint = f"`proteus-edge trust add fleet.pub --root {root}`"
    for bundle in (bundles("signed"), bundles("unsigned", signed=False)):
        with pytest.raises(UserError, match="no trusted key in") as err:
            flash(bundle, root, **NO_HEALTH)
        assert hint in str(err.value) and "\n" not in str(err.value)
    line = error_line(cli("flash", bundles("cli"), "--root", root, "--no-health-check"))
    assert "this robot refuses every bundle" in line and hint in line
    assert Layout(root).current_release() is None


def test_trusted_signature_is_accepted_and_recorded(tmp_path, robot, bundles, release_tag):
    proc = cli("flash", bundles("good"), "--root", robot, "--no-health-check",
               "--json", tmp_path / "flash.json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "flash.json").read_text())
    fingerprint = TrustStore.under(robot).keys()[0].fingerprint
    assert report["trust"] == {"signed": True, "signature_verified": True, "key": "fleet",
                               "fingerprint": fingerprint, "allow_unsigned": False,
                               "trusted_by": f"trust store {robot / 'etc/proteus-edge/trusted'}"}
    assert release_tag(robot) == "good"
    assert "not restarted" in report["service"]          # no systemd unit on a --root tree


def test_zero_signature_is_refused_even_with_allow_unsigned(robot, bundles):
    b = bundles("zero")
    (b / SIGNATURE).write_text("00" * 64 + "\n")
    for allow in (False, True):
        with pytest.raises(UserError, match="signature does not match any trusted key"):
            flash(b, robot, allow_unsigned=allow, **NO_HEALTH)
    (b / SIGNATURE).write_text("not hex\n")
    with pytest.raises(UserError, match="is not a hex ed25519 signature"):
        flash(b, robot, **NO_HEALTH)
    assert Layout(robot).current_release() is None


def test_a_key_the_robot_does_not_trust_is_refused(tmp_path, robot, bundles):
    generate_keypair(tmp_path / "k" / "intruder")
    b = bundles("intruder", signed=False)
    sign_bundle(b, tmp_path / "k" / "intruder")
    with pytest.raises(UserError, match=r"does not match any trusted key \(fleet [0-9a-f]{16}; "
                                        r"trust store .*untouched"):
        flash(b, robot, **NO_HEALTH)
    # a trusted signature over a manifest changed after signing: refused the same way
    good = bundles("changed")
    manifest = json.loads((good / MANIFEST).read_text())
    manifest["tag"] = "changed after signing"
    (good / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="does not match any trusted key"):
        flash(good, robot, **NO_HEALTH)
    assert Layout(robot).current_release() is None


def test_unsigned_needs_allow_unsigned_and_is_recorded(tmp_path, robot, bundles):
    b = bundles("unsigned", signed=False)
    line = error_line(cli("flash", b, "--root", robot, "--no-health-check"))
    assert "is not signed" in line and "--allow-unsigned" in line
    proc = cli("flash", b, "--root", robot, "--no-health-check", "--allow-unsigned",
               "--json", tmp_path / "flash.json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "flash.json").read_text())
    assert report["trust"]["allow_unsigned"] is True and report["trust"]["signed"] is False
    flashed = Layout(robot).state()["events"][-1]
    assert flashed["event"] == "flashed" and flashed["unsigned"] is True


# ------------------------------------------------------------------ selftest and run
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("trust-run")
    n = 6
    write_recording(d / "rec.mcap", n=n)
    bundle = build_bundle(d / "bundle", [pano_image(i) for i in range(n)],
                          [truth_xy(i) for i in range(n)], ["L2"] * n)
    return d / "rec.mcap", bundle


def test_run_accepts_only_trusted_bundles(scene, tmp_path, fleet_key):
    rec, unsigned = scene
    store = tmp_path / "trusted"
    args = ("run", "--bundle", unsigned, "--source", rec, "--speed", "max")
    line = error_line(cli(*args, "--trust-dir", store))
    assert f"no trusted key in {store}" in line and "proteus-edge trust add fleet.pub" in line
    signed = tmp_path / "signed"
    subprocess.run(["cp", "-r", str(unsigned), str(signed)], check=True)
    sign_bundle(signed, fleet_key[0])
    add_key(tmp_path / "robot", fleet_key[1])
    store = tmp_path / "robot/etc/proteus-edge/trusted"
    proc = cli("run", "--bundle", signed, "--source", rec, "--speed", "max", "--trust-dir",
               store, "--json", tmp_path / "run.json")
    assert proc.returncode == 0, proc.stderr
    trust = json.loads((tmp_path / "run.json").read_text())["trust"]
    assert trust["signature_verified"] and trust["key"] == "fleet"
    assert "is not signed" in error_line(cli(*args, "--trust-dir", store))
    # --key replaces the store for one run
    proc = cli("run", "--bundle", signed, "--source", rec, "--speed", "max", "--key",
               fleet_key[1], "--json", tmp_path / "run-key.json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "run-key.json").read_text())["trust"]["trusted_by"] == \
        f"--key {fleet_key[1]}"


def test_run_with_allow_unsigned_records_it_in_report_and_log(scene, tmp_path):
    rec, unsigned = scene
    log, report = tmp_path / "run.mcap", tmp_path / "run.json"
    proc = cli("run", "--bundle", unsigned, "--source", rec, "--speed", "max", "--trust-dir",
               tmp_path / "none", "--allow-unsigned", "--log", log, "--json", report)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(report.read_text())["trust"]["allow_unsigned"] is True
    with open(log, "rb") as fh:
        diagnostics = [json.loads(m.data) for _, _, m in
                       make_reader(fh).iter_messages(topics=[topics.DIAGNOSTICS])]
    recorded = [d["trust"] for d in diagnostics if "trust" in d]
    assert recorded and recorded[0]["allow_unsigned"] is True and not recorded[0]["signed"]


def test_selftest_refuses_an_untrusted_bundle(scene, tmp_path):
    _, unsigned = scene
    line = error_line(cli("selftest", "--bundle", unsigned, "--trust-dir", tmp_path / "none"))
    assert "no trusted key in" in line


# ------------------------------------------------------------------ release numbers
def test_a_lower_release_is_refused_as_a_downgrade(tmp_path, robot, bundles, release_tag):
    flash(bundles("r5", release=5), robot, **NO_HEALTH)
    flash(bundles("r7", release=7), robot, **NO_HEALTH)
    assert Layout(robot).state()["highest_release"] == 7
    older = bundles("r6", release=6)
    line = error_line(cli("flash", older, "--root", robot, "--no-health-check"))
    assert "is release 6, older than release 7 this robot has run" in line
    assert "--allow-downgrade" in line and release_tag(robot) == "r7"
    report = flash(older, robot, allow_downgrade=True, **NO_HEALTH)
    assert report["downgrade"] and release_tag(robot) == "r6"
    state = Layout(robot).state()
    assert state["highest_release"] == 7 and state["events"][-1]["downgrade"] is True
    # the same release number again is no downgrade; a higher one moves the mark
    flash(bundles("r7b", release=7), robot, **NO_HEALTH)
    flash(bundles("r9", release=9), robot, **NO_HEALTH)
    assert Layout(robot).state()["highest_release"] == 9


def test_a_bundle_without_release_counts_as_zero(tmp_path, robot, bundles, fleet_key):
    old = bundles("old", signed=False)
    manifest = json.loads((old / MANIFEST).read_text())
    for key in ("release", "files", "format_version"):
        manifest.pop(key)
    write_manifest(old, manifest)
    raw = json.loads((old / MANIFEST).read_text())
    raw.pop("release")                       # as exported before release numbers
    (old / MANIFEST).write_text(json.dumps(raw))
    sign_bundle(old, fleet_key[0])
    assert load_bundle(old).release == 0
    fresh = tmp_path / "fresh-robot"
    add_key(fresh, fleet_key[1])
    assert flash(old, fresh, **NO_HEALTH)["release_number"] == 0   # nothing higher run here
    flash(bundles("one", release=1), robot, **NO_HEALTH)
    with pytest.raises(UserError, match="is release 0, older than release 1"):
        flash(old, robot, **NO_HEALTH)


def test_rollback_is_the_way_back_and_is_recorded(robot, bundles, release_tag):
    first = flash(bundles("r1", release=1), robot, **NO_HEALTH)["release"]
    second = flash(bundles("r2", release=2), robot, **NO_HEALTH)["release"]
    report = rollback(robot, **NO_HEALTH)
    assert (report["previous"], report["current"]) == (second, first)
    assert release_tag(robot) == "r1" and report["trust"]["key"] == "fleet"
    event = Layout(robot).state()["events"][-1]
    assert event["event"] == "rollback" and (event["previous"], event["release"]) == \
        (second, first)
    assert Layout(robot).state()["highest_release"] == 2       # the rollback keeps the mark


def test_rollback_refuses_a_tampered_previous_release(robot, bundles, release_tag):
    first = flash(bundles("r1", release=1), robot, **NO_HEALTH)["release"]
    flash(bundles("r2", release=2), robot, **NO_HEALTH)
    (Layout(robot).releases / first / "calib.yaml").write_text("model: fisheye\n")
    with pytest.raises(UserError, match=r"calib.yaml: sha256 differs.*rollback refused"):
        rollback(robot, **NO_HEALTH)
    assert release_tag(robot) == "r2"

"""A flash always lands on a good release: `proteus-edge flash` in a subprocess, paused at each
phase (PROTEUS_FLASH_PAUSE_AT) and killed there with SIGKILL, as a power cut would; then `current`
points at a verified release and the service's boot check or the next flash recovers. A signal
during the health check (SIGHUP when the SSH session drops) rolls back before flash exits."""
import json
import signal
import subprocess

import pytest

from proteus_edge.core.bundle import TrustStore, load_bundle
from proteus_edge.core.errors import UserError
from proteus_edge.deploy.flash import PHASES, FlashRolledBack, Layout, boot_check, flash, rollback

NO_HEALTH = dict(health_check=None)
# after these the new release is current but not confirmed: `pending` is set
UNCONFIRMED = ("switched", "health")


def current_tag(root):
    """The tag of the release `current` points at, after verifying it against the store."""
    bundle = load_bundle(Layout(root).current, TrustStore.under(root))
    return bundle.manifest["tag"]


@pytest.mark.parametrize("recover", ["boot", "flash"])
@pytest.mark.parametrize("phase", PHASES)
def test_power_cut_at_every_phase(phase, recover, robot, bundles, paused_flash):
    layout = Layout(robot)
    old = flash(bundles("old"), robot, **NO_HEALTH)["release"]
    new, after = bundles("new"), bundles("next")
    proc = paused_flash(new, robot, phase, "--no-health-check")
    proc.kill()                                               # SIGKILL: nothing runs after it
    proc.wait()
    landed = "old" if PHASES.index(phase) < PHASES.index("switched") else "new"
    assert current_tag(robot) == landed                       # a verified release, old or new
    assert (layout.state()["pending"] is not None) == (phase in ("pending", *UNCONFIRMED))

    if recover == "boot":
        decision = boot_check(layout, TrustStore.under(robot))
        assert decision["fallback"] == (phase in ("pending", *UNCONFIRMED))
        if decision["fallback"]:
            assert "left pending by a flash that did not finish" in decision["message"]
            assert decision["release"] == old and decision["switched"]
        assert current_tag(robot) == ("new" if phase == "committed" else "old")
        assert layout.state()["pending"] is None
    report = flash(after, robot, **NO_HEALTH)
    assert current_tag(robot) == "next" and layout.state()["pending"] is None
    assert not any(layout.staging.iterdir())                  # no stale copy left
    if phase in ("copied", "verified"):
        assert report["stale_staging_removed"]
    if recover == "flash" and phase in ("pending", *UNCONFIRMED):
        assert report["pending_resolved"]["current"] == old
        assert report["previous"] == old                      # a rollback would go to old
    history = layout.history()
    assert history[0] == old and history[-1] == report["release"]
    assert len(history) == (3 if phase == "committed" else 2)
    assert sorted(p.name for p in layout.releases.iterdir()) == sorted(history)


@pytest.mark.parametrize("signum", [signal.SIGHUP, signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_the_health_check_rolls_back(signum, tmp_path, robot, bundles,
                                                     paused_flash):
    old = flash(bundles("old"), robot, **NO_HEALTH)["release"]
    report_path = tmp_path / "flash.json"
    proc = paused_flash(bundles("new"), robot, "health", "--json", str(report_path))
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    err = err.decode()
    name = signal.Signals(signum).name
    assert proc.returncode == 2, err
    assert f"interrupted by {name}" in err and f"rolled back to {old}" in err
    layout = Layout(robot)
    assert current_tag(robot) == "old" and layout.state()["pending"] is None
    assert layout.history() == [old]
    assert [p.name for p in layout.releases.iterdir()] == [old]   # the new copy is gone
    report = json.loads(report_path.read_text())
    assert report["rolled_back"] and report["current"] == old


@pytest.mark.parametrize("failure", [RuntimeError("selftest crashed"),
                                     subprocess.TimeoutExpired("selftest", 300)])
def test_an_exception_in_the_health_check_rolls_back(failure, robot, bundles, release_tag):
    old = flash(bundles("old"), robot, **NO_HEALTH)["release"]

    def health(release):
        raise failure

    with pytest.raises(FlashRolledBack, match=f"{type(failure).__name__}.*rolled back to {old}"):
        flash(bundles("new"), robot, health_check=health)
    assert release_tag(robot) == "old" and Layout(robot).state()["pending"] is None


def test_boot_check_falls_back_when_current_is_tampered(robot, bundles):
    layout = Layout(robot)
    old = flash(bundles("old"), robot, **NO_HEALTH)["release"]
    new = flash(bundles("new"), robot, **NO_HEALTH)["release"]
    (layout.releases / new / "stage1.onnx").write_bytes(b"rot")
    decision = boot_check(layout, TrustStore.under(robot))
    assert decision["fallback"] and decision["release"] == old and decision["refused"] == new
    assert f"current release {new} is refused" in decision["message"]
    assert "stage1.onnx: size 3 differs" in decision["reason"]
    assert current_tag(robot) == "old"
    event = layout.state()["events"][-1]
    assert event["event"] == "boot-fallback" and event["refused"] == new
    # nothing else to fall back to: one line saying so
    (layout.releases / old / "stage1.onnx").write_bytes(b"rot")
    with pytest.raises(UserError, match="no other installed release verifies"):
        boot_check(layout, TrustStore.under(robot))


def test_boot_check_leaves_a_running_flash_alone(robot, bundles, paused_flash):
    """While a flash holds the lock its `pending` is its own, not a leftover."""
    flash(bundles("old"), robot, **NO_HEALTH)
    proc = paused_flash(bundles("new"), robot, "health", "--no-health-check")
    try:
        decision = boot_check(Layout(robot), TrustStore.under(robot))
        assert not decision["fallback"] and current_tag(robot) == "new"
    finally:
        proc.kill()
        proc.wait()


def test_rollback_resolves_a_pending_release(robot, bundles, paused_flash):
    old = flash(bundles("old"), robot, **NO_HEALTH)["release"]
    proc = paused_flash(bundles("new"), robot, "health", "--no-health-check")
    proc.kill()
    proc.wait()
    report = rollback(robot, **NO_HEALTH)
    assert report["current"] == old and report["pending_resolved"]["pending"] != old
    assert current_tag(robot) == "old" and Layout(robot).state()["pending"] is None

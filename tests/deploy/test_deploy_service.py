"""`proteus-edge service`: config.toml → the runtime with a rotating, retained MCAP log."""
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "edge"))
import pytest  # noqa: E402
from edge_testkit import build_bundle, pano_image, truth_xy, write_recording  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from proteus_edge.core.bundle import sign_bundle  # noqa: E402
from proteus_edge.core.errors import UserError  # noqa: E402
from proteus_edge.deploy import service  # noqa: E402
from proteus_edge.deploy.flash import Layout, flash  # noqa: E402
from proteus_edge.deploy.service import load_config, run_config  # noqa: E402
from proteus_edge.edge.app import RunConfig  # noqa: E402

N = 15


def _service(tmp_path, logs: str) -> tuple[subprocess.CompletedProcess, dict]:
    rec = tmp_path / "rec.mcap"
    write_recording(rec, n=N, period_ns=200_000_000)               # 3 s at real time
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N)
    config = tmp_path / "config.toml"
    config.write_text(f'[run]\nbundle = "{bundle}"\nsource = "{rec}"\nrate = 5\n'
                      f'allow_unsigned = true\n\n'
                      f'[logs]\ndirectory = "{tmp_path / "logs"}"\n{logs}')
    proc = subprocess.run([sys.executable, "-m", "proteus_edge", "service", "--config",
                           str(config), "--json", str(tmp_path / "report.json")],
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    return proc, json.loads((tmp_path / "report.json").read_text()) if proc.returncode == 0 else {}


def _poses(path: Path) -> int:
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, f"{path} unfinished"
        return sum(1 for _ in reader.iter_messages(topics=["/localization/pose"]))


def test_logs_rotate_by_age_and_every_file_is_complete(tmp_path):
    proc, report = _service(tmp_path, "rotate_s = 1\nrotate_mb = 100\nmax_total_mb = 100\n"
                                      "min_free_mb = 0\n")
    assert proc.returncode == 0, proc.stderr
    files = sorted((tmp_path / "logs").glob("proteus-*.mcap"))
    assert len(files) >= 3
    assert sum(_poses(f) for f in files) == report["processed"] > 0   # nothing lost at rotation
    for f in files:          # every file with frames draws the ship: the map scene, once, first
        with open(f, "rb") as fh:
            topics = [c.topic for _, c, _ in make_reader(fh).iter_messages(
                topics=["/map/scene", "/localization/pose"])]
        if topics:
            assert topics[0] == "/map/scene" and topics.count("/map/scene") == 1, f


def test_retention_removes_old_logs_never_the_open_one(tmp_path):
    proc, report = _service(tmp_path, "rotate_s = 0.5\nrotate_mb = 100\nmax_total_mb = 0.004\n"
                                      "min_free_mb = 0\n")
    assert proc.returncode == 0, proc.stderr
    files = sorted((tmp_path / "logs").glob("proteus-*.mcap"))
    assert files and files[-1] == Path(report["log"])     # the last one written is kept
    assert sum(f.stat().st_size for f in files[:-1]) <= 4 * 2**10 * 1.05 + 2**12
    # every kept file is a complete MCAP (the open one included). The log rotates on a timer,
    # so the last file may have opened after the last frame and hold no pose: no pose count.
    for f in files:
        _poses(f)
    last = int(files[-1].stem.rsplit("-", 1)[1])
    assert last >= 3                                        # several rotations happened
    assert len(files) < last + 1                            # and old files were removed


def test_bad_config_is_one_line(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('[run]\nsorce = "oak:"\n')
    proc = subprocess.run([sys.executable, "-m", "proteus_edge", "service", "--config",
                           str(config)], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown [run] key sorce (known: bundle, source" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def _run_config(tmp_path, text: str):
    path = tmp_path / "config.toml"
    path.write_text(text)
    return run_config(path, load_config(path), report="r.json")


def test_the_run_table_becomes_a_run_config(tmp_path):
    config = _run_config(tmp_path, '[run]\nsource = "oak:"\nrate = 5\nspeed = 2\nthreads = 3\n'
                                   'single_view = true\nserial = "loop://"\n'
                                   '[logs]\ndirectory = "/tmp/logs"\n')
    assert config == RunConfig(bundle="/opt/proteus-edge/current", source="oak:", rate=5.0,
                               speed=2.0, threads=3, single_view=True, serial="loop://",
                               json="r.json")
    assert type(config.rate) is float
    # the file the package installs is valid as it ships
    shipped = Path(service.__file__).with_name("config.toml")
    assert run_config(shipped, load_config(shipped)).source == "oak:"


@pytest.mark.parametrize("text, message", [
    ('[run]\nsource = "oak:"\nlog = "x.mcap"\n', "unknown [run] key log "),
    ('[run]\nsource = "oak:"\nthreads = 1.5\n', "[run] threads = 1.5: give a whole number"),
    ('[run]\nsource = "oak:"\nrate = "fast"\n', "[run] rate = 'fast': give a number"),
    ('[run]\nsource = "oak:"\nsingle_view = 1\n', "single_view = 1: give true or false"),
    ('[run]\nrate = 5\n', "[run] source is required"),
    ('[run]\nsource = "oak:"\n[logs]\nrotate = 1\n', "unknown [logs] key rotate "),
    ('[run]\nsource = "oak:"\n[log]\n', "unknown key log "),
])
def test_a_bad_key_or_value_is_a_one_line_error_naming_it(tmp_path, text, message):
    with pytest.raises(UserError) as err:
        _run_config(tmp_path, text)
    assert message in str(err.value) and "\n" not in str(err.value)


# ------------------------------------------------------------------ the boot check
@pytest.fixture(scope="module")
def two_releases(tmp_path_factory, fleet_key):
    """Two signed bundles that localize (different maps, so different releases) and a
    recording."""
    d = tmp_path_factory.mktemp("boot")
    out = []
    for name, n in (("old", 6), ("new", 7)):
        b = build_bundle(d / name, [pano_image(i) for i in range(n)],
                         [truth_xy(i) for i in range(n)], ["L2"] * n)
        sign_bundle(b, fleet_key[0])
        out.append(b)
    write_recording(d / "rec.mcap", n=6)
    return out[0], out[1], d / "rec.mcap"


def _boot(tmp_path, robot, rec) -> tuple[subprocess.CompletedProcess, dict]:
    """`proteus-edge service` on the robot's `current`, its trust store by default."""
    config = tmp_path / "config.toml"
    config.write_text(f'[run]\nbundle = "{robot / "opt/proteus-edge/current"}"\n'
                      f'source = "{rec}"\nspeed = "max"\n')
    proc = subprocess.run([sys.executable, "-m", "proteus_edge", "service", "--config",
                           str(config), "--json", str(tmp_path / "report.json")],
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    report = json.loads((tmp_path / "report.json").read_text()) if proc.returncode == 0 else {}
    return proc, report


def _flashed(robot, two_releases):
    old, new, _ = two_releases
    return (flash(old, robot, health_check=None)["release"],
            flash(new, robot, health_check=None)["release"])


def test_service_runs_current_from_the_robots_trust_store(tmp_path, robot, two_releases):
    _, new = _flashed(robot, two_releases)
    proc, report = _boot(tmp_path, robot, two_releases[2])
    assert proc.returncode == 0, proc.stderr
    assert report["bundle_id"] == new and report["boot"]["fallback"] is False
    assert report["trust"]["key"] == "fleet"


def test_service_falls_back_when_current_is_tampered(tmp_path, robot, two_releases):
    old, new = _flashed(robot, two_releases)
    (Layout(robot).releases / new / "calib.yaml").write_text("tampered\n")
    proc, report = _boot(tmp_path, robot, two_releases[2])
    assert proc.returncode == 0, proc.stderr
    said = [l for l in proc.stderr.splitlines() if "last good release" in l]
    assert len(said) == 1 and f"current release {new} is refused" in said[0]
    assert report["bundle_id"] == old and report["boot"]["fallback"]
    assert report["boot"]["refused"] == new and Layout(robot).current_release() == old


def test_service_falls_back_from_a_pending_release(tmp_path, robot, two_releases,
                                                   paused_flash):
    old_b, new_b, rec = two_releases
    old = flash(old_b, robot, health_check=None)["release"]
    proc = paused_flash(new_b, robot, "health", "--no-health-check")
    proc.kill()                               # a power cut during the health check
    proc.wait()
    assert Layout(robot).state()["pending"]["previous"] == old
    run, report = _boot(tmp_path, robot, rec)
    assert run.returncode == 0, run.stderr
    assert "left pending by a flash that did not finish" in run.stderr
    assert report["bundle_id"] == old and report["boot"]["switched"]
    state = Layout(robot).state()
    assert state["pending"] is None and state["events"][-1]["event"] == "boot-fallback"
    assert Layout(robot).current_release() == old

"""The runtime rides out faults: a camera that vanishes or goes silent is reopened while lost
poses keep their rate and the heartbeat says `error`; a frame that raises is counted and
dropped, only a run of them ends the process; a log that cannot be written turns itself off
while localization and the serial feed go on. Real parts throughout: the localizer on ONNX
Runtime, the serial feed on a pseudo-terminal, MCAP files on disk; the camera is a fake of a
*device* (what a V4L2 node or an OAK does when unplugged), driven through the real Runtime."""
from __future__ import annotations

import errno
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import threading
import time

import pytest

from edge_testkit import PtyReader, build_bundle, pano_image, truth_xy, write_recording
from proteus_edge.core.bundle import load_bundle
from proteus_edge.core.errors import UserError
from proteus_edge.deploy.retention import RetentionPolicy
from proteus_edge.deploy.service import RotatingLog
from proteus_edge.edge.localizer import Localizer
from proteus_edge.edge.mcap_log import McapLog
from proteus_edge.edge.runtime import MAX_CONSECUTIVE_FAILURES, Runtime
from proteus_edge.edge.serial_out import SerialFeed
from proteus_edge.edge.sources import Frame, FrameSource, open_source
from proteus_edge.firmware_bridge import protocol

N = 12


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("uptime")
    bundle = build_bundle(root / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N)
    return root, bundle


@pytest.fixture(scope="module")
def localizer(scene):
    return Localizer(load_bundle(scene[1], contract=True))


# ---------------------------------------------------------------------------- a camera device
class FakeCamera:
    """A camera on a USB cable, as the runtime sees one through its driver: while plugged it
    delivers a frame every 1/fps s, stamped when it was captured (as a driver stamps it, so
    a slow reader does not make a frame taken before an unplug look newer); unplugged, a read
    raises ENODEV and so does an open; `silent`, it is there but delivers nothing (a read
    comes back empty)."""

    def __init__(self, fps: float = 20.0):
        self.period = 1.0 / fps
        self.plugged = True
        self.silent = False
        self.opens = 0
        self.index = 0

    def open(self) -> None:
        if not self.plugged:
            raise OSError(errno.ENODEV, "No such device")
        self.opens += 1

    def read(self):
        time.sleep(self.period)
        if not self.plugged:
            raise OSError(errno.ENODEV, "No such device")
        t_ns = time.monotonic_ns()
        if self.silent:
            return None
        self.index += 1
        return t_ns, pano_image(self.index % N)


class CameraSource(FrameSource):
    """The source over such a device, shaped as source_v4l2 and source_oak are."""

    live = True
    name = "camera"

    def __init__(self, device: FakeCamera):
        super().__init__("camera:fake")
        self.device = device
        device.open()

    def _frames(self):
        while not self._closed:
            got = self.device.read()
            yield None if got is None else Frame(got[0], got[1], "pano")

    def reopen(self) -> None:
        self.device.open()


def _run_for(runtime: Runtime, seconds: float, events=()) -> None:
    """Run the loop for `seconds`, calling each (at_s, fn) of `events` on the way."""
    thread = threading.Thread(target=runtime.run)
    t0 = time.monotonic()
    thread.start()
    for at, fn in events:
        time.sleep(max(0.0, t0 + at - time.monotonic()))
        fn()
    time.sleep(max(0.0, t0 + seconds - time.monotonic()))
    runtime.stop_event.set()
    thread.join(10)
    assert not thread.is_alive()


def _poses_between(far_end: PtyReader, t0_ns: int, t1_ns: int) -> list:
    return [m for m in far_end.received if isinstance(m, protocol.Pose)
            and t0_ns // 1000 <= m.t_us <= t1_ns // 1000]


def _states(far_end: PtyReader, t0: float, t1: float) -> list[str]:
    return [m.state.value for m, s in zip(list(far_end.received), list(far_end.stamps))
            if isinstance(m, protocol.Heartbeat) and t0 <= s <= t1]


def test_a_camera_unplugged_is_reopened_and_lost_poses_keep_their_rate(localizer):
    camera = FakeCamera()
    source = CameraSource(camera)
    marks = {}

    def unplug():
        marks["out"] = time.monotonic_ns()
        camera.plugged = False

    def plug():
        camera.plugged = True

    with PtyReader() as far_end:
        serial = SerialFeed(far_end.path)
        runtime = Runtime(localizer, source, serial=serial, rate=5.0, speed=1.0)
        try:
            _run_for(runtime, 6.0, [(1.5, unplug), (2.8, plug)])
        finally:
            serial.close()
    report = runtime.report()
    camera_report = report["camera"]
    assert camera_report["faults"] == 1 and camera_report["reopens"] == 1
    assert camera_report["reopen_attempts"] >= 2 and camera_report["fault"] is None
    assert camera.opens == 2
    # the frames after the camera came back: poses that are not lost, processed again
    back = [m for m in far_end.received if isinstance(m, protocol.Pose)
            and m.status != protocol.Status.LOST and m.t_us * 1000 > marks["out"]]
    assert back, "no localized pose after the camera came back"
    t_back = back[0].t_us * 1000
    assert t_back - marks["out"] >= 1.25e9         # away at least until it was plugged in
    gap = _poses_between(far_end, marks["out"] + 300_000_000, t_back - 300_000_000)
    assert gap and all(p.status == protocol.Status.LOST and math.isnan(p.x) for p in gap)
    seconds = (t_back - marks["out"] - 600_000_000) / 1e9
    assert len(gap) >= 0.6 * 5 * seconds           # ~5 Hz of lost poses while away
    stamps = sorted(p.t_us for p in gap)
    assert max(b - a for a, b in zip(stamps, stamps[1:])) < 600_000
    out_s = marks["out"] / 1e9
    assert "error" in _states(far_end, out_s + 0.3, t_back / 1e9)
    assert _states(far_end, t_back / 1e9 + 1.2, math.inf)[-1:] in (["tracking"], ["lost"])
    assert report["camera_gaps"] == 1 and report["camera"]["outage_poses"] >= len(gap)
    assert report["processed"] > 10


def test_a_silent_camera_is_lost_after_silent_s_and_reopened(localizer):
    camera = FakeCamera()
    source = CameraSource(camera)
    source.silent_s = 1.5
    marks = {}

    def hush():
        marks["quiet"] = time.monotonic()
        camera.silent = True

    def speak():
        marks["speak"] = time.monotonic()
        camera.silent = False

    with PtyReader() as far_end:
        serial = SerialFeed(far_end.path)
        runtime = Runtime(localizer, source, serial=serial, rate=5.0, speed=1.0)
        try:
            _run_for(runtime, 6.5, [(1.0, hush), (4.2, speak)])
        finally:
            serial.close()
    report = runtime.report()
    assert report["camera"]["faults"] == 1 and camera.opens == 2   # reopened once
    assert report["camera_gaps"] == 1
    # silent: degraded after a second, error once it counts as lost (1.5 s), then back
    states = _states(far_end, marks["quiet"] + 1.8, marks["speak"])
    assert "error" in states
    lost = [m for m, s in zip(far_end.received, far_end.stamps) if isinstance(m, protocol.Pose)
            and marks["quiet"] + 1.3 <= s <= marks["speak"]]
    assert len(lost) >= 0.6 * 5 * (marks["speak"] - marks["quiet"] - 1.3)
    assert all(p.status == protocol.Status.LOST for p in lost)
    after = far_end.since(marks["speak"] + 0.5, protocol.Pose)
    assert any(p.status != protocol.Status.LOST for p in after)


# ---------------------------------------------------------------------------- frame errors
class FlakyLocalizer:
    """The real localizer, with an exception injected into the frames numbered in `fail`
    (or every frame)."""

    def __init__(self, inner: Localizer, fail=None):
        self.inner, self.fail = inner, fail

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def localize(self, frame):
        if self.fail is None or frame.seq in self.fail:
            raise RuntimeError(f"injected failure on frame {frame.seq}\nsecond line")
        return self.inner.localize(frame)


def test_a_frame_that_raises_is_counted_and_dropped(scene, localizer):
    root, _ = scene
    rec = root / "flaky.mcap"
    write_recording(rec, n=N)
    source = open_source(str(rec), speed=None)
    runtime = Runtime(FlakyLocalizer(localizer, fail={3}), source, speed=None)
    runtime.run()
    r = runtime.report()
    assert r["frame_errors"] == 1 and r["processed"] == N - 1 and r["failed"] == 0


def test_frames_failing_in_a_row_end_the_run_with_one_line(scene, localizer):
    root, _ = scene
    rec = root / "always.mcap"
    write_recording(rec, n=MAX_CONSECUTIVE_FAILURES + 5)
    source = open_source(str(rec), speed=None)
    runtime = Runtime(FlakyLocalizer(localizer), source, speed=None)
    with pytest.raises(UserError) as info:
        runtime.run()
    message = str(info.value)
    assert message == (f"{MAX_CONSECUTIVE_FAILURES} frames in a row failed, the last with "
                       f"RuntimeError: injected failure on frame "
                       f"{MAX_CONSECUTIVE_FAILURES - 1}")
    assert runtime.stats.frame_errors == MAX_CONSECUTIVE_FAILURES


def test_frames_refused_in_a_row_exit_non_zero_with_one_line(scene):
    """A perspective camera whose images do not match the bundle's calibration: every frame is
    refused, and after 25 the command ends with that reason instead of running blind."""
    root, bundle = scene
    import cv2
    import numpy as np

    wrong = cv2.imencode(".jpg", np.full((80, 100, 3), 128, np.uint8))[1].tobytes()
    rec = root / "wrong-size.mcap"
    n = MAX_CONSECUTIVE_FAILURES + 5
    write_recording(rec, n=n, topic="/camera/image", images={i: wrong for i in range(n)})
    report = root / "wrong-size.json"
    r = subprocess.run([sys.executable, "-m", "proteus_edge", "run", "--bundle", str(bundle),
                        "--source", str(rec), "--speed", "max", "--json", str(report),
                        "--allow-unsigned"],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert last == (f"proteus-edge run: error: {MAX_CONSECUTIVE_FAILURES} frames in a row "
                    "failed, the last with camera image is 100x80 but calib.yaml is for "
                    "320x240")
    written = json.loads(report.read_text())      # the report is still written, with why
    assert written["failed"] == MAX_CONSECUTIVE_FAILURES and written["error"] in last


# ---------------------------------------------------------------------------- the log
def test_a_log_over_the_file_size_limit_turns_off_and_the_run_goes_on(scene, tmp_path):
    """RLIMIT_FSIZE makes writes past 96 KB fail with EFBIG mid-run (the way a full disk fails
    them with ENOSPC): the log turns itself off with one warning, every frame is still
    localized and sent over the serial line."""
    root, bundle = scene
    rec = tmp_path / "long.mcap"
    write_recording(rec, n=30, period_ns=100_000_000)          # 3 s at real time
    log, report = tmp_path / "run.mcap", tmp_path / "report.json"
    limit = 96 * 1024

    def limit_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    with PtyReader() as far_end:
        r = subprocess.run([sys.executable, "-m", "proteus_edge", "run", "--bundle",
                            str(bundle), "--source", str(rec), "--log", str(log),
                            "--thumbnails", "50", "--serial", far_end.path,
                            "--json", str(report), "--allow-unsigned"],
                           capture_output=True, text=True, timeout=120,
                           preexec_fn=limit_files, env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    assert r.returncode == 0, r.stderr
    out = json.loads(report.read_text())
    assert out["log_error"] == "File too large (EFBIG)"
    assert out["processed"] + out["dropped_stale"] == 30 and out["processed"] >= 12
    poses = [m for m in far_end.received if isinstance(m, protocol.Pose)]
    assert len(poses) == out["processed"]
    warnings = [line for line in r.stderr.splitlines() if "logging is off" in line]
    assert warnings == [f"log {log}: cannot write (File too large (EFBIG)); logging is off, "
                        "localization goes on"]
    assert 0 < log.stat().st_size <= limit
    assert "log off: File too large" in r.stdout


def test_a_log_on_a_full_disk_writes_nothing_and_raises_nothing():
    log = McapLog("/dev/full")        # every write fails with ENOSPC
    assert log.error == "No space left on device (ENOSPC)"
    log.pose(1, 0.0, 0.0)
    log.json("/diagnostics", 1, {"a": 1})
    log.tick()
    log.close()
    assert log.messages == 0


def test_the_rotating_log_directory_removed_mid_run(scene, localizer, tmp_path):
    root, _ = scene
    rec = tmp_path / "rec.mcap"
    write_recording(rec, n=15, period_ns=100_000_000)            # 1.5 s at real time
    logs = tmp_path / "logs"
    rotating = RotatingLog(logs, RetentionPolicy(rotate_s=0.5, min_free_bytes=0))
    runtime = Runtime(localizer, open_source(str(rec), speed=1.0), log_writer=rotating)
    thread = threading.Thread(target=runtime.run)
    thread.start()
    time.sleep(0.8)
    files_then = len(rotating.files)
    shutil.rmtree(logs)
    thread.join(30)
    rotating.close()
    r = runtime.report()
    assert files_then >= 2                         # it had rotated before the removal
    assert r["log_error"].endswith("(ENOENT)")
    assert r["processed"] + r["dropped_stale"] == 15 and r["processed"] >= 6
    assert not logs.exists()                       # nothing written after it turned off


# ---------------------------------------------------------------------------- commands
def test_a_rate_the_line_cannot_carry_is_rejected_and_a_storm_is_cut(scene, localizer):
    """At 9600 baud the line carries 20.4 POSE frames a second beside the heartbeat (with a
    quarter of it kept for ACKs and noise): SET_RATE 21 is refused, 20 taken. A storm of 100 commands in one burst: 20 are taken and answered,
    the rest dropped unanswered and counted."""
    root, _ = scene
    rec = root / "commands.mcap"
    write_recording(rec, n=N, period_ns=400_000_000)            # 4.8 s at real time
    with PtyReader() as far_end:
        serial = SerialFeed(f"{far_end.path}@9600")
        runtime = Runtime(localizer, open_source(str(rec), speed=1.0), serial=serial)
        thread = threading.Thread(target=runtime.run)
        thread.start()
        try:
            assert far_end.wait_for(lambda m: isinstance(m, protocol.Pose), 10)
            far_end.send(protocol.SetRate(21))
            assert far_end.wait_for(lambda m: isinstance(m, protocol.Ack), 3)
            far_end.send(protocol.SetRate(20))
            assert far_end.wait_for(lambda m: isinstance(m, protocol.Ack) and
                                    m.result == protocol.AckResult.OK, 3)
            time.sleep(1.1)                    # a fresh second for the storm
            far_end.send(*[protocol.ResetHistory() for _ in range(100)])
            time.sleep(0.8)
        finally:
            thread.join(10)
            serial.close()
    acks = [m for m in far_end.received if isinstance(m, protocol.Ack)]
    assert [a.result.value for a in acks[:2]] == ["rejected", "ok"]
    assert len([a for a in acks[2:] if int(a.acked_type) == protocol.MsgType.RESET_HISTORY]) == 20
    r = runtime.report()
    assert r["serial"]["commands_rate_limited"] == 80 and r["commands_rejected"] == 1
    assert r["rate_hz"] == 20.0

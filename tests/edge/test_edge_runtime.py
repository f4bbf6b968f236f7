"""`proteus-edge run` end to end: a replay through the loop into the MCAP log (read by both
readers) and over a pseudo-terminal, latest-frame-wins at real time, SIGTERM stops cleanly."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from mcap.reader import make_reader

from edge_testkit import PtyReader, build_bundle, pano_image, truth_xy, write_recording
from proteus_edge.core import topics
from proteus_edge.firmware_bridge import protocol

N = 12


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A recording of N frames (one corrupt) and a bundle mapped from the same panoramas."""
    root = tmp_path_factory.mktemp("run")
    rec = root / "rec.mcap"
    write_recording(rec, n=N, corrupt={5})
    bundle = build_bundle(root / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N)
    return rec, bundle


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "proteus_edge", "run", "--allow-unsigned", *args],
                          capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PROTEUS_NO_PROGRESS="1"), **kw)


def _messages(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        return [(c.topic, m) for _, c, m in reader.iter_messages()]


def test_replay_into_the_log_and_the_report(scene, tmp_path, mcap_check):
    rec, bundle = scene
    log, report = tmp_path / "out.mcap", tmp_path / "report.json"
    result = _run(["--bundle", str(bundle), "--source", str(rec), "--speed", "max",
                   "--log", str(log), "--json", str(report)])
    assert result.returncode == 0, result.stderr
    r = json.loads(report.read_text())
    assert r["processed"] == N - 1 and r["source_stats"]["decode_failures"] == 1
    assert r["dropped_stale"] == 0                    # max speed: lockstep, nothing dropped
    assert r["wall_s"] < 1.0                          # not paced (real time would take 1.1 s)
    assert r["status"] == {"ok": N - 3, "coarse": 2, "lost": 0}
    assert r["accuracy"]["L2"]["frames"] == N - 1 and r["deck_accuracy"] == 1.0
    by_status = r["accuracy_by_status"]
    assert {k: v["frames"] for k, v in by_status.items()} == {"ok": N - 3, "coarse": 2}
    # the same frames' errors, split by status instead of by deck
    total = lambda acc: sum(a["frames"] * a["mean_m"] for a in acc.values())
    assert total(by_status) == pytest.approx(total(r["accuracy"]))
    assert by_status["ok"]["max_m"] >= by_status["ok"]["p90_m"]
    assert f"sent as ok: mean {by_status['ok']['mean_m']:.2f} m" in result.stdout
    assert set(r["stages"]) >= {"decode", "crop", "stage1", "retrieval", "stage2", "e2e"}
    assert r["e2e_p99_ms"] >= r["e2e_p50_ms"] > 0
    msgs = _messages(log)
    status = [json.loads(m.data) for t, m in msgs if t == topics.EST_STATUS]
    assert [s["frame_seq"] for s in status] == list(range(N - 1))
    assert status[0]["reference_id"] == "000000@yaw0" and status[0]["error_m"] == pytest.approx(0, abs=1e-3)
    assert sum(t == topics.LOG_GROUND_TRUTH_POSE for t, _ in msgs) == N - 1
    assert any(t == topics.DIAGNOSTICS for t, _ in msgs)
    rust = mcap_check(log)
    assert rust["ok"] and rust["summary_present"]
    assert rust["topics"][topics.EST_POSE] == N - 1 and rust["topics"][topics.EST_STATUS] == N - 1


def test_real_time_latest_frame_wins(scene, tmp_path):
    rec, bundle = scene
    fast = tmp_path / "fast.mcap"
    write_recording(fast, n=30, period_ns=50_000_000)       # a 20 Hz camera for 1.5 s
    report = tmp_path / "r.json"
    result = _run(["--bundle", str(bundle), "--source", str(fast), "--speed", "1",
                   "--rate", "5", "--json", str(report)])
    assert result.returncode == 0, result.stderr
    r = json.loads(report.read_text())
    assert 4 <= r["processed"] <= 11                       # ~5 Hz of 1.5 s, not 20 Hz
    assert r["dropped_stale"] >= 30 - r["processed"] - 2   # the rest were dropped, counted
    assert r["wall_s"] >= 1.3                              # paced at real time


def test_a_camera_gap_is_counted_and_the_run_goes_on(scene, tmp_path):
    rec, bundle = scene
    gap = tmp_path / "gap.mcap"
    times = [i * 200_000_000 for i in range(4)] + [2_200_000_000 + i * 200_000_000 for i in range(3)]
    write_recording(gap, n=7, times_ns=times)         # 1.6 s without a frame in the middle
    report = tmp_path / "g.json"
    result = _run(["--bundle", str(bundle), "--source", str(gap), "--json", str(report)])
    assert result.returncode == 0, result.stderr
    r = json.loads(report.read_text())
    assert r["camera_gaps"] == 1 and r["processed"] + r["dropped_stale"] == 7 and r["processed"] >= 5
    assert "camera gap" in result.stderr


def test_serial_feed_gets_one_pose_per_processed_frame(scene, tmp_path):
    rec, bundle = scene
    log = tmp_path / "serial.mcap"
    with PtyReader() as far_end:
        result = _run(["--bundle", str(bundle), "--source", str(rec), "--speed", "max",
                       "--log", str(log), "--serial", far_end.path])
    assert result.returncode == 0, result.stderr
    received = far_end.received
    poses = [m for m in received if isinstance(m, protocol.Pose)]
    assert any(isinstance(m, protocol.Heartbeat) for m in received)
    status = [json.loads(m.data) for t, m in _messages(log) if t == topics.EST_STATUS]
    assert len(poses) == len(status) == N - 1
    for pose, s in zip(poses, status):
        assert pose.deck == 2 and s["deck"] == "L2"
        assert pose.x == pytest.approx(s["x"], abs=1e-3) and pose.y == pytest.approx(s["y"], abs=1e-3)
        assert pose.status.value == s["status"]
    links = [json.loads(m.data) for t, m in _messages(log) if t == topics.SERIAL_LINK]
    assert links and links[0]["state"] == "open"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_cleanly_with_a_finished_log(scene, tmp_path, signum):
    rec, bundle = scene
    long = tmp_path / "long.mcap"
    write_recording(long, n=100, period_ns=100_000_000)    # 10 s at real time
    log, report = tmp_path / "t.mcap", tmp_path / "t.json"
    proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "run", "--bundle", str(bundle),
                             "--source", str(long), "--log", str(log), "--json", str(report),
                             "--allow-unsigned"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    r = json.loads(report.read_text())
    assert 2 <= r["processed"] < 100
    with open(log, "rb") as fh:                       # finalized: the default reader takes it
        summary = make_reader(fh).get_summary()
    assert summary.statistics.channel_message_counts  # summary present
    assert sum(1 for t, _ in _messages(log) if t == topics.EST_POSE) == r["processed"]


def test_bad_bundle_and_source_are_refused_at_start(scene, tmp_path):
    rec, bundle = scene
    r = _run(["--bundle", str(tmp_path / "none"), "--source", str(rec)])
    assert r.returncode == 2 and "does not exist" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _run(["--bundle", str(bundle), "--source", str(tmp_path / "nope.mcap")])
    assert r.returncode == 2 and "no such MCAP file" in r.stderr
    r = _run(["--source", str(rec)], cwd=tmp_path)     # default bundle not built yet
    assert r.returncode == 2 and "make demo" in r.stderr


def test_mavlink_output_decoded_by_pymavlink(scene, tmp_path):
    import socket

    from pymavlink import mavutil

    rec, bundle = scene
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.settimeout(0.2)
    packets, stop = [], threading.Event()

    def listen():
        while not stop.is_set():
            try:
                packets.append(sock.recv(65536))
            except OSError:
                continue

    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    report = tmp_path / "m.json"
    try:
        result = _run(["--bundle", str(bundle), "--source", str(rec), "--speed", "max",
                       "--mavlink", f"udpout:127.0.0.1:{port}", "--json", str(report)])
        time.sleep(0.3)
    finally:
        stop.set()
        thread.join(2)
        sock.close()
    assert result.returncode == 0, result.stderr
    parser = mavutil.mavlink.MAVLink(None)
    msgs = []
    for p in packets:
        msgs.extend(parser.parse_buffer(p) or [])
    vpe = [m for m in msgs if m.get_type() == "VISION_POSITION_ESTIMATE"]
    decks = [m for m in msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "DECK"]
    r = json.loads(report.read_text())
    assert len(vpe) == r["status"]["ok"] + r["status"]["coarse"] == N - 1
    assert len(decks) == N - 1 and all(m.value == 2 for m in decks)
    # ship y (deck offset removed) -> NED east = -y
    x0, y0 = truth_xy(0)
    assert vpe[0].x == pytest.approx(x0, abs=1e-3) and vpe[0].y == pytest.approx(-(y0 - 25.0), abs=1e-3)

"""The run log: Foxglove schemas, chunks bounded by size and time, kill -9 then recover, and two
independent readers (Python mcap with CRC validation, the Rust mcap crate)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Chunk
from mcap_protobuf.decoder import DecoderFactory

from proteus_edge.core import topics
from proteus_edge.edge.mcap_log import McapLog, recover
from proteus_edge.edge.sources import GroundTruth
from proteus_edge.core.errors import UserError


def _read_all(path):
    """Every message through the Python reader with CRC validation (needs the summary)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        factory, out = DecoderFactory(), []
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                decoded = factory.decoder_for("protobuf", schema)(message.data)
            else:
                decoded = json.loads(message.data)
            out.append((channel.topic, message.log_time, decoded))
    return summary, out


def test_log_has_foxglove_pose_json_status_and_ground_truth(tmp_path, mcap_check):
    path = tmp_path / "run.mcap"
    log = McapLog(path, thumbnails=True)
    for i in range(10):
        t = 1_000_000_000 + i * 200_000_000
        log.pose(t, 1.0 + i, 25.0 - i, heading_deg=90.0)
        log.json(topics.EST_STATUS, t, {"status": "ok", "confidence": 0.5, "frame_seq": i})
        log.ground_truth(t, GroundTruth(1.1 + i, 25.0 - i, "L2", 90.0, "008", i))
    log.thumbnail(t, b"\xff\xd8fake")
    log.close()
    summary, messages = _read_all(path)
    poses = [m for m in messages if m[0] == topics.EST_POSE]
    assert len(poses) == 10
    p = poses[3][2]
    assert p.frame_id == "ship" and p.pose.position.x == 4.0 and p.pose.position.y == 22.0
    assert p.pose.orientation.z == pytest.approx(2 ** -0.5)       # heading 90° about +Z
    assert summary.schemas[summary.channels[1].schema_id].name == "foxglove.PoseInFrame"
    status = [m[2] for m in messages if m[0] == topics.EST_STATUS]
    assert [s["frame_seq"] for s in status] == list(range(10))
    gt = [m[2] for m in messages if m[0] == topics.LOG_GROUND_TRUTH_INFO]
    assert gt[0] == {"deck": "L2", "scene": "008", "frame": 0, "heading_deg": 90.0}
    rust = mcap_check(path)
    assert rust["ok"] and rust["summary_present"] and rust["messages"] == len(messages) == 51
    assert rust["topics"][topics.EST_POSE] == 10 and rust["topics"][topics.THUMBNAIL] == 1
    assert rust["chunk_crcs_checked"] == rust["chunks"] >= 1


def test_chunks_close_on_time_even_when_small(tmp_path):
    path = tmp_path / "timed.mcap"
    log = McapLog(path, chunk_bytes=10 ** 9, chunk_seconds=0.2)
    for i in range(3):
        log.json(topics.DIAGNOSTICS, i, {"i": i})
        time.sleep(0.25)
        log.tick()       # the runtime calls this every loop turn
    size_before_close = path.stat().st_size
    log.close()
    with open(path, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == 3           # one chunk per 0.2 s window, not one per 1 GB
    assert size_before_close > 200    # they were on disk before close()


LOGGER_CHILD = textwrap.dedent("""
    import sys, time
    from proteus_edge.edge.mcap_log import McapLog
    from proteus_edge.core import topics
    log = McapLog(sys.argv[1], chunk_bytes=1 << 20, chunk_seconds=0.5)
    i = 0
    print("ready", flush=True)
    while True:
        now = time.monotonic()
        log.pose(time.time_ns(), float(i), 0.0)
        log.json(topics.EST_STATUS, time.time_ns(), {"i": i, "mono": now})
        i += 1
        time.sleep(0.005)
""")


def test_kill_9_then_recover_keeps_every_complete_chunk(tmp_path, mcap_check):
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen([sys.executable, "-c", LOGGER_CHILD, str(path)],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        time.sleep(2.3)
    finally:
        killed_at = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    with pytest.raises(Exception):     # the default reader refuses a log without summary
        with open(path, "rb") as fh:
            make_reader(fh).get_summary().statistics.message_count  # noqa: B018

    # What the unfinished file holds in complete chunks, read chunk by chunk.
    from mcap.stream_reader import breakup_chunk
    from mcap.records import Message
    complete, raw_chunks = [], 0
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, emit_chunks=True, validate_crcs=True).records:
                if isinstance(rec, Chunk):
                    raw_chunks += 1
                    complete.extend(r for r in breakup_chunk(rec, True) if isinstance(r, Message))
        except Exception:
            pass
    assert len(complete) > 100 and raw_chunks >= 3      # time-bounded chunks hit the disk

    out = tmp_path / "recovered.mcap"
    result = subprocess.run([sys.executable, "-m", "proteus_edge", "log", "recover", str(path),
                             str(out), "--json", str(tmp_path / "r.json")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["messages"] == len(complete) and report["truncated"]

    summary, messages = _read_all(out)            # Python reader, CRCs validated
    status = [m[2] for m in messages if m[0] == topics.EST_STATUS]
    assert [s["i"] for s in status] == list(range(len(status)))      # no gap, nothing reordered
    assert len(messages) == len(complete) == summary.statistics.message_count
    assert killed_at - status[-1]["mono"] < 1.5   # at most ~one chunk window (0.5 s) lost
    rust = mcap_check(out)                          # and the Rust reader agrees
    assert rust["ok"] and rust["summary_present"] and rust["statistics_present"]
    assert rust["messages"] == len(messages)
    # the child logs pose i then status i; a chunk may close between the two
    assert rust["topics"][topics.EST_STATUS] == len(status)
    assert rust["topics"][topics.EST_POSE] - len(status) in (0, 1)
    assert sorted(rust["topics"]) == [topics.EST_POSE, topics.EST_STATUS]
    assert rust["chunk_crcs_checked"] == rust["chunks"] >= 1


def test_recover_refuses_bad_input(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        recover(tmp_path / "nope.mcap", tmp_path / "out.mcap")
    (tmp_path / "x.mcap").write_bytes(b"garbage!garbage!")
    with pytest.raises(UserError, match="not an MCAP file"):
        recover(tmp_path / "x.mcap", tmp_path / "out.mcap")


def test_rust_checker_rejects_a_flipped_byte(tmp_path, mcap_check):
    path = tmp_path / "ok.mcap"
    log = McapLog(path)
    for i in range(50):
        log.json(topics.DIAGNOSTICS, i, {"i": i, "pad": "x" * 50})
    log.close()
    assert mcap_check(path)["ok"]
    data = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        chunk = make_reader(fh).get_summary().chunk_indexes[0]
    data[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0xFF   # inside the chunk data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    report = mcap_check(bad)
    assert not report["ok"]

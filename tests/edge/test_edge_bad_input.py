"""Bad input is refused in one line and costs nothing else: stage-1 output that is not finite
makes the frame lost (never "coarse" at an arbitrary map row); an image header declaring
too many pixels is a counted decode failure before any decoding; an MCAP chunk declaring too
much, a recording without camera messages, and ground-truth messages that are not plain data
are one-line errors or counted skips, never tracebacks."""
from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from edge_testkit import (T0_NS, PtyReader, build_bundle, jpeg, pano_image, truth_xy,
                          write_recording)
from proteus_edge.core import topics
from proteus_edge.core.bundle import load_bundle
from proteus_edge.core.errors import UserError
from proteus_edge.edge.app import RunConfig, run
from proteus_edge.edge.localizer import Localizer
from proteus_edge.edge.mcap_log import McapLog
from proteus_edge.edge.runtime import Runtime
from proteus_edge.edge.serial_out import SerialFeed
from proteus_edge.edge.sources import (MAX_PIXELS, ImageRefused, decode_image, jpeg_size,
                                       open_source, png_size)
from proteus_edge.firmware_bridge import protocol

N = 8


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "proteus_edge", *args], capture_output=True,
                          text=True, timeout=120, env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))


def bomb_jpeg(width: int = 8000, height: int = 8000) -> bytes:
    """A real 8x8 JPEG whose frame header (SOF0) is rewritten to declare width x height:
    631 bytes that libjpeg would expand into a width x height x 3 buffer."""
    data = bytearray(jpeg(np.zeros((8, 8, 3), np.uint8)))
    sof = data.find(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def bomb_png(width: int = 20000, height: int = 20000) -> bytes:
    data = bytearray(cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    data[16:24] = struct.pack(">II", width, height)      # IHDR (its CRC no longer matches)
    return bytes(data)


# ---------------------------------------------------------------------------- stage-1 output
def test_non_finite_stage1_output_is_lost_with_no_position(tmp_path):
    """A stage-1 graph that outputs NaN for an all-black image: that frame is lost, with an
    unknown position on the wire and in the log, and the frames around it localize."""
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N, nan_on_black=True)
    black = jpeg(np.zeros((256, 512, 3), np.uint8))
    rec, log = tmp_path / "rec.mcap", tmp_path / "run.mcap"
    write_recording(rec, n=N, images={5: black})
    localizer = Localizer(load_bundle(bundle, contract=True))
    with PtyReader() as far_end:
        serial = SerialFeed(far_end.path)
        mcap = McapLog(log)
        runtime = Runtime(localizer, open_source(str(rec), speed=None), log_writer=mcap,
                          serial=serial, speed=None)
        try:
            runtime.run()
        finally:
            serial.close()
            mcap.close()
    r = runtime.report()
    assert r["processed"] == N and r["status"]["lost"] == 1
    assert r["accuracy"]["L2"]["frames"] == N - 1          # the lost frame has no position
    poses = [m for m in far_end.received if isinstance(m, protocol.Pose)]
    assert len(poses) == N
    assert poses[5].status == protocol.Status.LOST and math.isnan(poses[5].x)
    assert poses[5].confidence == 0.0
    assert all(p.status != protocol.Status.LOST for i, p in enumerate(poses) if i != 5)
    with open(log, "rb") as fh:
        status = [json.loads(m.data) for _, c, m in make_reader(fh).iter_messages()
                  if c.topic == topics.EST_STATUS]
    assert status[5]["status"] == "lost" and status[5]["x"] is None
    assert status[5]["reference_id"] == "" and status[5]["similarity"] is None


# ---------------------------------------------------------------------------- image headers
def test_image_sizes_are_read_from_the_header():
    assert jpeg_size(bomb_jpeg()) == (8000, 8000) and len(bomb_jpeg()) == 631
    assert png_size(bomb_png()) == (20000, 20000)
    # a frame header behind 80 KB of APP segments (EXIF, XMP) is still found
    app = b"".join(b"\xff\xe1" + struct.pack(">H", 40002) + bytes(40000) for _ in range(2))
    plain = jpeg(pano_image(1, 640, 320))
    assert jpeg_size(plain[:2] + app + plain[2:]) == (640, 320)
    assert jpeg_size(b"not a jpeg at all") is None and png_size(b"\x89PNG") is None


@pytest.mark.parametrize("data, reason", [
    (bomb_jpeg(), f"header declares 8000x8000 pixels, over the {MAX_PIXELS // 10**6} Mpixel"),
    (bomb_png(), "header declares 20000x20000 pixels"),
    (b"BM" + bytes(100), "no PNG or JPEG header"),
])
def test_an_image_declaring_too_much_is_refused_before_decoding(data, reason):
    with pytest.raises(ImageRefused, match=reason):
        decode_image(data)


def test_the_631_byte_bomb_costs_no_big_allocation():
    """In a fresh process, its peak RSS (VmHWM: the process's own, where getrusage's would
    start at the parent's): refusing the bomb leaves the peak where it was; decoding it
    unguarded (the control) raises it by the 190 MB of an 8000x8000 image."""
    code = (
        "import re, sys, cv2, numpy as np\n"
        "from proteus_edge.edge.sources import ImageRefused, decode_image\n"
        "data = bytes.fromhex(sys.argv[1])\n"
        "peak = lambda: int(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read())"
        ".group(1)) / 1024\n"
        "before = peak()\n"
        "try:\n"
        "    decode_image(data)\n"
        "except ImageRefused:\n"
        "    pass\n"
        "guarded = peak() - before\n"
        "cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)\n"
        "print(guarded, peak() - before - guarded)\n")
    out = subprocess.run([sys.executable, "-c", code, bomb_jpeg().hex()], capture_output=True,
                         text=True, timeout=60, check=True)
    guarded_mb, unguarded_mb = map(float, out.stdout.split())
    assert guarded_mb < 5 and unguarded_mb > 150


def test_a_bomb_in_a_recording_is_a_counted_decode_failure(tmp_path):
    rec = tmp_path / "bomb.mcap"
    write_recording(rec, n=5, images={2: bomb_jpeg()})
    source = open_source(str(rec), speed=None)
    frames = list(source)
    assert len(frames) == 4 and source.stats.decode_failures == 1
    assert "8000x8000" in source.stats.notes[-1]


# ---------------------------------------------------------------------------- MCAP records
def _first_chunk_offset(path, skip: int = 0) -> int:
    """Where the first chunk record (after `skip` others) starts."""
    data = path.read_bytes()
    i = 8
    while True:
        opcode, length = data[i], struct.unpack_from("<Q", data, i + 1)[0]
        if opcode == 0x06:
            if skip == 0:
                return i
            skip -= 1
        i += 9 + length


@pytest.mark.parametrize("declared, message", [
    (1 << 40, "chunk declares 1099511627776 bytes uncompressed, over the 256 MB limit"),
    (100, "chunk decompresses to more than the 100 bytes it declares"),
])
def test_a_chunk_declaring_too_much_is_refused_with_file_and_offset(tmp_path, declared,
                                                                    message):
    rec = tmp_path / "bomb.mcap"
    write_recording(rec, n=4)
    offset = _first_chunk_offset(rec)
    data = bytearray(rec.read_bytes())
    data[offset + 9 + 16:offset + 9 + 24] = struct.pack("<Q", declared)   # uncompressed_size
    rec.write_bytes(bytes(data))
    source = open_source(str(rec), speed=None)
    with pytest.raises(UserError) as info:
        list(source)
    assert str(info.value) == f"{rec} at offset {offset}: {message} (damaged, or not a recording)"


def test_log_recover_stops_at_a_chunk_declaring_too_much(tmp_path):
    from proteus_edge.edge.mcap_log import recover

    src = tmp_path / "log.mcap"
    write_recording(src, n=40, chunk_size=16 * 1024)       # several chunks
    second = _first_chunk_offset(src, skip=1)
    data = bytearray(src.read_bytes())
    data[second + 9 + 16:second + 9 + 24] = struct.pack("<Q", 1 << 40)
    src.write_bytes(bytes(data))
    result = recover(src, tmp_path / "out.mcap")
    assert result["truncated"] and "over the 256 MB limit" in result["reason"]
    assert 0 < result["topics"]["/camera/pano"] < 40       # the chunks before it are kept


def test_a_record_longer_than_the_limit_is_refused_before_it_is_read(tmp_path):
    rec = tmp_path / "long.mcap"
    write_recording(rec, n=4)
    offset = _first_chunk_offset(rec)
    data = bytearray(rec.read_bytes())
    data[offset + 1:offset + 9] = struct.pack("<Q", 1 << 40)          # the record's length
    rec.write_bytes(bytes(data))
    with pytest.raises(UserError) as info:
        list(open_source(str(rec), speed=None))
    assert str(info.value) == (f"{rec} at offset {offset}: CHUNK record has length "
                               f"{1 << 40} that exceeds limit {256 << 20} (damaged, or not a "
                               "recording)")


def test_lz4_chunks_replay_within_their_declared_size(tmp_path):
    from mcap.writer import CompressionType

    rec = tmp_path / "lz4.mcap"
    with open(rec, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.LZ4)
        writer.start(profile="", library="edge-tests")
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap_protobuf.schema import build_file_descriptor_set

        sid = writer.register_schema("foxglove.CompressedImage", "protobuf",
                                     build_file_descriptor_set(CompressedImage)
                                     .SerializeToString())
        ch = writer.register_channel(topics.CAMERA_PANO, "protobuf", sid)
        for i in range(3):
            msg = CompressedImage(format="jpeg", data=jpeg(pano_image(i)))
            writer.add_message(ch, T0_NS + i, msg.SerializeToString(), T0_NS + i)
        writer.finish()
    frames = list(open_source(str(rec), speed=None))
    assert len(frames) == 3 and frames[0].image.shape == (256, 512, 3)


def test_a_bomb_chunk_ends_the_run_with_one_line_and_a_report(tmp_path):
    rec = tmp_path / "bomb.mcap"
    write_recording(rec, n=N)
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N)
    offset = _first_chunk_offset(rec)
    data = bytearray(rec.read_bytes())
    data[offset + 9 + 16:offset + 9 + 24] = struct.pack("<Q", 1 << 62)
    rec.write_bytes(bytes(data))
    report = tmp_path / "r.json"
    with pytest.raises(UserError, match=f"at offset {offset}: chunk declares") as info:
        run(RunConfig(bundle=bundle, source=str(rec), speed="max", json=report, allow_unsigned=True))
    assert "\n" not in str(info.value)
    assert json.loads(report.read_text())["error"] == str(info.value)


def test_a_recording_without_camera_messages_is_an_error(tmp_path):
    empty = tmp_path / "empty.mcap"
    with open(empty, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="edge-tests")
        writer.finish()
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N)
    r = _run_cli("run", "--bundle", str(bundle), "--source", str(empty), "--speed", "max",
                 "--allow-unsigned")
    assert r.returncode == 2
    assert r.stderr.strip() == (f"proteus-edge run: error: --source {empty}: no /camera/pano "
                                "or /camera/image messages (foxglove.CompressedImage)")


# ---------------------------------------------------------------------------- JSON messages
def test_ground_truth_that_is_not_plain_data_is_counted_and_skipped(tmp_path):
    rec = tmp_path / "info.mcap"
    bad = {1: b'{"deck": "L2", "heading_deg": Infinity}',
           2: json.dumps({"deck": "L2", "scene": "x" * (128 << 10)}).encode(),
           3: b'{"deck": "L\xff\xfe2"}',
           4: b'{"deck": ["L2"], "frame": 4}',
           5: b'{"deck": "L2", "heading_deg": 1e400}'}
    write_recording(rec, n=7, infos=bad)
    source = open_source(str(rec), speed=None)
    frames = list(source)
    assert len(frames) == 7 and source.stats.bad_messages == 5
    assert [f.ground_truth.deck for f in frames] == ["L2", None, None, None, None, None, "L2"]
    assert all(f.ground_truth.x == truth_xy(i)[0] for i, f in enumerate(frames))
    assert any("Infinity is not a number here" in n for n in source.stats.notes)
    assert any("over the 64 KB limit" in n for n in source.stats.notes)


def test_a_timestamp_far_ahead_does_not_stall_the_replay(tmp_path):
    """Pacing at real time: a frame stamped 300 years after the one before it is released at
    once (the pacing restarts there) instead of after those years."""
    rec = tmp_path / "jump.mcap"
    times = [0, 100_000_000, 10**19, 10**19 + 100_000_000]
    write_recording(rec, n=4, times_ns=times)
    source = open_source(str(rec), speed=1.0)
    start = time.monotonic()
    frames = list(source)
    assert len(frames) == 4 and time.monotonic() - start < 2.0
    assert frames[2].t_ns == T0_NS + 10**19

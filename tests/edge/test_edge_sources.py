"""Frame sources: MCAP replay (corrupt frames, unfinished and truncated files), XHZ folders,
video files, --source parsing, pacing and reduced-resolution panorama decoding."""
from __future__ import annotations

import importlib.util
import time

import cv2
import numpy as np
import pytest

from edge_testkit import T0_NS, jpeg, pano_image, truth_xy, write_recording
from proteus_edge.edge.sources import (jpeg_size, min_pano_width_for_crop, open_source,
                                       parse_speed, reduce_factor)
from proteus_edge.core.errors import UserError


def test_mcap_replay_carries_ground_truth_and_skips_a_corrupt_jpeg(tmp_path):
    path = tmp_path / "run.mcap"
    write_recording(path, n=6, corrupt={2})
    source = open_source(str(path), speed="max")
    assert source.expected_frames() == 6          # from the summary, for the progress bar
    frames = list(source)
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert source.stats.decode_failures == 1 and source.stats.frames == 5
    assert not source.stats.truncated
    expected = [i for i in range(6) if i != 2]
    for frame, i in zip(frames, expected):
        assert frame.kind == "pano" and frame.image.shape == (256, 512, 3)
        assert frame.t_ns == T0_NS + i * 100_000_000
        assert (frame.ground_truth.x, frame.ground_truth.y) == pytest.approx(truth_xy(i))
        assert frame.ground_truth.deck == "L2" and frame.ground_truth.frame == i
        assert frame.ground_truth.heading_deg == pytest.approx(10.0 * i)
        # the decoded pixels are the frame's own picture
        assert np.abs(frame.image.astype(int) - pano_image(i).astype(int)).mean() < 12


def test_unfinished_recording_replays_every_flushed_frame(tmp_path):
    path = tmp_path / "live.mcap"
    write_recording(path, n=5, finish=False)
    source = open_source(str(path), speed="max")
    assert source.expected_frames() is None       # no summary to count from
    assert len(list(source)) == 5
    assert source.stats.truncated    # no footer: reported, not raised


def test_truncated_recording_stops_cleanly_at_the_last_complete_chunk(tmp_path):
    path = tmp_path / "full.mcap"
    write_recording(path, n=20, chunk_size=20_000)   # several chunks
    data = path.read_bytes()
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 4
    cut_chunk = chunks[len(chunks) // 2]
    cut = cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2   # mid-chunk
    short = tmp_path / "cut.mcap"
    short.write_bytes(data[:cut])
    from mcap.reader import make_reader as _mr  # noqa: F401 - the default reader refuses it
    source = open_source(str(short), speed="max")
    frames = list(source)
    assert source.stats.truncated
    # every image whose chunk ended before the cut is there, in order; nothing after it
    complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    last_t = max(c.message_end_time for c in complete)
    expected = (last_t - T0_NS) // 100_000_000 + 1
    assert [f.t_ns for f in frames] == [T0_NS + i * 100_000_000 for i in range(expected)]


def test_reduced_decode_for_a_2048_panorama(tmp_path):
    path = tmp_path / "big.mcap"
    write_recording(path, n=2, width=2048, height=1024)
    need = min_pano_width_for_crop(320, 120.0)       # 320 px at 120°: ~581 columns of pano
    assert 512 < need < 1024
    frames = list(open_source(str(path), speed="max", min_pano_width=need))
    assert frames[0].image.shape == (512, 1024, 3) and frames[0].decode_scale == 2
    full = list(open_source(str(path), speed="max"))
    assert full[0].image.shape == (1024, 2048, 3) and full[0].decode_scale == 1
    assert reduce_factor(2048, 200) == 8 and reduce_factor(2048, 3000) == 1


def test_jpeg_size_reads_the_header():
    data = jpeg(pano_image(0, 640, 320))
    assert jpeg_size(data) == (640, 320)
    assert jpeg_size(b"not a jpeg at all") is None


def test_replay_is_paced_on_the_monotonic_clock(tmp_path):
    path = tmp_path / "paced.mcap"
    write_recording(path, n=6, period_ns=100_000_000)
    start = time.monotonic()
    assert len(list(open_source(str(path), speed="1"))) == 6
    real_time = time.monotonic() - start
    start = time.monotonic()
    assert len(list(open_source(str(path), speed="5"))) == 6
    fast = time.monotonic() - start
    start = time.monotonic()
    assert len(list(open_source(str(path), speed=None))) == 6      # max, as the runtime passes it
    unpaced = time.monotonic() - start
    assert real_time >= 0.48                 # 5 periods of 100 ms at real time
    assert fast >= 0.095 and fast < real_time
    assert unpaced < 0.095                   # no pacing at all (decoding 6 small JPEGs)
    assert parse_speed("max") is None and parse_speed("4") == 4.0 and parse_speed("1") == 1.0
    with pytest.raises(UserError, match="--speed"):
        parse_speed("fast")


def test_xhz_folder_replay_with_labels_and_a_broken_file(tmp_path):
    from proteus_edge.core.xhz import SceneWriter

    writer = SceneWriter(tmp_path / "survey", "008", extra_columns=["heading_deg"])
    for i in range(4):
        writer.add(i, 1.0 * i, 25.0 + i, 1000 + 200 * i, pano=pano_image(i),
                   extra={"heading_deg": 5 * i})
    writer.close()
    (tmp_path / "survey" / "008" / "pano" / "008_000001.jpg").write_bytes(b"garbage")
    for spec in (tmp_path, tmp_path / "survey", tmp_path / "survey" / "008",
                 tmp_path / "survey" / "008" / "pano"):
        source = open_source(str(spec), speed="max")
        assert source.expected_frames() == 4
        frames = list(source)
        assert [f.ground_truth.frame for f in frames] == [0, 2, 3]
        assert source.stats.decode_failures == 1
        assert frames[1].ground_truth.deck == "L2" and frames[1].ground_truth.y == 27.0
        assert frames[2].ground_truth.heading_deg == 15.0
        assert frames[2].t_ns - frames[0].t_ns == 600_000_000
        assert all(f.kind == "pano" for f in frames)


def test_video_file_source(tmp_path):
    path = tmp_path / "clip.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    assert out.isOpened()
    for i in range(5):
        out.write(pano_image(i, 320, 240))
    out.release()
    frames = list(open_source(str(path), speed="max"))
    assert len(frames) == 5
    assert frames[0].kind == "perspective" and frames[0].image.shape == (240, 320, 3)
    assert frames[-1].t_ns > frames[0].t_ns


@pytest.mark.parametrize("spec, message", [
    ("v4l2:/dev/video97", "/dev/video97 does not exist"),
    ("nope/missing.mcap", "no such MCAP file"),
    ("missing-folder", "no such file or folder"),
    ("clip.mp4", "no such video file"),
])
def test_bad_sources_are_one_clear_line(spec, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=message) as err:
        open_source(spec)
    assert "\n" not in str(err.value)


def test_not_an_mcap_file(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(UserError, match="not an MCAP file"):
        open_source(str(bad))


@pytest.mark.skipif(importlib.util.find_spec("depthai") is not None,
                    reason="depthai installed: the missing-extra message does not apply")
def test_oak_without_depthai_says_how_to_install():
    with pytest.raises(UserError, match=r"pip install proteus-edge\[oak\]"):
        open_source("oak:")

"""V4L2 options (`v4l2:/dev/video0?width=1280&height=720&fps=30&fourcc=MJPG`): parsed and
validated into one-line errors, negotiated through the real OpenCV VideoCapture (a video file
stands in for the driver: it reports its own mode whatever is asked), the mode reported by the
runtime, and the camera's offers read from real `v4l2-ctl --list-formats-ext` output. No V4L2
device exists here (no kernel modules for v4l2loopback), so nothing below opens a camera."""
from __future__ import annotations

import cv2
import pytest

from edge_testkit import build_bundle, pano_image, truth_xy
from proteus_edge.core.bundle import load_bundle
from proteus_edge.core.errors import UserError
from proteus_edge.edge import source_v4l2
from proteus_edge.edge.localizer import Localizer
from proteus_edge.edge.runtime import Runtime
from proteus_edge.edge.source_v4l2 import (OPTIONS, CameraMode, check_mode, describe,
                                           describe_offers, differences, fourcc_text,
                                           list_modes, negotiate, parse_formats_ext, read_mode)
from proteus_edge.edge.sources import open_source, split_options

# `v4l2-ctl -d /dev/video0 --list-formats-ext` on a USB webcam, as printed (tabs included).
WEBCAM = """ioctl: VIDIOC_ENUM_FMT
\tType: Video Capture

\t[0]: 'MJPG' (Motion-JPEG, compressed)
\t\tSize: Discrete 1280x720
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\tSize: Discrete 640x480
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\tSize: Discrete 640x360
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t[1]: 'YUYV' (YUYV 4:2:2)
\t\tSize: Discrete 1280x720
\t\t\tInterval: Discrete 0.100s (10.000 fps)
\t\tSize: Discrete 640x480
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\tSize: Discrete 640x360
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\tSize: Discrete 320x240
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\tSize: Discrete 320x180
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\tSize: Discrete 160x120
\t\t\tInterval: Discrete 0.033s (30.000 fps)
"""

# The same on a Raspberry Pi's CSI bridge (unicam), copied from a terminal (spaces for tabs).
UNICAM = """ioctl: VIDIOC_ENUM_FMT
        Type: Video Capture

        [0]: 'YUYV' (YUYV 4:2:2)
                Size: Stepwise 16x16 - 16376x16376 with step 1/1
        [1]: 'UYVY' (UYVY 4:2:2)
                Size: Stepwise 16x16 - 16376x16376 with step 1/1
"""

# A webcam listing rates for one size twice over and 7.5 fps among them.
RATES = """ioctl: VIDIOC_ENUM_FMT
\tType: Video Capture

\t[0]: 'YUYV' (YUYV 4:2:2)
\t\tSize: Discrete 640x480
\t\t\tInterval: Discrete 0.033s (30.000 fps)
\t\t\tInterval: Discrete 0.042s (24.000 fps)
\t\t\tInterval: Discrete 0.133s (7.500 fps)
"""


def _video(path, size=(320, 240), fps=10.0, n=3, image=None):
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert out.isOpened()
    for i in range(n):
        out.write(image(i) if image else pano_image(i, *size))
    out.release()
    return path


# ---------------------------------------------------------------------------- options
def test_options_are_parsed_in_one_place():
    spec = "v4l2:/dev/video0?width=1280&height=720&fps=30&fourcc=mjpg"
    device, options = split_options(spec, spec[len("v4l2:"):], OPTIONS)
    assert device == "/dev/video0"
    assert options == {"width": 1280, "height": 720, "fps": 30, "fourcc": "MJPG"}
    assert split_options("v4l2:/dev/video2", "/dev/video2", OPTIONS) == ("/dev/video2", {})


@pytest.mark.parametrize("query, message", [
    ("size=1280x720", "unknown option 'size' (accepted: width, height, fps, fourcc"),
    ("width=1280.5&height=720", "width=1280.5: give a whole number of pixels, 1 to 16384"),
    ("width=-1&height=720", "width=-1: give a whole number of pixels"),
    ("width=1280&height=99999", "height=99999: give a whole number of pixels, 1 to 16384"),
    ("fps=29.97", "fps=29.97: give a whole number of frames per second, 1 to 1000"),
    ("fps=thirty", "fps=thirty: give a whole number of frames per second"),
    ("fps=³", "fps=³: give a whole number of frames per second"),
    ("fourcc=H264", "fourcc=H264: give a pixel format OpenCV reads from V4L2: MJPG, JPEG, YUYV"),
    ("fourcc=MJPEG", "fourcc=MJPEG: give a pixel format"),
    ("width=1280", "give width and height together"),
    ("fps=30&fps=15", "fps is given twice"),
    ("fps=", "fps has no value (give fps=VALUE)"),
    ("&fps=30", "an empty option (accepted: width, height, fps, fourcc"),
])
def test_a_bad_option_is_one_line_naming_the_key(query, message):
    """Checked before the device is looked for: /dev/video97 does not exist here either."""
    for spec in (f"v4l2:/dev/video97?{query}", f"/dev/video97?{query}"):
        with pytest.raises(UserError) as err:
            open_source(spec)
        text = str(err.value)
        assert message in text and "\n" not in text and text.startswith("--source v4l2:")


def test_good_options_on_a_missing_device_say_it_is_missing():
    with pytest.raises(UserError, match=r"/dev/video97 does not exist \(list cameras"):
        open_source("v4l2:/dev/video97?width=1280&height=720&fps=30&fourcc=MJPG")


def test_a_node_that_is_no_camera_is_refused_by_opencv_in_one_line():
    """/dev/null exists, so the real cv2.VideoCapture(..., CAP_V4L2) tries it and fails."""
    with pytest.raises(UserError) as err:
        open_source("v4l2:/dev/null?width=640&height=480")
    assert str(err.value) == ("--source v4l2:/dev/null?width=640&height=480: cannot open the "
                              "camera /dev/null (is it plugged in, and are you in the 'video' "
                              "group?)")


# ---------------------------------------------------------------------------- negotiation
def test_negotiation_reads_back_what_the_capture_set(tmp_path):
    """A file capture keeps its own mode whatever is asked, as a driver without the mode
    would: the readback, not the request, is what counts."""
    cap = cv2.VideoCapture(str(_video(tmp_path / "clip.avi")))
    try:
        assert read_mode(cap) == {"fourcc": "MJPG", "width": 320, "height": 240, "fps": 10.0}
        wanted = {"fourcc": "YUYV", "width": 1280, "height": 720, "fps": 30}
        got = negotiate(cap, wanted)
        assert got == read_mode(cap)
        assert differences(wanted, got) == ["fourcc", "width", "height", "fps"]
        assert differences({"fourcc": "MJPG", "width": 320, "height": 240, "fps": 10}, got) == []
        assert check_mode(cap, {"width": 320, "height": 240}, "clip.avi", "spec") == got
        with pytest.raises(UserError) as err:
            check_mode(cap, wanted, str(tmp_path / "clip.avi"), "v4l2:X?fps=30")
    finally:
        cap.release()
    text = str(err.value)
    assert text.startswith("--source v4l2:X?fps=30: the camera cannot do YUYV 1280x720 at 30 fps "
                           "(its driver set MJPG 320x240 at 10 fps); ")
    # a file is nothing v4l2-ctl can list, installed or not: the message says how to list
    assert text.endswith("--list-formats-ext` (package v4l-utils) lists what it offers")
    assert "\n" not in text


def test_a_rate_within_one_percent_is_the_rate_asked_for():
    assert differences({"fps": 30}, {"fps": 30.0003}) == []
    assert differences({"fps": 30}, {"fps": 29.0}) == ["fps"]
    assert differences({"fps": 30}, {"fps": None}) == ["fps"]


def test_fourcc_codes_read_back_as_letters():
    assert fourcc_text(cv2.VideoWriter_fourcc(*"MJPG")) == "MJPG"
    assert fourcc_text(cv2.VideoWriter_fourcc(*"Y16 ")) == "Y16"
    assert fourcc_text(cv2.VideoWriter_fourcc(*"Y16 ") | (1 << 31)) == "Y16-BE"
    assert fourcc_text(0) == "0x00000000"
    assert describe({"fourcc": "MJPG", "width": 1280, "height": 720, "fps": 30.0}) == \
        "MJPG 1280x720 at 30 fps"
    assert describe({"fps": 15}) == "at 15 fps"


# ---------------------------------------------------------------------------- what it offers
def test_the_webcam_listing_is_parsed_per_format_and_size():
    modes = parse_formats_ext(WEBCAM)
    assert len(modes) == 9
    assert modes[0] == CameraMode("MJPG", 1280, 720, (30.0,))
    assert modes[3] == CameraMode("YUYV", 1280, 720, (10.0,))
    assert [m.fourcc for m in modes].count("YUYV") == 6
    assert parse_formats_ext(RATES) == [CameraMode("YUYV", 640, 480, (30.0, 24.0, 7.5))]


def test_a_stepwise_listing_keeps_its_range():
    modes = parse_formats_ext(UNICAM)
    assert modes == [CameraMode("YUYV", 16376, 16376, (), None, (16, 16), (1, 1)),
                     CameraMode("UYVY", 16376, 16376, (), None, (16, 16), (1, 1))]
    assert describe_offers(modes) == "YUYV 16x16-16376x16376; UYVY 16x16-16376x16376"


def test_the_refusal_names_the_sizes_of_the_format_asked_for():
    modes = parse_formats_ext(WEBCAM)
    assert describe_offers(modes, "MJPG") == \
        "MJPG 1280x720 at 30 fps, 640x480 at 30 fps, 640x360 at 30 fps (also YUYV)"
    # YUYV at 1280x720 runs at 10 fps only: the line says so
    assert describe_offers(modes, "YUYV").startswith("YUYV 1280x720 at 10 fps, 640x480 at 30 fps")
    # a format it does not have: every format's sizes
    assert describe_offers(modes, "NV12").startswith("MJPG 1280x720 at 30 fps, ")
    assert "; YUYV 1280x720 at 10 fps" in describe_offers(modes, None)
    assert describe_offers(parse_formats_ext(RATES)) == "YUYV 640x480 at 30/24/7.5 fps"


def test_a_long_listing_is_cut_to_one_line():
    many = "\t[0]: 'YUYV' (YUYV 4:2:2)\n" + "".join(
        f"\t\tSize: Discrete {w}x{w * 3 // 4}\n\t\t\tInterval: Discrete 0.033s (30.000 fps)\n"
        for w in range(160, 160 + 40 * 20, 40))
    text = describe_offers(parse_formats_ext(many), "YUYV")
    assert text.endswith(", … (20 sizes)") and text.count(" at 30 fps") == source_v4l2.MAX_LISTED


def test_listing_a_device_that_is_not_there_gives_none():
    """With v4l2-ctl installed it fails on the path; without it there is nothing to run."""
    assert list_modes("/dev/video97") is None


# ---------------------------------------------------------------------------- the report
def test_the_mode_is_in_the_run_report(tmp_path):
    """A video source's mode (what the file holds; for a camera what its driver set) is in the
    runtime's report under source_stats.mode, through the real loop."""
    n = 4
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(n)],
                          [truth_xy(i) for i in range(n)], ["L2"] * n)
    video = _video(tmp_path / "panos.avi", size=(512, 256), n=n)
    source = open_source(str(video), speed=None)
    runtime = Runtime(Localizer(load_bundle(bundle, contract=True)), source, speed=None)
    runtime.run()
    report = runtime.report()
    assert report["processed"] == n
    assert report["source_stats"]["mode"] == {"fourcc": "MJPG", "width": 512, "height": 256,
                                              "fps": 10.0}

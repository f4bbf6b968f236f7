"""V4L2 cameras and video files through OpenCV's VideoCapture.

`v4l2:/dev/video0` (or `/dev/video0`) opens a live camera (not paced, timestamps from the
monotonic clock); `file.mp4` replays a video file at its frame rate (paced like any recording).
A frame is a panorama when it is 2:1 (an equirect camera or video), else a perspective image.
A live camera whose reads fail is polled until `silent_s` (sources.py) has passed without a
frame, then it is lost and the runtime reopens it (`reopen`), however long it stays away.

Options choose the camera's mode: `v4l2:/dev/video0?width=1280&height=720&fps=30&fourcc=MJPG`

    width, height   frame size in pixels, both or neither (the size calib.yaml was made at)
    fps             frames per second, a whole number (OpenCV asks the driver for 1/N s)
    fourcc          the pixel format the camera sends, one OpenCV turns into images
                    (OPENCV_FOURCCS: MJPG, YUYV, ...)

The driver picks the nearest mode it has; what it set is read back, logged once and reported
(`source_stats.mode` in the run report and the log's diagnostics), and a mode other than the
one asked for is refused, naming the modes the camera offers (`v4l2-ctl --list-formats-ext`,
Debian's v4l-utils, when installed). Without options the driver's current mode is used and
reported the same way.
"""
from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from typing import Iterator

import cv2

from proteus_edge.edge.sources import CameraLost, Frame, FrameSource, split_options
from proteus_edge.core.errors import UserError

log = logging.getLogger("proteus_edge.edge.source_v4l2")

READ_TIMEOUT_MS = 1000   # a live read waits this long for a frame (OpenCV's default is 10 s)
MAX_SIDE = 16384
MAX_FPS = 1000
# The pixel formats OpenCV's V4L2 reader converts to BGR (cap_v4l.cpp, convertableToRgb);
# a camera sending any other (H264, say) would open but give no usable image.
OPENCV_FOURCCS = ("MJPG", "JPEG", "YUYV", "UYVY", "NV12", "NV21", "YU12", "YV12", "411P",
                  "RGB3", "BGR3", "XR24", "AR24", "GREY", "Y10", "Y16", "BA81", "GBRG", "GRBG",
                  "S910")


def _side(text: str) -> int:
    if not (text.isascii() and text.isdigit()) or not 1 <= int(text) <= MAX_SIDE:
        raise ValueError(f"give a whole number of pixels, 1 to {MAX_SIDE}")
    return int(text)


def _fps(text: str) -> int:
    if not (text.isascii() and text.isdigit()) or not 1 <= int(text) <= MAX_FPS:
        raise ValueError(f"give a whole number of frames per second, 1 to {MAX_FPS}")
    return int(text)


def _fourcc(text: str) -> str:
    code = text.upper()
    if code not in OPENCV_FOURCCS:
        raise ValueError(f"give a pixel format OpenCV reads from V4L2: {', '.join(OPENCV_FOURCCS)}")
    return code


OPTIONS = {"width": _side, "height": _side, "fps": _fps, "fourcc": _fourcc}


# ------------------------------------------------------------------ the camera's mode
def fourcc_text(code: float | int) -> str:
    """A V4L2 pixel format code as its four letters ('MJPG'; 'Y16-BE' for big-endian)."""
    value = int(code) & 0xFFFFFFFF
    big_endian = value & (1 << 31)           # V4L2's flag on the last letter's byte
    chars = bytes(((value & 0x7FFFFFFF) >> (8 * i)) & 0xFF for i in range(4))
    if not all(32 <= c < 127 for c in chars):
        return f"0x{value:08x}"
    return chars.decode("ascii").rstrip() + ("-BE" if big_endian else "")


def read_mode(capture) -> dict:
    """The mode a VideoCapture reports: fourcc, width, height, fps (None when unknown)."""
    fps = capture.get(cv2.CAP_PROP_FPS)
    return {"fourcc": fourcc_text(capture.get(cv2.CAP_PROP_FOURCC)),
            "width": int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": round(fps, 3) if fps and fps > 0 else None}


def negotiate(capture, wanted: dict) -> dict:
    """Ask for `wanted` and read back what was set. The format goes first (the sizes a camera
    offers depend on it), the size next (OpenCV applies it once both sides are set), the rate
    last (OpenCV restarts the stream on each change and reapplies the rate it holds)."""
    if "fourcc" in wanted:
        capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*wanted["fourcc"].ljust(4)))
    if "width" in wanted:
        capture.set(cv2.CAP_PROP_FRAME_WIDTH, wanted["width"])
        capture.set(cv2.CAP_PROP_FRAME_HEIGHT, wanted["height"])
    if "fps" in wanted:
        capture.set(cv2.CAP_PROP_FPS, wanted["fps"])
    return read_mode(capture)


def differences(wanted: dict, got: dict) -> list[str]:
    """The keys of `wanted` that `got` does not match (a rate within 1 % matches: drivers
    report 30 fps as 10000000/333333)."""
    off = []
    for key, value in wanted.items():
        have = got.get(key)
        if key == "fps":
            if have is None or abs(have - value) > 0.01 * value:
                off.append(key)
        elif have != value:
            off.append(key)
    return off


def describe(mode: dict) -> str:
    """'MJPG 1280x720 at 30 fps', leaving out what `mode` does not say."""
    parts = [mode["fourcc"]] if mode.get("fourcc") else []
    if mode.get("width"):
        parts.append(f"{mode['width']}x{mode['height']}")
    if mode.get("fps"):
        parts.append(f"at {mode['fps']:g} fps")
    return " ".join(parts) or "its default mode"


@dataclass(frozen=True)
class CameraMode:
    """One frame size of one pixel format a camera offers, with its rates (fps). A stepwise or
    continuous size range keeps its smallest size and step; width/height are its largest."""

    fourcc: str
    width: int
    height: int
    rates: tuple[float, ...] = ()               # discrete frame rates
    rate_range: tuple[float, float] | None = None   # continuous or stepwise rates (low, high)
    min_size: tuple[int, int] | None = None
    step: tuple[int, int] = (1, 1)

    def text(self) -> str:
        size = f"{self.width}x{self.height}" if self.min_size is None else \
            f"{self.min_size[0]}x{self.min_size[1]}-{self.width}x{self.height}"
        if self.rates:
            return f"{size} at {'/'.join(f'{r:g}' for r in self.rates)} fps"
        if self.rate_range:
            return f"{size} at {self.rate_range[0]:g}-{self.rate_range[1]:g} fps"
        return size


_FORMAT = re.compile(r"^\s*\[\d+\]: '([^']*)'")
_SIZE = re.compile(r"^\s*Size: Discrete (\d+)x(\d+)")
_SIZE_RANGE = re.compile(r"^\s*Size: (?:Stepwise|Continuous) (\d+)x(\d+) - (\d+)x(\d+)"
                         r"(?: with step (\d+)/(\d+))?")
_RATE = re.compile(r"^\s*Interval: Discrete [\d.]+s \(([\d.]+) fps\)")
_RATE_RANGE = re.compile(r"^\s*Interval: (?:Stepwise|Continuous) .*\(([\d.]+)-([\d.]+) fps\)")


def parse_formats_ext(text: str) -> list[CameraMode]:
    """The modes in `v4l2-ctl --list-formats-ext` output, in its order."""
    modes: list[CameraMode] = []
    fourcc, size, rates, rate_range = None, None, [], None

    def flush():
        if fourcc is not None and size is not None:
            w, h, min_size, step = size
            modes.append(CameraMode(fourcc, w, h, tuple(rates), rate_range, min_size, step))

    for line in text.splitlines():
        if m := _FORMAT.match(line):
            flush()
            fourcc, size, rates, rate_range = m.group(1).replace(" ", ""), None, [], None
        elif (m := _SIZE.match(line)) or (r := _SIZE_RANGE.match(line)):
            flush()
            if m:
                size = (int(m.group(1)), int(m.group(2)), None, (1, 1))
            else:
                step = (int(r.group(5)), int(r.group(6))) if r.group(5) else (1, 1)
                size = (int(r.group(3)), int(r.group(4)), (int(r.group(1)), int(r.group(2))),
                        step)
            rates, rate_range = [], None
        elif m := _RATE.match(line):
            rates.append(float(m.group(1)))
        elif m := _RATE_RANGE.match(line):
            rate_range = (float(m.group(1)), float(m.group(2)))
    flush()
    return modes


def list_modes(device: str) -> list[CameraMode] | None:
    """What `device` offers, from `v4l2-ctl --list-formats-ext`; None when v4l2-ctl is not
    installed or cannot read the device."""
    exe = shutil.which("v4l2-ctl")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "-d", device, "--list-formats-ext"], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return parse_formats_ext(out.stdout) if out.returncode == 0 else None


def check_mode(capture, wanted: dict, device: str, spec: str) -> dict:
    """Negotiate `wanted` on an open capture and return the mode set; a mode other than the
    one asked for is a UserError naming what the camera offers (or how to list it)."""
    got = negotiate(capture, wanted)
    if differences(wanted, got):
        modes = list_modes(device)
        offers = (f"it offers {describe_offers(modes, wanted.get('fourcc'))}" if modes
                  else f"`v4l2-ctl -d {device} --list-formats-ext` (package v4l-utils) lists "
                       "what it offers")
        raise UserError(f"--source {spec}: the camera cannot do {describe(wanted)} (its driver "
                        f"set {describe(got)}); {offers}")
    return got


MAX_LISTED = 8    # sizes named per format in a refusal (a webcam may list twenty)


def describe_offers(modes: list[CameraMode], fourcc: str | None = None) -> str:
    """One line: the sizes and rates of `fourcc`, the other formats by name; every format's
    sizes when `fourcc` is None or not offered."""
    by_format: dict[str, list[CameraMode]] = {}
    for mode in modes:
        by_format.setdefault(mode.fourcc, []).append(mode)
    shown = [fourcc] if fourcc in by_format else list(by_format)
    parts = []
    for name in shown:
        sizes = [m.text() for m in by_format[name]]
        parts.append(f"{name} " + ", ".join(sizes[:MAX_LISTED])
                     + (f", … ({len(sizes)} sizes)" if len(sizes) > MAX_LISTED else ""))
    others = [name for name in by_format if name not in shown]
    return "; ".join(parts) + (f" (also {', '.join(others)})" if others else "")


def _is_pano(image) -> bool:
    h, w = image.shape[:2]
    return abs(w - 2 * h) <= 2


class VideoSource(FrameSource):
    name = "v4l2"

    def __init__(self, spec: str, device: str, live: bool, options: dict | None = None,
                 **kwargs):
        super().__init__(spec, **kwargs)

        self.device = device
        self.live = live
        self.options = options or {}
        self.capture = None
        self._open(spec)
        if live:   # at warning level: the one the CLI prints (it configures no logging)
            log.warning("camera %s: %s", device, describe(self.stats.mode))
        fps = self.capture.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and fps > 0 else 30.0
        self.index = 0

    def _open(self, spec: str) -> None:
        if self.live:
            self.capture = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
            timeout = getattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC", None)
            if timeout is not None and self.capture.isOpened():
                self.capture.set(timeout, READ_TIMEOUT_MS)    # unsupported: the 10 s default
        else:
            self.capture = cv2.VideoCapture(self.device, cv2.CAP_ANY)
        if not self.capture.isOpened():
            what = "camera" if self.live else "video file"
            raise UserError(f"--source {spec}: cannot open the {what} {self.device} "
                            + ("(is it plugged in, and are you in the 'video' group?)"
                               if self.live else "(missing, or a codec OpenCV cannot read)"))
        if not self.live:
            self.stats.mode = read_mode(self.capture)     # what the file holds, reported
            return
        try:
            got = check_mode(self.capture, self.options, self.device, spec)
        except UserError:
            self._release()
            raise
        if self.stats.mode is not None and got != self.stats.mode:
            log.warning("camera %s came back as %s (was %s)", self.device, describe(got),
                        describe(self.stats.mode))
        self.stats.mode = got

    def reopen(self) -> None:
        self._release()
        if not os.path.exists(self.device):
            raise CameraLost(f"{self.device} is not there (unplugged?)")
        self._open(self.spec)

    def _frames(self) -> Iterator[Frame]:
        while not self._closed:
            ok, image = self.capture.read()
            if not ok or image is None:
                if not self.live:
                    # A file: a broken frame mid-file is skipped, the end of the file ends it.
                    pos = self.capture.get(cv2.CAP_PROP_POS_FRAMES)
                    total = self.capture.get(cv2.CAP_PROP_FRAME_COUNT)
                    if total > 0 and pos < total - 1:
                        self.failed(f"{self.device} frame {int(pos)}", "cannot be decoded")
                        self.index += 1
                        continue
                    return
                if not os.path.exists(self.device):
                    raise CameraLost(f"{self.device} is gone (unplugged?)")
                time.sleep(0.05)
                yield None                # nothing this time: the base class times the silence
                continue
            index = self.index
            self.index += 1
            if self.live:
                t_ns = time.monotonic_ns()
            else:
                msec = self.capture.get(cv2.CAP_PROP_POS_MSEC)
                t_ns = int(msec * 1e6) if msec and msec > 0 else int(index * 1e9 / self.fps)
            yield Frame(t_ns, image, "pano" if _is_pano(image) else "perspective", None, None,
                        source_id=f"{self.device}#{index}")

    def _release(self) -> None:
        try:
            if self.capture is not None:
                self.capture.release()
        except Exception:
            pass

    def close(self) -> None:
        super().close()
        self._release()


def create(spec: str, speed=1.0, min_pano_width=None, camera_size=None) -> VideoSource:
    # camera_size is not used: the mode is the spec's or the driver's (the device may be a
    # panoramic camera, which calib.yaml does not describe)
    if spec.startswith("v4l2:"):
        device, options = split_options(spec, spec[len("v4l2:"):], OPTIONS)
        device = device or "/dev/video0"
        if ("width" in options) != ("height" in options):
            raise UserError(f"--source {spec}: give width and height together (a camera mode "
                            "is a size, e.g. ?width=1280&height=720)")
        if not os.path.exists(device):
            raise UserError(f"--source {spec}: {device} does not exist (list cameras with "
                            "`ls /dev/video*` or `v4l2-ctl --list-devices`)")
        return VideoSource(spec, device, live=True, options=options, speed=speed,
                           min_pano_width=min_pano_width)
    if spec.startswith("/dev/video"):
        return create("v4l2:" + spec, speed, min_pano_width)
    if not os.path.isfile(spec):
        raise UserError(f"--source {spec}: no such video file")
    return VideoSource(spec, spec, live=False, speed=speed, min_pano_width=min_pano_width)

"""Frame sources: one interface, one module per kind of camera or recording.

`open_source(spec, ...)` parses `--source`:

    replay.mcap            MCAP replay (source_mcap), unfinished files included
    DIR                    an XHZ dataset root, a scene folder, a pano/ folder, or a sim output
                           folder with survey/ (source_folder)
    v4l2:/dev/videoN       a V4L2 camera through OpenCV (source_v4l2); options choose its mode:
                           v4l2:/dev/video0?width=1280&height=720&fps=30&fourcc=MJPG
    file.mp4 (…)           a video file through OpenCV (source_v4l2)
    oak: / oak:<id>        a Luxonis OAK camera through depthai, optional extra (source_oak)

Every source yields `Frame`s. Recordings are paced on the monotonic clock (`Pacer`: real time,
×N, or as fast as possible); live cameras are not. A frame that cannot be decoded is logged,
counted in `stats` and skipped; an image whose header declares more than `MAX_PIXELS` is refused
before it is decoded.

A recording that ends ends the run. A live camera never ends: one that vanishes (its read
raises), stops, or stays silent for `silent_s` raises `CameraLost`, and the runtime reopens it
(`reopen()`) with backoff while the run goes on.
"""
from __future__ import annotations

import importlib
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from proteus_edge.core.errors import UserError

log = logging.getLogger("proteus_edge.edge.sources")

MAX_PIXELS = 50_000_000       # an image header declaring more is refused (8K panoramas are 30 Mpx)
MAX_PACED_GAP_S = 60.0        # a recording's time jumping further ahead restarts the pacing
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".mjpeg", ".mjpg", ".h264")


@dataclass
class GroundTruth:
    """What a recording knows about where the camera really was (metres, ship frame)."""

    x: float
    y: float
    deck: str | None = None
    heading_deg: float | None = None
    scene: str | None = None
    frame: int | None = None


@dataclass
class Frame:
    """One camera frame. `t_ns`: capture time (the recording's log_time, or the monotonic clock
    for live cameras). `kind`: 'pano' (equirectangular) or 'perspective'. `azimuth_deg`: the
    boresight azimuth when the source knows it (None: the camera's mount yaw applies)."""

    t_ns: int
    image: np.ndarray
    kind: str
    azimuth_deg: float | None = None
    ground_truth: GroundTruth | None = None
    seq: int = 0
    source_id: str = ""
    decode_scale: int = 1          # the panorama was decoded at 1/decode_scale of its size
    decode_ms: float = 0.0         # time spent decoding this frame (0 when the camera decodes)


@dataclass
class SourceStats:
    frames: int = 0                # frames yielded
    decode_failures: int = 0       # frames skipped because they could not be decoded
    bad_messages: int = 0          # recording messages (ground truth) that were unusable, skipped
    truncated: bool = False        # an MCAP recording ended mid-record (unfinished file)
    notes: list[str] = field(default_factory=list)
    mode: dict | None = None       # a camera's mode as its driver set it (fourcc, size, fps)

    def to_dict(self) -> dict:
        return {"frames": self.frames, "decode_failures": self.decode_failures,
                "bad_messages": self.bad_messages, "truncated": self.truncated,
                "notes": self.notes[-20:], "mode": self.mode}


class CameraLost(Exception):
    """A live camera vanished or went silent; the runtime reopens it (`FrameSource.reopen`)."""


class FrameSource:
    """Base class. Subclasses implement `_frames()`; `live` sources are not paced. A live
    source's `_frames()` yields None when it polled the device and got nothing (so silence is
    seen), and implements `reopen()`."""

    live = False
    name = "source"
    silent_s = 3.0                 # a live camera without a frame this long is lost

    def __init__(self, spec: str, speed: float | None = 1.0, min_pano_width: int | None = None):
        self.spec = spec
        self.speed = speed
        self.min_pano_width = min_pano_width
        self.stats = SourceStats()
        self._closed = False
        self._seq = 0                  # frame numbers run on across reopens

    def _frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def expected_frames(self) -> int | None:
        """How many frames a recording holds, when known cheaply (for the progress bar)."""
        return None

    def frames(self) -> Iterator[Frame]:
        """The source's frames; a live source raises CameraLost when it vanishes, ends or stays
        silent for `silent_s` (then `reopen()` and iterate again)."""
        pacer = None if self.live else Pacer(self.speed, lambda: self._closed)
        last = time.monotonic()
        for frame in self._frames():
            if self._closed:
                return
            if frame is None:          # a live source polled and got nothing
                silent = time.monotonic() - last
                if silent > self.silent_s:
                    raise CameraLost(f"no frame for {silent:.1f} s")
                continue
            last = time.monotonic()
            if pacer is not None:
                pacer.wait(frame.t_ns)
            frame.seq = self._seq
            self._seq += 1
            self.stats.frames += 1
            yield frame
        if self.live and not self._closed:
            raise CameraLost("the camera stream ended")

    def reopen(self) -> None:
        """Close the device and open it again; raises while it is not back. Live sources only."""
        raise NotImplementedError(f"{self.name} sources are not reopened")

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def close(self) -> None:
        self._closed = True

    def failed(self, what: str, reason: str) -> None:
        """Count and log a frame that cannot be used; never raise."""
        self.stats.decode_failures += 1
        note = f"{what}: {reason}"
        self.stats.notes.append(note)
        log.warning("skipped frame %s", note)


def parse_speed(text: str | float | None) -> float | None:
    """'1' real time, 'N' ×N, 'max' as fast as possible (None). None (no flag) is real time."""
    if text is None:
        return 1.0
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        t = str(text).strip().lower()
        if t in ("max", "inf", "0"):
            return None
        try:
            value = float(t.rstrip("x"))
        except ValueError:
            raise UserError(f"--speed {text!r}: give 1 (real time), a factor like 4, or max") from None
    if not math.isfinite(value) or value <= 0:
        return None
    return value


class Pacer:
    """Releases recorded frames at their recorded spacing / speed on the monotonic clock.
    A frame that is already late is released at once (the runtime drops stale frames). Time
    going backwards, or jumping ahead more than MAX_PACED_GAP_S, restarts the pacing there
    (a damaged or far-off timestamp never stalls the replay); `closed()` ends a wait."""

    def __init__(self, speed: float | None, closed=lambda: False):
        self.speed = speed
        self.closed = closed
        self.t0_ns: int | None = None
        self.wall0: float = 0.0
        self.last_ns: int | None = None

    def wait(self, t_ns: int) -> None:
        if self.speed is None:
            return
        now = time.monotonic()
        if self.t0_ns is None or t_ns < self.t0_ns or \
                (t_ns - self.last_ns) / 1e9 > MAX_PACED_GAP_S:
            self.t0_ns, self.wall0, self.last_ns = t_ns, now, t_ns
            return
        self.last_ns = t_ns
        due = self.wall0 + (t_ns - self.t0_ns) / 1e9 / self.speed
        while due > now and not self.closed():
            time.sleep(min(due - now, 0.2))
            now = time.monotonic()


def split_options(spec: str, base: str, accepted: dict) -> tuple[str, dict]:
    """`base` is `spec` without its prefix, e.g. `/dev/video0?width=1280&fps=30`: returns
    ('/dev/video0', {'width': 1280, 'fps': 30}). `accepted` maps each key to a parser that
    raises ValueError saying what it accepts; an unknown, repeated or empty key, or a value
    its parser refuses, is a UserError naming the key and what is accepted."""
    path, sep, query = base.partition("?")
    options: dict = {}
    if not sep:
        return path, options
    keys = ", ".join(accepted)
    for item in query.split("&"):
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        if key not in accepted:
            what = f"unknown option {key!r}" if key else "an empty option"
            raise UserError(f"--source {spec}: {what} (accepted: {keys}, as ?key=value&key=value)")
        if not eq or not value.strip():
            raise UserError(f"--source {spec}: {key} has no value (give {key}=VALUE)")
        if key in options:
            raise UserError(f"--source {spec}: {key} is given twice")
        try:
            options[key] = accepted[key](value.strip())
        except ValueError as exc:
            raise UserError(f"--source {spec}: {key}={value}: {exc}") from None
    return path, options


# ------------------------------------------------------------------ panorama decoding
_REDUCED_FLAGS = None


def _reduced_flags() -> dict[int, int]:
    global _REDUCED_FLAGS
    if _REDUCED_FLAGS is None:
        _REDUCED_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
                          4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
    return _REDUCED_FLAGS


def min_pano_width_for_crop(width: int, hfov_deg: float) -> int:
    """Smallest panorama width whose angular resolution matches the crop's at its centre
    (the crop's focal length in pixels per radian, times 2π)."""
    focal = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return int(math.ceil(2.0 * math.pi * focal))


def reduce_factor(pano_width: int, min_width: int | None) -> int:
    """Largest JPEG decode reduction (1, 2, 4, 8) that still leaves `min_width` columns."""
    if not min_width or pano_width <= 0:
        return 1
    factor = 1
    for f in (2, 4, 8):
        if pano_width // f >= min_width:
            factor = f
    return factor


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def jpeg_size(data: bytes | memoryview | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker without decoding it; None if not found. Walks
    the segments by their lengths (however long the EXIF before it), up to the scan data."""
    buf = memoryview(data).cast("B") if not isinstance(data, bytes) else data
    if len(buf) < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        return None
    i = 2
    while i + 9 < len(buf):
        if buf[i] != 0xFF:
            i += 1
            continue
        marker = buf[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xD9, 0xDA):       # end of image, start of scan: no frame header before
            return None
        length = int.from_bytes(buf[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height = int.from_bytes(buf[i + 5:i + 7], "big")
            width = int.from_bytes(buf[i + 7:i + 9], "big")
            return width, height
        i += 2 + length
    return None


def png_size(data: bytes | memoryview | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk (which must come first); None if not a PNG."""
    head = bytes(memoryview(data).cast("B")[:24]) if not isinstance(data, bytes) else data[:24]
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


class ImageRefused(ValueError):
    """An image that is not decoded: its header is missing or declares too many pixels."""


def decode_image(data: bytes | np.ndarray, min_pano_width: int | None = None,
                 panorama: bool = True) -> tuple[np.ndarray | None, int]:
    """Decode JPEG/PNG bytes to BGR. Panoramas are decoded reduced when `min_pano_width` allows.
    Returns (image or None when the decoder fails, reduction factor). The size is read from
    the header first: an image declaring more than MAX_PIXELS, or whose header cannot be read,
    raises ImageRefused without being decoded (a 631-byte JPEG may declare 8000x8000)."""
    arr = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    if arr.size == 0:
        raise ImageRefused("empty image")
    is_png = arr[:8].tobytes() == PNG_SIGNATURE
    size = png_size(arr) if is_png else jpeg_size(arr)
    if size is None:
        raise ImageRefused("no PNG or JPEG header with the image size")
    width, height = size
    if width * height > MAX_PIXELS:
        raise ImageRefused(f"header declares {width}x{height} pixels, over the "
                           f"{MAX_PIXELS // 1_000_000} Mpixel limit")
    factor = 1
    if panorama and min_pano_width and not is_png:
        factor = reduce_factor(width, min_pano_width)
    try:
        image = cv2.imdecode(arr, _reduced_flags()[factor])
    except cv2.error:
        image = None
    return image, factor


# ------------------------------------------------------------------ registry
# (module, predicate on the spec string); the first match opens the source.
def _is_oak(spec: str) -> bool:
    return spec == "oak" or spec.startswith("oak:")


def _is_v4l2(spec: str) -> bool:
    return spec.startswith("v4l2:") or spec.startswith("/dev/video") or \
        Path(spec).suffix.lower() in VIDEO_SUFFIXES


def _is_mcap(spec: str) -> bool:
    return spec.lower().endswith(".mcap")


def _is_folder(spec: str) -> bool:
    return os.path.isdir(spec)


REGISTRY = [
    ("proteus_edge.edge.source_oak", _is_oak),
    ("proteus_edge.edge.source_v4l2", _is_v4l2),
    ("proteus_edge.edge.source_mcap", _is_mcap),
    ("proteus_edge.edge.source_folder", _is_folder),
]


def open_source(spec: str, speed: float | str | None = 1.0,
                min_pano_width: int | None = None,
                camera_size: tuple[int, int] | None = None) -> FrameSource:
    """Open the source named by `--source`. `camera_size`: the bundle's calibrated camera size
    (calib.yaml), the size a camera that is told its output (OAK) delivers when the spec names
    none. Raises UserError with a fix when it cannot."""
    spec = str(spec).strip()
    if not spec:
        raise UserError("--source is empty: give replay.mcap, a pano folder, v4l2:/dev/video0, "
                        "a video file or oak:")
    # None (or 'max') is as fast as possible; a number is ×N; a string is parsed like --speed
    speed_value = speed if speed is None or isinstance(speed, (int, float)) else parse_speed(speed)
    if speed_value is not None and speed_value <= 0:
        speed_value = None
    for module_name, matches in REGISTRY:
        if matches(spec):
            module = importlib.import_module(module_name)
            return module.create(spec, speed=speed_value, min_pano_width=min_pano_width,
                                 camera_size=camera_size)
    if not os.path.exists(spec):
        raise UserError(f"--source {spec}: no such file or folder (give replay.mcap, a pano "
                        "folder, v4l2:/dev/video0, a video file or oak:)")
    raise UserError(f"--source {spec}: not a kind of source proteus-edge reads (*.mcap, a folder "
                    f"of panoramas, v4l2:/dev/videoN, a video file ({', '.join(VIDEO_SUFFIXES)}), "
                    "oak:)")

"""Frame sources: one interface, one module per kind of camera or recording.

`open_source(spec, ...)` parses `--source`:

    replay.mcap            MCAP replay (source_mcap), unfinished files included
    DIR                    an XHZ dataset root, a scene folder, a pano/ folder, or a sim output
                           folder with survey/ (source_folder)
    v4l2:/dev/videoN       a V4L2 camera through OpenCV (source_v4l2)
    file.mp4 (…)           a video file through OpenCV (source_v4l2)
    oak: / oak:<id>        a Luxonis OAK camera through depthai, optional extra (source_oak)

Every source yields `Frame`s. Recordings are paced on the monotonic clock (`Pacer`: real time,
×N, or as fast as possible); live cameras are not. A frame that cannot be decoded is logged,
counted in `stats` and skipped.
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
    gaps: int = 0                  # camera gaps (no frame for far longer than the frame period)
    truncated: bool = False        # an MCAP recording ended mid-record (unfinished file)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"frames": self.frames, "decode_failures": self.decode_failures,
                "gaps": self.gaps, "truncated": self.truncated, "notes": self.notes[-20:]}


class FrameSource:
    """Base class. Subclasses implement `_frames()`; `live` sources are not paced."""

    live = False
    name = "source"

    def __init__(self, spec: str, speed: float | None = 1.0, min_pano_width: int | None = None):
        self.spec = spec
        self.speed = speed
        self.min_pano_width = min_pano_width
        self.stats = SourceStats()
        self._closed = False

    def _frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def expected_frames(self) -> int | None:
        """How many frames a recording holds, when known cheaply (for the progress bar)."""
        return None

    def frames(self) -> Iterator[Frame]:
        pacer = None if self.live else Pacer(self.speed)
        seq = 0
        for frame in self._frames():
            if self._closed:
                return
            if pacer is not None:
                pacer.wait(frame.t_ns)
            frame.seq = seq
            seq += 1
            self.stats.frames += 1
            yield frame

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
    A frame that is already late is released at once (the runtime drops stale frames)."""

    def __init__(self, speed: float | None):
        self.speed = speed
        self.t0_ns: int | None = None
        self.wall0: float = 0.0

    def wait(self, t_ns: int) -> None:
        if self.speed is None:
            return
        now = time.monotonic()
        if self.t0_ns is None or t_ns < self.t0_ns:      # first frame, or time went backwards
            self.t0_ns, self.wall0 = t_ns, now
            return
        due = self.wall0 + (t_ns - self.t0_ns) / 1e9 / self.speed
        if due > now:
            time.sleep(due - now)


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


def jpeg_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker without decoding it; None if not found."""
    buf = bytes(data[:65536]) if len(data) > 65536 else bytes(data)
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
        length = int.from_bytes(buf[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            height = int.from_bytes(buf[i + 5:i + 7], "big")
            width = int.from_bytes(buf[i + 7:i + 9], "big")
            return width, height
        i += 2 + length
    return None


def decode_image(data: bytes | np.ndarray, min_pano_width: int | None = None,
                 panorama: bool = True) -> tuple[np.ndarray | None, int]:
    """Decode JPEG/PNG bytes to BGR. Panoramas are decoded reduced when `min_pano_width` allows.
    Returns (image or None, reduction factor)."""
    arr = data if isinstance(data, np.ndarray) else np.frombuffer(data, dtype=np.uint8)
    if arr.size == 0:
        return None, 1
    factor = 1
    if panorama and min_pano_width:
        size = jpeg_size(arr[:65536].tobytes())
        if size is not None:
            factor = reduce_factor(size[0], min_pano_width)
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
                min_pano_width: int | None = None) -> FrameSource:
    """Open the source named by `--source`. Raises UserError with a fix when it cannot."""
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
            return module.create(spec, speed=speed_value, min_pano_width=min_pano_width)
    if not os.path.exists(spec):
        raise UserError(f"--source {spec}: no such file or folder (give replay.mcap, a pano "
                        "folder, v4l2:/dev/video0, a video file or oak:)")
    raise UserError(f"--source {spec}: not a kind of source proteus-edge reads (*.mcap, a folder "
                    f"of panoramas, v4l2:/dev/videoN, a video file ({', '.join(VIDEO_SUFFIXES)}), "
                    "oak:)")

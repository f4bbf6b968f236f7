"""Luxonis OAK cameras through depthai 3 (the optional `[oak]` extra).

`oak:` opens the first attached device, `oak:<id>` (device id, USB port name or IP) a given
one; `?width=W&height=H&fps=F` sets the one output requested from the colour camera (default:
the size of the bundle's calib.yaml, 640x480 without one, at 15 fps; see `calib camera
--from-oak`).

The device is found first (core/oak.py), then opened by its id, and only then is the
pipeline built on it: a Camera node on the colour socket (CAM_A) with one BGR
output, scaled and centre-cropped to the size (ImgResizeMode.CROP, which is what
CalibrationHandler.getCameraIntrinsics(keepAspectRatio=True) describes), read through a
non-blocking queue of depth 1 (the newest frame wins). Frame times are the device's capture
times (mid-exposure) on the host's monotonic clock: depthai keeps the device clock synced to
`dai.Clock`, which is the host's steady clock.

depthai's own reconnection is turned off: a device that is unplugged or resets closes its
queue or stops the pipeline, this source raises CameraLost, and the runtime reopens it
(`reopen`: find the same device id again, open it, start the pipeline) with its backoff, the
one mechanism every live camera shares.
"""
from __future__ import annotations

import math
import time
from datetime import timedelta
from typing import Iterator

from proteus_edge.core.errors import UserError
from proteus_edge.core.oak import DEFAULT_SIZE, find_device, first_line, import_depthai
from proteus_edge.edge.sources import CameraLost, Frame, FrameSource, split_options

DEFAULT_FPS = 15.0             # above the runtime's rate (5 Hz), so the newest frame is fresh
MAX_FPS = 60.0
POLL = timedelta(milliseconds=100)   # one wait on the queue; silence is timed by the base class


def _side(text: str) -> int:
    if not (text.isascii() and text.isdigit()) or int(text) < 16 or int(text) % 2:
        raise ValueError("width and height must be even numbers of pixels, at least 16")
    return int(text)


def _fps(text: str) -> float:
    try:
        fps = float(text)
    except ValueError:
        fps = math.nan
    if not 0 < fps <= MAX_FPS:
        raise ValueError(f"fps must be a number in (0, {MAX_FPS:g}]")
    return fps


OPTIONS = {"width": _side, "height": _side, "fps": _fps}


def parse_spec(spec: str, default_size: tuple[int, int] | None = None
               ) -> tuple[str, tuple[int, int], float]:
    """'oak:[ID][?width=W&height=H&fps=F]' -> (ID or '', (W, H), F); without a size,
    `default_size` (the bundle's calibrated one) or DEFAULT_SIZE."""
    body = spec[len("oak:"):] if spec.startswith("oak:") else ""
    wanted, options = split_options(spec, body, OPTIONS)
    if ("width" in options) != ("height" in options):
        raise UserError(f"--source {spec}: give width and height together")
    size = (options["width"], options["height"]) if "width" in options else \
        tuple(default_size or DEFAULT_SIZE)
    return wanted, size, options.get("fps", DEFAULT_FPS)


def _ns(stamp: timedelta) -> int:
    return ((stamp.days * 86400 + stamp.seconds) * 1_000_000 + stamp.microseconds) * 1000


class OakSource(FrameSource):
    name = "oak"
    live = True

    def __init__(self, spec: str, camera_size: tuple[int, int] | None = None, **kwargs):
        super().__init__(spec, **kwargs)
        self.wanted, self.size, self.fps = parse_spec(spec, camera_size)
        self.dai = import_depthai(f"--source {spec}")
        self.device = self.pipeline = self.queue = None
        self.index = 0
        info = find_device(self.dai, self.wanted, f"--source {spec}")
        self.device_id = info.getDeviceId()       # a reopen looks for this same device
        try:
            self._connect(info)
        except Exception as exc:
            raise UserError(f"--source {spec}: cannot start OAK {self.device_id} "
                            f"({first_line(exc)})") from None

    # -- the device side: everything here talks to the OAK ------------------------------------
    def _connect(self, info) -> None:
        """Open the device by `info`, build the pipeline on it and start it."""
        dai = self.dai
        self.device = dai.Device(info)
        try:
            self.device.setMaxReconnectionAttempts(0)     # the runtime reopens, not depthai
            self.pipeline = dai.Pipeline(self.device)
            camera = self.pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
            output = camera.requestOutput(self.size, dai.ImgFrame.Type.BGR888i,
                                          dai.ImgResizeMode.CROP, self.fps)
            self.queue = output.createOutputQueue(maxSize=1, blocking=False)
            self.pipeline.start()
        except BaseException:
            self._release()
            raise

    def _release(self) -> None:
        """Stop the pipeline and close the device; a device already gone raises, ignored."""
        pipeline, device = self.pipeline, self.device
        self.pipeline = self.device = self.queue = None
        for step in ((pipeline.stop if pipeline is not None else None),
                     (device.close if device is not None else None)):
            if step is not None:
                try:
                    step()
                except Exception:
                    pass

    def reopen(self) -> None:
        self._release()
        try:
            info = find_device(self.dai, self.device_id, f"--source {self.spec}")
            self._connect(info)
        except Exception as exc:
            raise CameraLost(first_line(exc)) from None

    # -- frames --------------------------------------------------------------------------------
    def _frames(self) -> Iterator[Frame]:
        queue, pipeline = self.queue, self.pipeline     # close() may clear them meanwhile
        if queue is None:
            raise CameraLost(f"OAK {self.device_id} is not open")
        offset = self.dai.CameraExposureOffset.MIDDLE
        while not self._closed:
            try:
                packet = queue.get(POLL)
                running = pipeline.isRunning()
            except Exception as exc:      # the queue closes when the device is lost
                if self._closed:
                    return
                raise CameraLost(f"OAK {self.device_id} disconnected ({first_line(exc)})") from None
            if packet is None:
                if not running:
                    raise CameraLost(f"OAK {self.device_id}: the pipeline stopped")
                yield None                    # nothing yet: the base class times the silence
                continue
            index = self.index
            self.index += 1
            image = packet.getCvFrame()
            if image is None or image.shape[1::-1] != self.size:
                got = "empty" if image is None else f"{image.shape[1]}x{image.shape[0]}"
                self.failed(f"oak frame {index}", f"{got}, not the {self.size[0]}x"
                            f"{self.size[1]} requested")
                continue
            now = time.monotonic_ns()
            stamp = _ns(packet.getTimestamp(offset))
            yield Frame(stamp if 0 < stamp <= now else now, image, "perspective", None, None,
                        source_id=f"oak:{self.device_id}#{packet.getSequenceNum()}")

    def close(self) -> None:
        super().close()
        self._release()


def create(spec: str, speed=1.0, min_pano_width=None, camera_size=None) -> OakSource:
    return OakSource(spec, camera_size=camera_size, speed=speed, min_pano_width=min_pano_width)

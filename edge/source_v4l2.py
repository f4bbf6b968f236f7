"""V4L2 cameras and video files through OpenCV's VideoCapture.

`v4l2:/dev/video0` (or `/dev/video0`) opens a live camera (not paced, timestamps from the
monotonic clock); `file.mp4` replays a video file at its frame rate (paced like any recording).
A frame is a panorama when it is 2:1 (an equirect camera or video), else a perspective image.
A live camera whose reads fail is polled until `silent_s` (sources.py) has passed without a
frame, then it is lost and the runtime reopens it (`reopen`), however long it stays away.
"""
from __future__ import annotations

import os
import time
from typing import Iterator

import cv2

from proteus_edge.edge.sources import CameraLost, Frame, FrameSource
from proteus_edge.core.errors import UserError

READ_TIMEOUT_MS = 1000   # a live read waits this long for a frame (OpenCV's default is 10 s)


def _is_pano(image) -> bool:
    h, w = image.shape[:2]
    return abs(w - 2 * h) <= 2


class VideoSource(FrameSource):
    name = "v4l2"

    def __init__(self, spec: str, device: str, live: bool, **kwargs):
        super().__init__(spec, **kwargs)

        self.device = device
        self.live = live
        self.capture = None
        self._open(spec)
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


def create(spec: str, speed=1.0, min_pano_width=None) -> VideoSource:
    if spec.startswith("v4l2:"):
        device = spec[len("v4l2:"):] or "/dev/video0"
        if not os.path.exists(device):
            raise UserError(f"--source {spec}: {device} does not exist (list cameras with "
                            "`ls /dev/video*` or `v4l2-ctl --list-devices`)")
        return VideoSource(spec, device, live=True, speed=speed, min_pano_width=min_pano_width)
    if spec.startswith("/dev/video"):
        return create("v4l2:" + spec, speed, min_pano_width)
    if not os.path.isfile(spec):
        raise UserError(f"--source {spec}: no such video file")
    return VideoSource(spec, spec, live=False, speed=speed, min_pano_width=min_pano_width)

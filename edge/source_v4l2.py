"""V4L2 cameras and video files through OpenCV's VideoCapture.

`v4l2:/dev/video0` (or `/dev/video0`) opens a live camera (not paced, timestamps from the
monotonic clock); `file.mp4` replays a video file at its frame rate (paced like any recording).
A frame is a panorama when it is 2:1 (an equirect camera or video), else a perspective image.
A camera that stops delivering is retried; a gap longer than a second is counted.
"""
from __future__ import annotations

import logging
import os
import time
from typing import Iterator

import cv2

from proteus_edge.edge.sources import Frame, FrameSource
from proteus_edge.core.errors import UserError

log = logging.getLogger("proteus_edge.edge.source_v4l2")

GAP_S = 1.0              # no frame for this long counts as a camera gap
GIVE_UP_S = 10.0         # a live camera silent this long ends the source


def _is_pano(image) -> bool:
    h, w = image.shape[:2]
    return abs(w - 2 * h) <= 2


class VideoSource(FrameSource):
    name = "v4l2"

    def __init__(self, spec: str, device: str, live: bool, **kwargs):
        super().__init__(spec, **kwargs)

        self.device = device
        self.live = live
        api = cv2.CAP_V4L2 if live else cv2.CAP_ANY
        self.capture = cv2.VideoCapture(device, api)
        if not self.capture.isOpened():
            what = "camera" if live else "video file"
            raise UserError(f"--source {spec}: cannot open the {what} {device} "
                            + ("(is it plugged in, and are you in the 'video' group?)" if live
                               else "(missing, or a codec OpenCV cannot read)"))
        fps = self.capture.get(cv2.CAP_PROP_FPS)
        self.fps = fps if fps and fps > 0 else 30.0

    def _frames(self) -> Iterator[Frame]:
        index = 0
        last_ok = time.monotonic()
        in_gap = False
        while not self._closed:
            ok, image = self.capture.read()
            if not ok or image is None:
                if not self.live:
                    # A file: a broken frame mid-file is skipped, the end of the file ends it.
                    pos = self.capture.get(cv2.CAP_PROP_POS_FRAMES)
                    total = self.capture.get(cv2.CAP_PROP_FRAME_COUNT)
                    if total > 0 and pos < total - 1:
                        self.failed(f"{self.device} frame {int(pos)}", "cannot be decoded")
                        index += 1
                        continue
                    return
                silent = time.monotonic() - last_ok
                if silent > GAP_S and not in_gap:
                    in_gap = True
                    self.stats.gaps += 1
                    log.warning("%s: no frame for %.1f s", self.device, silent)
                if silent > GIVE_UP_S:
                    self.stats.notes.append(f"{self.device} silent for {silent:.0f} s; stopped")
                    return
                time.sleep(0.05)
                continue
            last_ok = time.monotonic()
            in_gap = False
            if self.live:
                t_ns = time.monotonic_ns()
            else:
                msec = self.capture.get(cv2.CAP_PROP_POS_MSEC)
                t_ns = int(msec * 1e6) if msec and msec > 0 else int(index * 1e9 / self.fps)
            yield Frame(t_ns, image, "pano" if _is_pano(image) else "perspective", None, None,
                        source_id=f"{self.device}#{index}")
            index += 1

    def close(self) -> None:
        super().close()
        try:
            self.capture.release()
        except Exception:
            pass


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

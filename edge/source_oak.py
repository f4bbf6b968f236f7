"""Luxonis OAK cameras through depthai (the optional `[oak]` extra).

`oak:` opens the first attached device, `oak:<device-id>` (MxId or name) a given one. depthai is
imported only here, and the attached devices are probed first: a bare `dai.Pipeline()` with no
device waits ~10 s and then raises, which is no way to tell a user that nothing is plugged in.
A device that disconnects mid-run (depthai raises from the queue) or stops sending is lost;
the runtime reopens it (`reopen`: probe again, by its id, and start the pipeline).
"""
from __future__ import annotations

import time
from typing import Iterator

from proteus_edge.edge.sources import CameraLost, Frame, FrameSource
from proteus_edge.core.errors import UserError

PREVIEW_SIZE = (1280, 720)


def _import_depthai():
    try:
        import depthai as dai  # noqa: PLC0415 - optional extra
    except ImportError:
        raise UserError("oak: sources need depthai, which is not installed: "
                        "pip install proteus-edge[oak]") from None
    return dai


def _device_id(info) -> str:
    for attr in ("getDeviceId", "getMxId"):
        if hasattr(info, attr):
            return str(getattr(info, attr)())
    return str(getattr(info, "mxid", getattr(info, "name", "?")))


class OakSource(FrameSource):
    name = "oak"
    live = True

    def __init__(self, spec: str, **kwargs):
        super().__init__(spec, **kwargs)
        self.dai = _import_depthai()
        self.wanted = spec[len("oak:"):] if spec.startswith("oak:") else ""
        self.device_info = self._probe()
        self.device = None
        self.queue = None
        self.index = 0

    def _probe(self):
        """The attached device to open: the wanted one, or the first."""
        available = list(self.dai.Device.getAllAvailableDevices())
        if not available:
            raise UserError("oak: no OAK device is attached (check the USB cable and "
                            "`lsusb | grep 03e7`)")
        if not self.wanted:
            return available[0]
        matches = [d for d in available
                   if _device_id(d) == self.wanted or getattr(d, "name", None) == self.wanted]
        if not matches:
            ids = ", ".join(_device_id(d) for d in available)
            raise UserError(f"oak:{self.wanted}: no such device attached (attached: {ids})")
        return matches[0]

    def reopen(self) -> None:
        self._close_device()
        try:
            self.device_info = self._probe()
        except UserError as exc:
            raise CameraLost(str(exc)) from None
        self._start()

    def _start(self) -> None:
        dai = self.dai
        pipeline = dai.Pipeline()
        cam = pipeline.create(dai.node.ColorCamera)
        cam.setPreviewSize(*PREVIEW_SIZE)
        cam.setInterleaved(False)
        cam.setColorOrder(dai.ColorCameraProperties.ColorOrder.BGR)
        out = pipeline.create(dai.node.XLinkOut)
        out.setStreamName("rgb")
        cam.preview.link(out.input)
        self.device = dai.Device(pipeline, self.device_info)
        self.queue = self.device.getOutputQueue("rgb", maxSize=1, blocking=False)

    def _frames(self) -> Iterator[Frame]:
        if self.device is None:
            self._start()
        while not self._closed:
            packet = self.queue.tryGet()      # raises once the device is disconnected
            if packet is None:
                time.sleep(0.005)
                yield None                    # nothing yet: the base class times the silence
                continue
            image = packet.getCvFrame()
            if image is None:
                self.failed(f"oak frame {self.index}", "empty frame")
                continue
            yield Frame(time.monotonic_ns(), image, "perspective", None, None,
                        source_id=f"oak#{self.index}")
            self.index += 1

    def _close_device(self) -> None:
        device, self.device, self.queue = self.device, None, None
        if device is not None:
            try:
                device.close()
            except Exception:   # a device that is already gone
                pass

    def close(self) -> None:
        super().close()
        self._close_device()


def create(spec: str, speed=1.0, min_pano_width=None) -> OakSource:
    return OakSource(spec, speed=speed, min_pano_width=min_pano_width)

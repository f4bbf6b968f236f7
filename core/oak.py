"""Luxonis OAK devices through depthai 3 (the optional `[oak]` extra): the import, the device
search and the factory calibration, shared by the `oak:` source (edge/source_oak.py) and
`calib camera --from-oak` (calib/camera.py).

The attached devices are listed first (`getAllAvailableDevices`, about half a second): a bare
`dai.Device()` searches for seconds and then raises, no way to tell a user nothing is plugged in.
"""
from __future__ import annotations

import os

from proteus_edge.core.errors import UserError

DEFAULT_SIZE = (640, 480)      # the colour camera's output: 4:3, the sensors' full field of view
NOT_FOUND_HINT = ("check the cable and `lsusb | grep 03e7`; without root it needs "
                  "deploy/99-proteus-edge.rules, in a container /dev/bus/usb")


def first_line(exc: BaseException) -> str:
    """An exception as one line: depthai's messages run over several."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def import_depthai(what: str):
    """The depthai module; `what` (a flag or a source) names who needs it in the error."""
    # depthai logs warnings of its own to stderr on import and on every search; the callers
    # report what matters in one line. A DEPTHAI_LEVEL set by the user wins.
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        import depthai as dai  # noqa: PLC0415 - optional extra
    except ImportError:
        raise UserError(f"{what} needs depthai, which is not installed: "
                        "pip install proteus-edge[oak]") from None
    if not dai.__version__.startswith("3."):
        raise UserError(f"{what} needs depthai 3, found {dai.__version__}: "
                        "pip install 'proteus-edge[oak]' (depthai>=3,<4)")
    return dai


def find_device(dai, wanted: str, what: str):
    """The attached device not yet opened by anyone: `wanted` (device id or name), or the first.
    A UserError, prefixed with `what`, says what is attached instead."""
    available = list(dai.Device.getAllAvailableDevices())
    if wanted:
        matches = [d for d in available if wanted in (d.getDeviceId(), d.name)]
        if matches:
            return matches[0]
    elif available:
        return available[0]
    if available:
        ids = ", ".join(d.getDeviceId() for d in available)
        raise UserError(f"{what}: no OAK {wanted} attached (attached: {ids})")
    busy = [d.getDeviceId() for d in dai.Device.getAllConnectedDevices()
            if not wanted or wanted in (d.getDeviceId(), d.name)]
    if busy:
        raise UserError(f"{what}: OAK {', '.join(busy)} is in use by another program")
    raise UserError(f"{what}: no OAK {wanted or 'device'} found ({NOT_FOUND_HINT})")


def read_calibration(wanted: str, what: str = "--from-oak"):
    """(the device's factory calibration, a dai.CalibrationHandler; its device id)."""
    dai = import_depthai(what)
    info = find_device(dai, wanted, what)
    try:
        device = dai.Device(info)
    except Exception as exc:
        raise UserError(f"{what}: cannot open OAK {info.getDeviceId()} ({first_line(exc)})") \
            from None
    try:
        return device.readCalibration(), device.getDeviceId()
    finally:
        device.close()

"""The `oak:` source against the real depthai 3 (the `[oak]` extra, installed by `make venv`).

No OAK is attached here, so: every depthai attribute the source names must exist in the real
module, and every call it makes on the device's objects must match one of the real overloads
(read from the pybind signatures); with nothing attached `oak:` refuses in one line, quickly.
The frame loop runs on a stand-in for the device alone (its pipeline and its lifetime) that
feeds real `dai.ImgFrame`s through a real `dai.MessageQueue`; unplugging it is a camera gap
the real Runtime rides out.
"""
from __future__ import annotations

import ast
import importlib.util
import inspect
import re
import subprocess
import sys
import textwrap
import threading
import time
from datetime import timedelta

import numpy as np
import pytest

from edge_testkit import build_bundle, pano_image, truth_xy
from proteus_edge.core import oak
from proteus_edge.core.bundle import load_bundle
from proteus_edge.core.errors import UserError
from proteus_edge.edge import source_oak
from proteus_edge.edge.sources import CameraLost, open_source

if importlib.util.find_spec("depthai") is None:
    pytest.skip("depthai is not installed (pip install -e '.[oak]', as make venv does)",
                allow_module_level=True)
dai = oak.import_depthai("the tests")


# ------------------------------------------------------------ the real module's signatures
class Instance:
    """An argument that is an instance of `cls` (a depthai object only a device can make)."""

    def __init__(self, cls):
        self.cls = cls


def _split(text: str) -> list[str]:
    """Top-level comma split of a parameter list (brackets and <...> reprs nest)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(<":
            depth += 1
        elif ch in "])>":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    return parts + ([cur.strip()] if cur.strip() else [])


def overloads(func, name: str) -> list[tuple[list[tuple[str, str, bool]], str]]:
    """[(params [(name, type, has_default)], return type)] from a pybind docstring."""
    found = []
    for line in (func.__doc__ or "").splitlines():
        m = re.match(rf"^(?:\d+\. )?{re.escape(name)}\((.*)\) -> (.+)$", line.strip())
        if not m or m.group(1) == "*args, **kwargs":
            continue
        params = []
        for p in _split(m.group(1)):
            head, _, default = p.partition(" = ")
            pname, _, ptype = head.partition(": ")
            params.append((pname, ptype, bool(default)))
        found.append((params, m.group(2)))
    assert found, f"no signature for {name} in its docstring"
    return found


def _resolve(dotted: str):
    obj = dai
    for part in dotted.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def fits(value, typ: str) -> bool:
    typ = typ.strip()
    if typ.startswith("Optional[") and typ.endswith("]"):
        return value is None or fits(value, typ[9:-1])
    if typ.startswith("tuple[") and typ.endswith("]"):
        inner = _split(typ[6:-1])
        return isinstance(value, tuple) and len(value) == len(inner) and \
            all(fits(v, t) for v, t in zip(value, inner))
    simple = {"int": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
              "bool": lambda v: isinstance(v, bool), "str": lambda v: isinstance(v, str),
              "object": lambda v: True,
              "datetime.timedelta": lambda v: isinstance(v, timedelta)}
    if typ in simple:
        return simple[typ](value)
    assert typ.startswith("depthai."), f"no check for the type {typ!r}"
    cls = _resolve(typ)
    if isinstance(value, Instance):
        return issubclass(value.cls, cls)
    return isinstance(value, cls)


def binds(params, args, kwargs, method: bool) -> bool:
    params = params[1:] if method else params
    if params and params[-1][0] == "**kwargs":
        params = params[:-1]
    star = any(p[0] == "*args" for p in params)
    params = [p for p in params if p[0] != "*args"]
    if len(args) > len(params) and not star:
        return False
    bound = dict(zip([p[0] for p in params], args))
    for key, value in kwargs.items():
        if key in bound or key not in {p[0] for p in params}:
            return False
        bound[key] = value
    for pname, ptype, has_default in params:
        if pname not in bound:
            if not has_default:
                return False
        elif not fits(bound[pname], ptype):
            return False
    return True


def check_call(owner, name: str, *args, returns: str | None = None, **kwargs) -> None:
    """`owner.name(*args, **kwargs)` matches a real overload (returning `returns`)."""
    func = getattr(owner, name)            # AttributeError: the API does not have it
    matching = [ret for params, ret in overloads(func, name)
                if binds(params, args, kwargs, bool(params) and params[0][0] == "self")]
    assert matching, f"{owner.__name__}.{name}{args, kwargs} matches no overload:\n{func.__doc__}"
    if returns is not None:
        assert returns in matching, f"{owner.__name__}.{name} returns {matching}, not {returns}"


# The code that talks to the device, and what each depthai call there is made on.
DEVICE_SIDE = [(source_oak.OakSource, ("_connect", "_release", "_frames", "reopen")),
               (oak, ("find_device", "read_calibration")),
               (importlib.import_module("proteus_edge.calib.camera"), ("camera_from_oak",))]
OWNERS = {
    "Device": [(dai.Device, "__init__")], "Pipeline": [(dai.Pipeline, "__init__")],
    "getAllAvailableDevices": [(dai.Device,)], "getAllConnectedDevices": [(dai.Device,)],
    "getDeviceId": [(dai.DeviceInfo,), (dai.Device,)],
    "setMaxReconnectionAttempts": [(dai.Device,)],
    "readCalibration": [(dai.Device,)], "close": [(dai.Device,)],
    "create": [(dai.Pipeline,)], "start": [(dai.Pipeline,)], "stop": [(dai.Pipeline,)],
    "isRunning": [(dai.Pipeline,)],
    "build": [(dai.node.Camera,)], "requestOutput": [(dai.node.Camera,)],
    "createOutputQueue": [(dai.Node.Output,)], "get": [(dai.MessageQueue,)],
    "getCvFrame": [(dai.ImgFrame,)], "getTimestamp": [(dai.ImgFrame,)],
    "getSequenceNum": [(dai.ImgFrame,)],
    "hasCameraCalibration": [(dai.CalibrationHandler,)],
    "getCameraIntrinsics": [(dai.CalibrationHandler,)],
    "getDistortionModel": [(dai.CalibrationHandler,)],
    "getDistortionCoefficients": [(dai.CalibrationHandler,)],
}
RETURNS = {"create": "depthai.Node", "build": "depthai.node.Camera",
           "requestOutput": "depthai.Node.Output", "createOutputQueue": "depthai.MessageQueue",
           "readCalibration": "depthai.CalibrationHandler", "isRunning": "bool",
           "getAllAvailableDevices": "list[depthai.DeviceInfo]"}
NOT_DEPTHAI = {"monotonic_ns", "array", "any", "pad", "failed", "_release", "_connect", "join"}


class _Self:
    """`self` of the source as _connect sees it: the default output, an open device."""

    dai = dai
    size, fps, device_id = source_oak.DEFAULT_SIZE, source_oak.DEFAULT_FPS, "14442C10D13EABCE00"
    device = Instance(dai.Device)


# what the arguments in the device-side code evaluate to (names the code binds itself)
NAMES = {"dai": dai, "self": _Self(), "info": dai.DeviceInfo("14442C10D13EABCE00"),
         "POLL": source_oak.POLL, "offset": dai.CameraExposureOffset.MIDDLE,
         "board_socket": dai.CameraBoardSocket.CAM_A, "width": 640, "height": 480}


def device_side_calls():
    """(method, args, kwargs) of every call and method reference in the device-side code,
    its arguments evaluated as the code passes them."""
    calls = []
    for owner, names in DEVICE_SIDE:
        for name in names:
            tree = ast.parse(textwrap.dedent(inspect.getsource(getattr(owner, name))))
            called = set()
            for node in ast.walk(tree):
                if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                    called.add(id(node.func))
                    if node.func.attr in NOT_DEPTHAI:
                        continue
                    args = tuple(eval(ast.unparse(a), dict(NAMES)) for a in node.args)
                    kwargs = {k.arg: eval(ast.unparse(k.value), dict(NAMES))
                              for k in node.keywords}
                    calls.append((node.func.attr, args, kwargs))
            for node in ast.walk(tree):         # `step = pipeline.stop`, called later
                if isinstance(node, ast.Attribute) and id(node) not in called and \
                        node.attr in OWNERS and not ast.unparse(node).startswith("dai."):
                    calls.append((node.attr, (), {}))
    return calls


CALLS = device_side_calls()


@pytest.mark.parametrize("method, args, kwargs", CALLS,
                         ids=[f"{c[0]}-{k}" for k, c in enumerate(CALLS)])
def test_each_depthai_call_the_code_makes_matches_the_real_api(method, args, kwargs):
    assert method in OWNERS, f"{method}: a call on a depthai object that no test checks"
    for owner in OWNERS[method]:
        check_call(owner[0], owner[1] if len(owner) > 1 else method, *args,
                   returns=RETURNS.get(method), **kwargs)


def test_the_code_makes_the_calls_depthai_3_asks_for():
    made = {(m, args, tuple(sorted(kw.items()))) for m, args, kw in CALLS}
    assert ("requestOutput", ((640, 480), dai.ImgFrame.Type.BGR888i, dai.ImgResizeMode.CROP,
                              15.0), ()) in made
    assert ("createOutputQueue", (), (("blocking", False), ("maxSize", 1))) in made
    assert ("build", (dai.CameraBoardSocket.CAM_A,), ()) in made
    assert ("setMaxReconnectionAttempts", (0,), ()) in made
    assert {"start", "stop", "close", "isRunning"} <= {m for m, _, _ in CALLS}


def test_the_checker_refuses_calls_the_api_does_not_take():
    """The signature check can fail: v2's calls and wrong arguments do not pass."""
    with pytest.raises(AttributeError):
        check_call(dai.Device, "getOutputQueue", "rgb", maxSize=1, blocking=False)
    with pytest.raises(AttributeError):
        getattr(dai.node, "XLinkOut")
    size, fps = source_oak.DEFAULT_SIZE, source_oak.DEFAULT_FPS
    for args, kwargs in [((size, "BGR", dai.ImgResizeMode.CROP, fps), {}),
                         (((640.5, 480), dai.ImgFrame.Type.BGR888i), {}),
                         ((size,), {"fps": fps, "colour": True})]:
        with pytest.raises(AssertionError, match="matches no overload"):
            check_call(dai.node.Camera, "requestOutput", *args, **kwargs)
    with pytest.raises(AssertionError, match="matches no overload"):
        check_call(dai.Node.Output, "createOutputQueue", maxSize=1, blocking=False, depth=2)


def _attribute_chains(tree) -> set[str]:
    """'X.Y' of every `dai.X.Y` / `self.dai.X.Y` in the code."""
    chains = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            m = re.fullmatch(r"(?:self\.)?dai\.([\w.]+)", ast.unparse(node))
            if m:
                chains.add(m.group(1))
    return chains


def test_every_depthai_name_the_code_uses_exists():
    chains = set()
    for owner, names in DEVICE_SIDE:
        for name in names:
            chains |= _attribute_chains(ast.parse(textwrap.dedent(
                inspect.getsource(getattr(owner, name)))))
    assert {"Device.getAllAvailableDevices", "node.Camera", "ImgResizeMode.CROP"} <= chains
    for chain in chains:
        obj = dai
        for part in chain.split("."):
            obj = getattr(obj, part)         # AttributeError: not in depthai 3


def test_the_device_clock_the_source_reads_is_the_host_monotonic_clock():
    """ImgFrame.getTimestamp is 'related to dai::Clock::now()': that is time.monotonic."""
    before = time.monotonic_ns()
    now = source_oak._ns(dai.Clock.now())
    after = time.monotonic_ns()
    assert before // 1000 * 1000 <= now <= after


# ------------------------------------------------------------------------- no device attached
@pytest.fixture
def no_oak_attached():
    if dai.Device.getAllConnectedDevices():
        pytest.skip("an OAK is attached to this machine")


def test_oak_with_nothing_attached_refuses_in_one_line(no_oak_attached):
    for spec in ("oak:", "oak:14442C10D13EABCE00?width=320&height=240"):
        t0 = time.monotonic()
        with pytest.raises(UserError) as err:
            open_source(spec)
        # a search that waited for a device would take 10 s or more (dai.Device()'s default)
        assert time.monotonic() - t0 < 8.0
        text = str(err.value)
        assert "\n" not in text and text.startswith(f"--source {spec}: no OAK ")
        assert "lsusb | grep 03e7" in text and "99-proteus-edge.rules" in text


def test_the_cli_prints_that_refusal_alone(tmp_path, no_oak_attached):
    """depthai's own warnings (a container without USB, ...) are kept off the terminal."""
    out = subprocess.run([sys.executable, "-m", "proteus_edge", "calib", "camera", "--from-oak",
                          "--out", str(tmp_path / "calib.yaml")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--from-oak: no OAK device found" in lines[0], out.stderr
    assert not (tmp_path / "calib.yaml").exists()


@pytest.mark.parametrize("spec, message", [
    ("oak:?width=640", "give width and height together"),
    ("oak:?width=641&height=480", "even numbers of pixels"),
    ("oak:?width=a&height=480", "even numbers of pixels"),
    ("oak:?fps=0", "fps must be a number in (0, 60]"),
    ("oak:?fps=fast", "fps must be a number"),
    ("oak:?exposure=3", "unknown option 'exposure'"),
])
def test_bad_options_are_refused_before_any_search(spec, message):
    with pytest.raises(UserError, match=re.escape(message)):
        open_source(spec)


def test_options_parse():
    assert source_oak.parse_spec("oak:") == ("", (640, 480), 15.0)
    assert source_oak.parse_spec("oak") == ("", (640, 480), 15.0)
    assert source_oak.parse_spec("oak:1844301011B546F500?width=1280&height=720&fps=30") == \
        ("1844301011B546F500", (1280, 720), 30.0)
    assert source_oak.parse_spec("oak:10.0.0.7") == ("10.0.0.7", (640, 480), 15.0)
    # the bundle's calibrated size is the default; the spec's own size wins over it
    assert source_oak.parse_spec("oak:", (1280, 800)) == ("", (1280, 800), 15.0)
    assert source_oak.parse_spec("oak:?width=320&height=240", (1280, 800))[1] == (320, 240)


# ------------------------------------------------------------------ a stand-in for the device
class FakeOak:
    """An OAK on a cable, as the source sees it once opened: its running pipeline delivers a
    real BGR ImgFrame every 1/fps s into the real output queue, stamped on the device clock
    (dai.Clock) `latency_s` before it is sent. Unplugged, the pipeline stops and its queue is
    closed, as depthai does with a device lost for good; plugged again, it can be opened."""

    def __init__(self, size=(320, 240), fps=20.0, latency_s=0.03, wrong_size_every=0):
        self.size, self.period, self.latency_s = size, 1.0 / fps, latency_s
        self.wrong_size_every = wrong_size_every
        self.plugged = True
        self.opens = self.stops = self.closes = 0
        self.sent: list[tuple[int, int]] = []          # (sequence number, timestamp ns)
        self.queue = None
        self._running = False

    # what the source's _connect does with a device: open it, build and start the pipeline
    def connect(self, source, info) -> None:
        if not self.plugged:
            raise RuntimeError("Failed to connect to device: X_LINK_DEVICE_NOT_FOUND")
        assert info.getDeviceId() == "14442C10D13EABCE00"
        assert (source.size, source.fps) == (self.size, 1.0 / self.period)
        self.opens += 1
        self.queue = dai.MessageQueue("rgb", 1, False)    # as createOutputQueue(1, False)
        source.device = source.pipeline = self
        source.queue = self.queue
        self._running = True
        threading.Thread(target=self._stream, args=(self.queue,), daemon=True).start()

    def _stream(self, queue) -> None:
        seq = 0
        while self._running and self.plugged:
            time.sleep(self.period)
            frame = dai.ImgFrame()
            w, h = self.size
            if self.wrong_size_every and seq % self.wrong_size_every == self.wrong_size_every - 1:
                w, h = w // 2, h // 2
            image = np.full((h, w, 3), seq % 251, np.uint8)
            image[: h // 2, : w // 2] = (10, 120, 240)
            frame.setCvFrame(image, dai.ImgFrame.Type.BGR888i)
            stamp = timedelta(microseconds=time.monotonic_ns() // 1000 - int(self.latency_s * 1e6))
            frame.setTimestamp(stamp)
            frame.setSequenceNum(seq)
            self.sent.append((seq, source_oak._ns(stamp)))
            try:
                queue.send(frame)
            except Exception:
                return
            seq += 1

    def unplug(self) -> None:
        self.plugged = False
        self._running = False
        self.queue.close()

    # the pipeline's and the device's side, as the source calls them
    def isRunning(self) -> bool:
        return self._running

    def stop(self) -> None:
        self.stops += 1
        self._running = False

    def close(self) -> None:
        self.closes += 1


@pytest.fixture
def fake_oak(monkeypatch):
    device = FakeOak()

    def find(dai_module, wanted, what):
        assert dai_module is dai
        if not device.plugged:
            raise UserError(f"{what}: no OAK {wanted or 'device'} found")
        return dai.DeviceInfo("14442C10D13EABCE00")

    monkeypatch.setattr(source_oak, "find_device", find)
    monkeypatch.setattr(source_oak.OakSource, "_connect",
                        lambda self, info: device.connect(self, info))
    return device


def test_without_a_size_the_source_asks_for_the_calibrated_one(fake_oak):
    # what `run` passes from the bundle's calib.yaml: a camera calibrated at 320x240 is opened
    # at 320x240, not at the 640x480 default that every frame would then be refused for
    source = open_source("oak:?fps=20", camera_size=(320, 240))
    assert source.size == (320, 240)
    frame = next(iter(source.frames()))
    source.close()
    assert frame.image.shape == (240, 320, 3)


def test_frames_come_on_the_host_clock_and_close_releases_the_device(fake_oak):
    fake_oak.wrong_size_every = 5
    source = open_source("oak:?width=320&height=240&fps=20")
    frames = []
    for frame in source.frames():
        frames.append(frame)
        if len(frames) == 8:
            break
    source.close()
    assert fake_oak.opens == 1 and fake_oak.stops == 1 and fake_oak.closes == 1
    assert source.queue is None and source.pipeline is None
    sent = dict(fake_oak.sent)
    for frame in frames:
        seq = int(frame.source_id.rsplit("#", 1)[1])
        assert frame.kind == "perspective" and frame.image.shape == (240, 320, 3)
        assert frame.image[0, 0].tolist() == [10, 120, 240]                # BGR as sent
        assert frame.t_ns == sent[seq] and frame.t_ns < time.monotonic_ns()    # capture time
        assert seq % 5 != 4                                    # the wrong-sized ones skipped
    assert source.stats.decode_failures >= 1
    assert "not the 320x240 requested" in source.stats.notes[0]


def test_an_unplugged_oak_is_lost_and_reopened_by_its_id(fake_oak):
    source = open_source("oak:?width=320&height=240&fps=20")
    frames = source.frames()
    next(frames)
    fake_oak.unplug()
    with pytest.raises(CameraLost, match="OAK 14442C10D13EABCE00 disconnected"):
        for _ in frames:
            pass
    with pytest.raises(CameraLost, match="no OAK 14442C10D13EABCE00 found"):
        source.reopen()                           # still away: the runtime tries again later
    assert fake_oak.stops >= 1 and fake_oak.closes >= 1       # the lost one was released
    fake_oak.plugged = True
    source.reopen()
    assert next(source.frames()).image.shape == (240, 320, 3) and fake_oak.opens == 2
    source.close()


def test_a_pipeline_that_stops_is_lost_too(fake_oak):
    source = open_source("oak:?width=320&height=240&fps=20")
    next(source.frames())
    fake_oak._running = False                     # stopped, its queue left open
    with pytest.raises(CameraLost, match="the pipeline stopped"):
        for _ in source.frames():
            pass
    source.close()


def test_the_runtime_rides_out_an_oak_unplugged_mid_run(fake_oak, tmp_path):
    from proteus_edge.edge.localizer import Localizer
    from proteus_edge.edge.runtime import Runtime

    n = 4
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(n)],
                          [truth_xy(i) for i in range(n)], ["L2"] * n)   # calib.yaml: 320x240
    source = open_source("oak:?width=320&height=240&fps=20")
    runtime = Runtime(Localizer(load_bundle(bundle, contract=True)), source, rate=5.0,
                      reopen_backoff=(0.2, 0.4))
    thread = threading.Thread(target=runtime.run)
    thread.start()
    time.sleep(1.5)
    before = runtime.stats.processed
    fake_oak.unplug()
    time.sleep(1.5)
    fake_oak.plugged = True
    time.sleep(2.0)
    runtime.stop_event.set()
    thread.join(10)
    assert not thread.is_alive()
    report = runtime.report()
    camera = report["camera"]
    assert before > 0 and runtime.stats.processed > before       # it localized again after
    assert camera["faults"] == 1 and camera["reopens"] == 1 and camera["fault"] is None
    assert camera["reopen_attempts"] >= 2                       # tried while it was away
    assert runtime.stats.frame_errors == 0 and fake_oak.opens == 2
    assert fake_oak.closes >= 2                                  # the lost one, then at the end

"""The localizer as a program: `run(RunConfig(...))` opens the bundle, the source and the outputs
(MCAP log, serial feed, MAVLink), runs the loop (edge/runtime.py) under SIGINT/SIGTERM and
systemd's notify socket, and returns the run report. `proteus-edge run` and `proteus-edge
service` are both this call.

    from proteus_edge.edge.app import RunConfig, run
    report = run(RunConfig(bundle="bundle", source="replay.mcap", speed="max"))
"""
from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from proteus_edge import __version__
from proteus_edge.core import topics
from proteus_edge.core.bundle import load_bundle, trust_source
from proteus_edge.core.errors import UserError
from proteus_edge.core.report import ProgressBar, write_json
from proteus_edge.edge.localizer import Localizer, LocalizerConfig
from proteus_edge.edge.mcap_log import McapLog
from proteus_edge.edge.runtime import Runtime
from proteus_edge.edge.sdnotify import Notifier
from proteus_edge.edge.serial_out import SerialFeed
from proteus_edge.edge.sources import min_pano_width_for_crop, open_source, parse_speed


@dataclass
class RunConfig:
    """Everything `proteus-edge run` takes; the field names are its options'."""
    bundle: str | Path                   # bundle directory from `proteus-edge export`
    source: str                          # replay.mcap, pano folder, v4l2:/dev/videoN, video, oak:
    key: str | Path | None = None        # trust this public key instead of the trust store
    trust_dir: str | Path | None = None  # the trust store (None: /etc/proteus-edge/trusted)
    allow_unsigned: bool = False         # accept an unsigned bundle (the report records it)
    log: str | Path | None = None        # the run log (MCAP)
    serial: str | None = None            # pyserial URL: /dev/ttyUSB0@115200, loop://, a pty path
    mavlink: str | None = None           # pymavlink URL: udpout:127.0.0.1:14550, /dev/ttyACM0,57600
    rate: float = 5.0                    # localization rate, Hz
    speed: str | float = 1.0             # replay speed: 1 real time, N times faster, or "max"
    threads: int = 1                     # ONNX Runtime intra-op threads
    yaw: float | None = None             # panorama mount yaw, degrees (None: the bundle's)
    single_view: bool = False            # retrieve panoramas with the boresight crop only
    max_frames: int | None = None        # stop after this many processed frames
    thumbnails: float = 0.0              # JPEG thumbnails into the log at this rate, Hz
    json: str | Path | None = None       # write the run report here

    def check(self) -> None:
        if not self.rate > 0:
            raise UserError("--rate must be positive (Hz)")
        if self.threads < 1:
            raise UserError("--threads must be at least 1")
        if not os.path.isdir(self.bundle):
            raise UserError(f"bundle {self.bundle} does not exist")


def run(config: RunConfig, log_writer=None) -> dict:
    """Localize every frame of `config.source` until it ends, `max_frames`, or SIGINT/SIGTERM
    (handled when called from the main thread); returns the report (also written to
    `config.json`). `log_writer` replaces `config.log` (the service's rotating log) and is
    closed at the end, after a failed start too, like the log this opens. A run the runtime
    ends with an error (a recording it refuses, frame after frame failing) still writes its
    report, with `error`, and then raises that UserError."""
    source = runtime = failed = None
    try:
        config.check()
        speed = parse_speed(config.speed)
        bundle = load_bundle(config.bundle, trust_source(config.trust_dir, config.key),
                             config.allow_unsigned, contract=True)
        localizer = Localizer(bundle, threads=config.threads, pano_yaw_deg=config.yaw,
                              config=LocalizerConfig(single_view=config.single_view))
        crop = bundle.crop
        camera = localizer.camera
        source = open_source(config.source, speed=speed,
                             min_pano_width=min_pano_width_for_crop(crop.width, crop.hfov_deg),
                             camera_size=None if camera is None else (camera.width, camera.height))
        if log_writer is None and config.log:
            log_writer = McapLog(config.log, thumbnails=config.thumbnails > 0)
        if log_writer is not None:    # the log says which release ran and how it was trusted
            log_writer.set_scene(bundle.decks, localizer.scene_plans())
            log_writer.json(topics.DIAGNOSTICS, time.time_ns(),
                            {"bundle_id": bundle.id, "trust": bundle.trust})
        runtime = Runtime(localizer, source, log_writer, rate=config.rate, speed=speed,
                          max_frames=config.max_frames, thumbnail_hz=config.thumbnails,
                          bundle_id=bundle.id)
        runtime.serial = _serial(config.serial, bundle, runtime)
        runtime.mavlink = _mavlink(config.mavlink, bundle)
        runtime.notifier = Notifier()     # a no-op unless systemd set NOTIFY_SOCKET
        with _stopped_by_signals(runtime.stop_event):
            runtime.notifier.ready(f"bundle {bundle.id} loaded, source {config.source}")
            with ProgressBar("localizing", total=source.expected_frames(), status=True) as bar:
                runtime.on_frame = lambda est: bar.update(
                    completed=source.stats.frames,
                    status=f"{est.status} {est.deck} ({est.x:.1f}, {est.y:.1f})")
                try:
                    runtime.run()
                except UserError as exc:
                    failed = exc
            runtime.notifier.stopping()
    finally:   # also after a failed start; the log last, it records the serial link closing
        outputs = [source] + ([runtime.serial, runtime.mavlink] if runtime else []) + [log_writer]
        for output in outputs:
            if output is not None:
                output.close()
    report = {**runtime.report(), "trust": bundle.trust}
    if failed is not None:
        report["error"] = str(failed)
    write_json(config.json, report)
    if failed is not None:
        raise failed
    return report


def _serial(url: str | None, bundle, runtime: Runtime):
    if not url:
        return None
    return SerialFeed(url, software_version=__version__, bundle_version=bundle.id,
                      on_link_change=runtime.link_changed)


def _mavlink(url: str | None, bundle):
    if not url:
        return None
    try:   # pymavlink is an optional extra
        from proteus_edge.firmware_bridge.mavlink import MavlinkOutput
    except ImportError as exc:
        raise UserError(f"--mavlink needs pymavlink: pip install proteus-edge[mavlink] "
                        f"({exc})") from None
    return MavlinkOutput(url, deck_y_offsets={d.index: d.y_offset for d in bundle.decks.decks})


class _stopped_by_signals:
    """SIGINT and SIGTERM set `stop` for the duration (the loop ends, outputs are closed), and
    SIGXFSZ is ignored (a file-size limit then fails the log's write, which turns the log off,
    instead of killing the localizer); the previous handlers come back after. Signals reach
    only the main thread's handlers, so elsewhere this does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, stop: threading.Event):
        self.stop, self.old = stop, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = {s: signal.signal(s, lambda *_: self.stop.set()) for s in self.SIGNALS}
            self.old[signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        return self

    def __exit__(self, *exc) -> bool:
        for sig, handler in self.old.items():
            signal.signal(sig, handler)
        return False


def summary(report: dict) -> str:
    """The one line `proteus-edge run` prints at the end."""
    acc = " ".join(f"{d}: mean {a['mean_m']:.2f} m p90 {a['p90_m']:.2f} m"
                   for d, a in report["accuracy"].items())
    ok = report["accuracy_by_status"].get("ok")
    if ok:
        acc += f"; sent as ok: mean {ok['mean_m']:.2f} m max {ok['max_m']:.2f} m"
    faults = report["camera"]["faults"]
    return (f"processed {report['processed']} frames in {report['wall_s']:.1f} s "
            f"(dropped {report['dropped_stale']} stale, "
            f"{report['source_stats']['decode_failures']} undecodable, {report['failed']} "
            f"failed, {report['frame_errors']} errors)"
            + (f"; camera lost {faults}x, {report['camera']['reopens']} reopened" if faults
               else "")
            + (f"; log off: {report['log_error']}" if report.get("log_error") else "")
            + f"; status {report['status']}; e2e p50 {report['e2e_p50_ms'] or 0:.1f} ms "
            f"p99 {report['e2e_p99_ms'] or 0:.1f} ms" + (f"; {acc}" if acc else ""))

"""The 5 Hz loop: capture thread (latest frame wins) -> localizer -> MCAP log, serial, MAVLink.

- A capture thread pulls frames from the source (decode, pacing) and keeps only the newest one;
  a frame replaced before the loop took it is dropped and counted. At `--speed max` the capture
  thread hands over every frame instead (lockstep, nothing dropped): as fast as possible.
- The loop takes at most `rate` frames per second of the source's time (`rate * speed` per
  wall-clock second for a replay at ×speed) on the monotonic clock.
- Per-stage latency (decode, queue wait, crop, stage1, retrieval, stage2, output) and end-to-end
  latency (from the frame leaving the decoder to its pose being queued on every output).
- `stop_event` ends the loop (edge/app.py sets it on SIGINT/SIGTERM); the source is closed.
- The loop never waits longer than SLICE_S, whatever the rate: the systemd watchdog is pinged,
  commands are served and the heartbeat state is kept at every pass.
- Faults are ridden out: a live camera that is lost (edge/sources.py `CameraLost`, or any
  error from it) is reopened by the capture thread with backoff while the loop sends lost poses
  at the rate and the heartbeat says `error`; a frame that raises is counted and dropped (only
  MAX_CONSECUTIVE_FAILURES in a row end the run); a log that cannot be written turns itself off
  (edge/mcap_log.py). Commands out of range are answered REJECTED. A recording that ends ends
  the run.

edge/app.py opens the bundle, the source and the outputs from a RunConfig and runs this loop.
"""
from __future__ import annotations

import logging
import math
import resource
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from proteus_edge.core import topics
from proteus_edge.core.errors import UserError
from proteus_edge.firmware_bridge import protocol

log = logging.getLogger("proteus_edge.edge.runtime")


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None

GAP_S = 1.0                    # no frame for this long: a camera gap (counted, logged)
SLICE_S = 0.2                  # the longest the loop waits in one go
REOPEN_FIRST_S, REOPEN_MAX_S = 0.5, 10.0   # a lost camera's reopen backoff, doubling
MAX_CONSECUTIVE_FAILURES = 25  # frames in a row that raise before the run ends (5 s at 5 Hz)
MIN_RATE_HZ, MAX_RATE_HZ = 0.5, 30.0       # SET_RATE accepts these (and 0, pause)
DIAGNOSTICS_PERIOD_S = 1.0
STAGES = ("decode", "crop", "stage1", "retrieval", "stage2", "decide", "output", "e2e", "wait",
          "capture_to_output")


@dataclass
class RunStats:
    processed: int = 0
    dropped_stale: int = 0          # frames replaced by a newer one before the loop took them
    failed: int = 0                 # frames the localizer refused (UserError: logged, skipped)
    frame_errors: int = 0           # frames whose processing raised anything else (dropped)
    gaps: int = 0
    gap_s: float = 0.0              # time without frames in those gaps
    camera_faults: int = 0          # a live camera lost (vanished, stopped, silent)
    reopen_attempts: int = 0
    reopens: int = 0                # attempts that opened the device again
    outage_poses: int = 0           # lost poses sent while no frame came
    commands_rejected: int = 0
    status: dict = field(default_factory=lambda: {"ok": 0, "coarse": 0, "lost": 0})
    latencies: dict = field(default_factory=lambda: {s: [] for s in STAGES})
    errors: dict = field(default_factory=dict)   # deck -> list of metres (ground truth known)
    status_errors: dict = field(default_factory=dict)   # status -> list of metres, likewise
    deck_correct: int = 0
    deck_known: int = 0


class _Capture(threading.Thread):
    """Pulls frames from the source; keeps the newest (or hands each over in lockstep). A live
    source that fails is reopened here, with backoff, until it delivers again or the run stops;
    `fault` says why while it is away."""

    def __init__(self, source, lockstep: bool, stats: RunStats,
                 backoff: tuple[float, float] = (REOPEN_FIRST_S, REOPEN_MAX_S)):
        super().__init__(name="capture", daemon=True)
        self.source = source
        self.lockstep = lockstep
        self.stats = stats
        self.backoff = backoff
        self.cond = threading.Condition()
        self.slot = None             # (frame, t_ready): perf_counter when it was decoded
        self.ended = False
        self.error: BaseException | None = None
        self.fault: str | None = None    # the live camera is lost: why (None: delivering)
        self.recovered = False           # set with the first frame after a fault
        self._delay = backoff[0]
        self._stopped = threading.Event()
        self.stop = False

    def halt(self) -> None:
        self.stop = True
        self._stopped.set()
        with self.cond:
            self.cond.notify_all()

    def run(self) -> None:
        try:
            while not self.stop:
                try:
                    for frame in self.source.frames():
                        self._hand_over(frame)
                        if self.stop:
                            break
                    break                    # a recording's end, or the source was closed
                except Exception as exc:
                    if not self.source.live or self.stop:
                        raise                # a recording's error ends the run with its message
                    self._lost(exc)
                    self._reopen()
        except BaseException as exc:
            self.error = exc
        finally:
            with self.cond:
                self.ended = True
                self.cond.notify_all()

    def _hand_over(self, frame) -> None:
        with self.cond:
            if self.lockstep:
                while self.slot is not None and not self.stop:
                    self.cond.wait(0.1)
            elif self.slot is not None:
                self.stats.dropped_stale += 1     # latest frame wins
            self.slot = (frame, time.perf_counter())
            if self.fault is not None:
                log.warning("camera %s is back", self.source.spec)
                self.fault, self.recovered = None, True
            self._delay = self.backoff[0]
            self.cond.notify_all()

    def _lost(self, exc: Exception) -> None:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        self.fault = f"camera lost: {reason}"
        self.stats.camera_faults += 1
        log.warning("camera %s lost (%s); reopening it", self.source.spec, reason)

    def _reopen(self) -> None:
        """Reopen the source, waiting the backoff before each try (doubling up to its cap,
        reset by the next frame that arrives)."""
        while not self.stop:
            if self._stopped.wait(self._delay):
                return
            self._delay = min(self._delay * 2, self.backoff[1])
            self.stats.reopen_attempts += 1
            try:
                self.source.reopen()
            except Exception as exc:
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                log.warning("camera %s: reopen failed (%s); next try in %.1f s",
                            self.source.spec, reason, self._delay)
                continue
            self.stats.reopens += 1
            if self.stop:
                self.source.close()
            return

    def take(self, timeout: float):
        """The newest frame, waiting up to `timeout`; None on timeout or end of source."""
        with self.cond:
            end = time.monotonic() + timeout
            while self.slot is None and not self.ended:
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)
            item, self.slot = self.slot, None
            self.cond.notify_all()
            return item


class Runtime:
    def __init__(self, localizer, source, log_writer=None, serial=None, mavlink=None,
                 rate: float = 5.0, speed: float | None = 1.0, max_frames: int | None = None,
                 thumbnail_hz: float = 0.0, bundle_id: str = "",
                 reopen_backoff: tuple[float, float] = (REOPEN_FIRST_S, REOPEN_MAX_S)):
        self.localizer = localizer
        self.source = source
        self.log = log_writer
        self.serial = serial
        self.mavlink = mavlink
        self.rate = rate
        self.speed = speed
        self.max_frames = max_frames
        self.thumbnail_hz = thumbnail_hz
        self.bundle_id = bundle_id
        self.reopen_backoff = reopen_backoff
        self.stats = RunStats()
        self.stop_event = threading.Event()
        self.wall_s = 0.0
        self.paused = False
        self.on_frame = None          # callback(estimate) after each processed frame (progress)
        self.notifier = None          # edge.sdnotify.Notifier: systemd watchdog pinged per loop
        self.capture: _Capture | None = None
        self._last_status: str | None = None   # the last frame's status (heartbeat state)
        self._in_gap = False
        self._next_allowed = 0.0      # perf_counter: the loop takes no frame before this
        self._slot = 0.0              # perf_counter: when the last frame's slot began
        self._last_thumb = -math.inf

    # ------------------------------------------------------------------ outputs
    def link_changed(self, event: dict) -> None:
        if self.log is not None:
            self.log.json(topics.SERIAL_LINK, time.time_ns(), event)

    def _send(self, t_ns: int, x: float, y: float, deck: int | None, confidence: float,
              status: str, latency_ms: float) -> None:
        """One pose to the serial feed (unless paused) and MAVLink; x, y NaN: unknown."""
        t_us = max(0, t_ns // 1000)
        if self.serial is not None and not self.paused:
            self.serial.send_pose(t_us, x, y, deck, None, confidence, status, latency_ms)
        if self.mavlink is not None:
            try:
                self.mavlink.send(protocol.Pose(
                    t_us=t_us, x=x, y=y, deck=deck, heading_deg=None, confidence=confidence,
                    status=status, latency_ms=latency_ms))
            except OSError as exc:     # a UDP peer gone, a serial autopilot unplugged
                log.warning("MAVLink send failed: %s", exc)

    def _emit(self, frame, est, latency: dict) -> None:
        t_ns = frame.t_ns
        known = math.isfinite(est.x) and math.isfinite(est.y)   # a non-finite frame is lost
        if self.log is not None:
            if known:
                self.log.pose(t_ns, est.x, est.y, None)
            self.log.estimate_marker(t_ns, est.x, est.y, est.status)
            self.log.json(topics.EST_DECK, t_ns, {"deck": est.deck, "deck_index": est.deck_index,
                                                  "switched": est.deck_switched})
            status = {"status": est.status, "confidence": round(est.confidence, 4),
                      "x": est.x if known else None, "y": est.y if known else None,
                      "deck": est.deck, "frame_seq": frame.seq,
                      "reference_id": est.reference_id,
                      "similarity": round(est.similarity, 4)
                      if math.isfinite(est.similarity) else None,
                      "coarse_x": _finite(est.coarse_x), "coarse_y": _finite(est.coarse_y),
                      "azimuth_deg": est.azimuth_deg,
                      "latency_ms": {k: round(v, 3) for k, v in latency.items()}}
            truth = frame.ground_truth
            if truth is not None:
                if known:
                    status["error_m"] = math.hypot(est.x - truth.x, est.y - truth.y)
                status["truth_deck"] = truth.deck
                self.log.ground_truth(t_ns, truth)
            self.log.json(topics.EST_STATUS, t_ns, status)
        self._last_status = est.status
        self._send(t_ns, est.x, est.y, est.deck_index, est.confidence, est.status,
                   latency.get("localize", 0.0))

    def _emit_lost(self, reason: str) -> None:
        """A lost pose while no frame comes (a live camera away): the controller keeps its
        rate of poses and knows why from the log and the heartbeat."""
        t_ns = time.monotonic_ns()           # the live cameras' clock
        self.stats.outage_poses += 1
        if self.log is not None:
            self.log.json(topics.EST_STATUS, t_ns, {"status": "lost", "confidence": 0.0,
                                                    "reason": reason})
            self.log.estimate_marker(t_ns, math.nan, math.nan, "lost")
        self._send(t_ns, math.nan, math.nan, None, 0.0, "lost", 0.0)

    def _state(self) -> protocol.State:
        """The heartbeat's state: error while the camera is lost, then paused, degraded (no
        frame for a while), and otherwise what the last frame said."""
        if self.capture is not None and self.capture.fault is not None:
            return protocol.State.ERROR
        if self.paused:
            return protocol.State.PAUSED
        if self._in_gap:
            return protocol.State.DEGRADED
        if self._last_status is None:
            return protocol.State.STARTING
        return protocol.State.LOST if self._last_status == "lost" else protocol.State.TRACKING

    def _log_error(self) -> str | None:
        return getattr(self.log, "error", None) if self.log is not None else None

    def _diagnostics(self, now_ns: int) -> None:
        if self.log is None:
            return
        s = self.stats
        diag = {"processed": s.processed, "dropped_stale": s.dropped_stale,
                "failed": s.failed, "frame_errors": s.frame_errors, "gaps": s.gaps,
                "camera": self._camera(), "commands_rejected": s.commands_rejected,
                "source": self.source.stats.to_dict(), "status": dict(s.status)}
        if self.serial is not None:
            diag["serial"] = self.serial.snapshot()
        self.log.json(topics.DIAGNOSTICS, now_ns, diag)

    def _camera(self) -> dict:
        s = self.stats
        return {"gaps": s.gaps, "gap_s": round(s.gap_s, 3), "faults": s.camera_faults,
                "reopen_attempts": s.reopen_attempts, "reopens": s.reopens,
                "outage_poses": s.outage_poses,
                "fault": self.capture.fault if self.capture is not None else None}

    # ------------------------------------------------------------------ commands
    def _handle_commands(self) -> None:
        if self.serial is None:
            return
        for cmd in self.serial.poll_commands():
            try:
                result = self._command(cmd)
            except Exception as exc:    # a command never ends the run
                log.warning("command %s failed: %s", type(cmd).__name__, exc)
                result = protocol.AckResult.REJECTED
            if result == protocol.AckResult.REJECTED:
                self.stats.commands_rejected += 1
            try:
                self.serial.send(protocol.Ack.for_command(cmd, result))
            except ValueError:
                pass

    def _command(self, cmd) -> protocol.AckResult:
        R = protocol.AckResult
        if isinstance(cmd, protocol.ResetHistory):
            self.localizer.reset()
        elif isinstance(cmd, protocol.DeckHint):
            decks = {d.index for d in self.localizer.decks.decks}
            if cmd.deck is not None and cmd.deck not in decks:
                log.warning("DECK_HINT %d rejected: the bundle's decks are %s", cmd.deck,
                            sorted(decks))
                return R.REJECTED
            self.localizer.deck_hint(cmd.deck)
        elif isinstance(cmd, protocol.SetRate):
            hz = float(cmd.hz)
            if hz == 0:      # pause the pose output; localization, heartbeats, watchdog go on
                self.paused = True
                return R.OK
            why = self._rate_refused(hz)
            if why:
                log.warning("SET_RATE %g Hz rejected: %s", hz, why)
                return R.REJECTED
            self.paused = False
            self.rate = hz
            # the next frame is due by the new period, not the old one
            period = 1.0 / (hz * (self.speed or 1.0))
            self._next_allowed = min(self._next_allowed, self._slot + period)
        else:
            return R.UNSUPPORTED
        return R.OK

    def _rate_refused(self, hz: float) -> str | None:
        if not MIN_RATE_HZ <= hz <= MAX_RATE_HZ:
            return f"outside {MIN_RATE_HZ:g}-{MAX_RATE_HZ:g} Hz (0 pauses)"
        most = self.serial.max_pose_rate_hz()
        if hz > most:
            return f"the link at {self.serial.baud} baud carries at most {most:.1f} Hz of poses"
        return None

    # ------------------------------------------------------------------ the loop
    def _service(self, now: float, last_diag: float) -> float:
        """What every pass does, frame or not: watchdog, log chunks, diagnostics, commands,
        the heartbeat state. Returns when diagnostics were last written."""
        if self.notifier is not None:
            self.notifier.watchdog()
        if self.log is not None:
            self.log.tick()
        if now - last_diag >= DIAGNOSTICS_PERIOD_S:
            last_diag = now
            self._diagnostics(time.time_ns())
        self._handle_commands()
        if self.serial is not None:
            self.serial.state = self._state()
        return last_diag

    def run(self) -> RunStats:
        lockstep = self.speed is None
        capture = self.capture = _Capture(self.source, lockstep, self.stats, self.reopen_backoff)
        capture.start()
        # One clock for the loop: perf_counter (CLOCK_MONOTONIC, never steps).
        clock = time.perf_counter
        start = clock()
        self._next_allowed = self._slot = start
        last_frame = start
        last_diag = start
        next_lost = start
        self._last_thumb = -math.inf
        skipped_stale = False
        failures, last_failure = 0, ""
        try:
            while not self.stop_event.is_set():
                if self.max_frames is not None and self.stats.processed >= self.max_frames:
                    break
                now = clock()
                last_diag = self._service(now, last_diag)
                if not lockstep and now < self._next_allowed:
                    self.stop_event.wait(min(self._next_allowed - now, SLICE_S))
                    continue
                tick = now                       # when the loop became ready for a frame
                item = capture.take(timeout=SLICE_S)
                now = clock()
                if item is None:
                    if capture.ended:
                        break
                    if not self._in_gap and now - last_frame > GAP_S:
                        self._in_gap = True
                        self.stats.gaps += 1
                        log.warning("camera gap: no frame for %.1f s", now - last_frame)
                    # a live camera away: lost poses at the rate, as if frames came
                    if self.source.live and (self._in_gap or capture.fault) and \
                            now >= next_lost:
                        next_lost = now + 1.0 / self.rate
                        self._emit_lost(capture.fault or
                                        f"no frame for {now - last_frame:.1f} s")
                    continue
                if self._in_gap:
                    self._in_gap = False
                    self.stats.gap_s += now - last_frame
                if capture.recovered:            # the camera was away: start a new track
                    capture.recovered = False
                    self.localizer.reset()
                last_frame = now
                frame, t_ready = item
                period = 1.0 / (self.rate * (self.speed or 1.0))
                if not lockstep and not skipped_stale and not capture.ended and \
                        t_ready < tick - period / 2:
                    # Decoded long before the loop was ready: with a camera faster than the
                    # loop a fresh frame is moments away, so take that one instead (once).
                    self.stats.dropped_stale += 1
                    skipped_stale = True
                    continue
                skipped_stale = False
                # The next slot starts one period after this one: this one began when the
                # frame arrived (a camera at the rate: the next is taken as it arrives), or
                # when it was due (a faster camera: exactly `rate` frames a second).
                self._slot = max(t_ready, self._next_allowed)
                self._next_allowed = self._slot + period
                next_lost = now + period
                try:
                    self._process(frame, t_ready, now)
                except UserError as exc:         # the localizer refused this frame
                    self.stats.failed += 1
                    failures, last_failure = failures + 1, str(exc)
                    self._warn_failure(frame, last_failure)
                except Exception as exc:         # anything else: counted, the frame dropped
                    self.stats.frame_errors += 1
                    first = str(exc).splitlines()[0] if str(exc) else ""
                    failures, last_failure = failures + 1, f"{type(exc).__name__}: {first}"
                    self._warn_failure(frame, last_failure)
                else:
                    failures = 0
                if failures >= MAX_CONSECUTIVE_FAILURES:
                    raise UserError(f"{failures} frames in a row failed, the last with "
                                    f"{last_failure}")
        finally:
            capture.halt()
            self.source.close()
            capture.join(timeout=2.0)
            self.wall_s = clock() - start
            self._diagnostics(time.time_ns())
        if capture.error is not None and not isinstance(capture.error, KeyboardInterrupt):
            if isinstance(capture.error, UserError):
                raise capture.error
            raise UserError(f"source {self.source.spec} failed: {capture.error}") from None
        return self.stats

    def _process(self, frame, t_ready: float, now: float) -> None:
        t_take = time.perf_counter()
        est = self.localizer.localize(frame)
        t_loc = time.perf_counter()
        latency = dict(est.latency_ms)
        self._emit(frame, est, latency)
        if self.thumbnail_hz > 0 and self.log is not None and \
                now - self._last_thumb >= 1.0 / self.thumbnail_hz:
            self._last_thumb = now
            self._thumbnail(frame)
        t_out = time.perf_counter()
        self._account(frame, est, latency, t_take - t_ready, t_out - t_loc, t_out - t_take)
        if self.on_frame is not None:
            self.on_frame(est)

    def _warn_failure(self, frame, reason: str) -> None:
        n = self.stats.failed + self.stats.frame_errors
        if n <= 10 or n % 100 == 0:       # counted always, told the first times and then rarely
            log.warning("frame %d dropped (%d so far): %s", frame.seq, n, reason)

    def _thumbnail(self, frame) -> None:
        img = frame.image
        scale = 320.0 / max(img.shape[1], 1)
        small = cv2.resize(img, (320, max(1, int(img.shape[0] * scale))),
                           interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 70])
        if ok:
            self.log.thumbnail(frame.t_ns, buf.tobytes())

    def _account(self, frame, est, latency, wait_s, output_s, process_s) -> None:
        """e2e: the frame's own work, decode -> pose queued on every output. `wait` (decoded
        frame waiting for the loop's next tick) is the scheduler's phase, reported apart;
        capture_to_output = e2e + wait."""
        s = self.stats
        s.processed += 1
        s.status[est.status] = s.status.get(est.status, 0) + 1
        lat = s.latencies
        lat["decode"].append(frame.decode_ms)
        for k in ("crop", "stage1", "retrieval", "decide"):
            lat[k].append(latency[k])
        if est.stage2_ran:              # stage 2 runs only with a full history
            lat["stage2"].append(latency["stage2"])
        lat["output"].append(output_s * 1e3)
        e2e = frame.decode_ms + process_s * 1e3
        lat["e2e"].append(e2e)
        lat["wait"].append(wait_s * 1e3)
        lat["capture_to_output"].append(e2e + wait_s * 1e3)
        truth = frame.ground_truth
        if truth is not None:
            deck = truth.deck or "?"
            err = math.hypot(est.x - truth.x, est.y - truth.y)
            if math.isfinite(err):       # a frame lost on non-finite output has no position
                s.errors.setdefault(deck, []).append(err)
                s.status_errors.setdefault(est.status, []).append(err)
            if truth.deck is not None:
                s.deck_known += 1
                s.deck_correct += int(truth.deck == est.deck)

    # ------------------------------------------------------------------ report
    def report(self) -> dict:
        s = self.stats

        def pct(values, q):
            return float(np.percentile(values, q)) if values else None

        stages = {k: {"p50_ms": pct(v, 50), "p99_ms": pct(v, 99), "mean_ms":
                      float(np.mean(v)) if v else None} for k, v in s.latencies.items()}
        accuracy = {deck: {"frames": len(v), "mean_m": float(np.mean(v)),
                           "p90_m": float(np.percentile(v, 90))}
                    for deck, v in sorted(s.errors.items())}
        # how far off a frame sent as "ok" (or coarse, lost) can be
        by_status = {st: {"frames": len(v), "mean_m": float(np.mean(v)),
                          "p90_m": float(np.percentile(v, 90)), "max_m": float(np.max(v))}
                     for st, v in sorted(s.status_errors.items())}
        report = {
            "bundle": str(self.localizer.bundle.path), "bundle_id": self.bundle_id,
            "source": self.source.spec, "rate_hz": self.rate,
            "threads": self.localizer.threads,
            "speed": "max" if self.speed is None else self.speed,
            "processed": s.processed, "dropped_stale": s.dropped_stale, "failed": s.failed,
            "frame_errors": s.frame_errors, "camera_gaps": s.gaps, "camera": self._camera(),
            "commands_rejected": s.commands_rejected,
            "source_stats": self.source.stats.to_dict(),
            "status": s.status, "wall_s": self.wall_s,
            "throughput_fps": s.processed / self.wall_s if self.wall_s > 0 else None,
            "e2e_p50_ms": stages["e2e"]["p50_ms"], "e2e_p99_ms": stages["e2e"]["p99_ms"],
            "stages": stages, "accuracy": accuracy, "accuracy_by_status": by_status,
            "deck_accuracy": s.deck_correct / s.deck_known if s.deck_known else None,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        }
        if self.serial is not None:
            report["serial"] = self.serial.snapshot()
        if self.log is not None:
            report["log"] = str(self.log.path)
            report["log_messages"] = self.log.messages
            report["log_error"] = self._log_error()    # set: the log turned itself off
        return report

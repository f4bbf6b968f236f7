"""The 5 Hz loop: capture thread (latest frame wins) -> localizer -> MCAP log, serial, MAVLink.

- A capture thread pulls frames from the source (decode, pacing) and keeps only the newest one;
  a frame replaced before the loop took it is dropped and counted. At `--speed max` the capture
  thread hands over every frame instead (lockstep, nothing dropped): as fast as possible.
- The loop takes at most `rate` frames per second of the source's time (`rate * speed` per
  wall-clock second for a replay at ×speed) on the monotonic clock.
- Per-stage latency (decode, queue wait, crop, stage1, retrieval, stage2, output) and end-to-end
  latency (from the frame leaving the decoder to its pose being queued on every output).
- `stop_event` ends the loop (edge/app.py sets it on SIGINT/SIGTERM); the source is closed.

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

GAP_S = 1.0                    # no frame for this long: a camera gap (counted, logged)
DIAGNOSTICS_PERIOD_S = 1.0
STAGES = ("decode", "crop", "stage1", "retrieval", "stage2", "decide", "output", "e2e", "wait",
          "capture_to_output")


@dataclass
class RunStats:
    processed: int = 0
    dropped_stale: int = 0          # frames replaced by a newer one before the loop took them
    failed: int = 0                 # frames the localizer could not process (logged, skipped)
    gaps: int = 0
    status: dict = field(default_factory=lambda: {"ok": 0, "coarse": 0, "lost": 0})
    latencies: dict = field(default_factory=lambda: {s: [] for s in STAGES})
    errors: dict = field(default_factory=dict)   # deck -> list of metres (ground truth known)
    status_errors: dict = field(default_factory=dict)   # status -> list of metres, likewise
    deck_correct: int = 0
    deck_known: int = 0


class _Capture(threading.Thread):
    """Pulls frames from the source; keeps the newest (or hands each over in lockstep)."""

    def __init__(self, source, lockstep: bool, stats: RunStats):
        super().__init__(name="capture", daemon=True)
        self.source = source
        self.lockstep = lockstep
        self.stats = stats
        self.cond = threading.Condition()
        self.slot = None             # (frame, t_ready): perf_counter when it was decoded
        self.ended = False
        self.error: BaseException | None = None
        self.stop = False

    def run(self) -> None:
        try:
            it = iter(self.source)
            while not self.stop:
                try:
                    frame = next(it)
                except StopIteration:
                    break
                with self.cond:
                    if self.lockstep:
                        while self.slot is not None and not self.stop:
                            self.cond.wait(0.1)
                    elif self.slot is not None:
                        self.stats.dropped_stale += 1     # latest frame wins
                    self.slot = (frame, time.perf_counter())
                    self.cond.notify_all()
        except BaseException as exc:  # a source error ends the run with its message
            self.error = exc
        finally:
            with self.cond:
                self.ended = True
                self.cond.notify_all()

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
                 thumbnail_hz: float = 0.0, bundle_id: str = ""):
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
        self.stats = RunStats()
        self.stop_event = threading.Event()
        self.wall_s = 0.0
        self.paused = False
        self.on_frame = None          # callback(estimate) after each processed frame (progress)
        self.notifier = None          # edge.sdnotify.Notifier: systemd watchdog pinged per loop

    # ------------------------------------------------------------------ outputs
    def link_changed(self, event: dict) -> None:
        if self.log is not None:
            self.log.json(topics.SERIAL_LINK, time.time_ns(), event)

    def _emit(self, frame, est, latency: dict) -> None:
        t_ns = frame.t_ns
        lost = est.status == "lost"
        if self.log is not None:
            self.log.pose(t_ns, est.x, est.y, None)
            self.log.json(topics.EST_DECK, t_ns, {"deck": est.deck, "deck_index": est.deck_index,
                                                  "switched": est.deck_switched})
            status = {"status": est.status, "confidence": round(est.confidence, 4),
                      "x": est.x, "y": est.y, "deck": est.deck, "frame_seq": frame.seq,
                      "reference_id": est.reference_id, "similarity": round(est.similarity, 4),
                      "coarse_x": est.coarse_x, "coarse_y": est.coarse_y,
                      "azimuth_deg": est.azimuth_deg,
                      "latency_ms": {k: round(v, 3) for k, v in latency.items()}}
            truth = frame.ground_truth
            if truth is not None:
                status["error_m"] = math.hypot(est.x - truth.x, est.y - truth.y)
                status["truth_deck"] = truth.deck
                self.log.ground_truth(t_ns, truth)
            self.log.json(topics.EST_STATUS, t_ns, status)
        t_us = max(0, t_ns // 1000)
        if self.serial is not None and not self.paused:
            self.serial.send_pose(t_us, est.x, est.y, est.deck_index, None, est.confidence,
                                  est.status, latency.get("localize", 0.0))
            self.serial.state = protocol.State.LOST if lost else protocol.State.TRACKING
        if self.mavlink is not None:
            try:
                self.mavlink.send(protocol.Pose(
                    t_us=t_us, x=est.x, y=est.y, deck=est.deck_index, heading_deg=None,
                    confidence=est.confidence, status=est.status,
                    latency_ms=latency.get("localize", 0)))
            except OSError as exc:     # a UDP peer gone, a serial autopilot unplugged
                log.warning("MAVLink send failed: %s", exc)

    def _diagnostics(self, now_ns: int) -> None:
        if self.log is None:
            return
        diag = {"processed": self.stats.processed, "dropped_stale": self.stats.dropped_stale,
                "failed": self.stats.failed, "gaps": self.stats.gaps,
                "source": self.source.stats.to_dict(), "status": dict(self.stats.status)}
        if self.serial is not None:
            diag["serial"] = self.serial.snapshot()
        self.log.json(topics.DIAGNOSTICS, now_ns, diag)

    def _handle_commands(self) -> None:
        if self.serial is None:
            return
        for cmd in self.serial.poll_commands():
            result = protocol.AckResult.OK
            if isinstance(cmd, protocol.ResetHistory):
                self.localizer.reset()
            elif isinstance(cmd, protocol.DeckHint):
                deck = getattr(cmd, "deck", None)
                self.localizer.deck_hint(deck)
            elif isinstance(cmd, protocol.SetRate):
                # 0 Hz pauses the pose output (heartbeats go on); localization keeps running
                self.paused = cmd.hz == 0
                if cmd.hz > 0:
                    self.rate = float(cmd.hz)
                self.serial.state = (protocol.State.PAUSED if self.paused
                                     else protocol.State.TRACKING)
            else:
                result = protocol.AckResult.UNSUPPORTED
            try:
                self.serial.send(protocol.Ack.for_command(cmd, result))
            except ValueError:
                pass

    # ------------------------------------------------------------------ the loop
    def run(self) -> RunStats:
        lockstep = self.speed is None
        capture = _Capture(self.source, lockstep, self.stats)
        capture.start()
        # One clock for the loop: perf_counter (CLOCK_MONOTONIC, never steps).
        clock = time.perf_counter
        start = clock()
        next_allowed = start
        last_frame = start
        last_diag = start
        last_thumb = -math.inf
        in_gap = False
        skipped_stale = False
        try:
            while not self.stop_event.is_set():
                if self.max_frames is not None and self.stats.processed >= self.max_frames:
                    break
                now = clock()
                if not lockstep and now < next_allowed:
                    self.stop_event.wait(next_allowed - now)
                    continue
                tick = now                       # when the loop became ready for a frame
                item = capture.take(timeout=0.2)
                now = clock()
                if self.notifier is not None:   # the loop is alive (at least every 0.2 s)
                    self.notifier.watchdog()
                if self.log is not None:
                    self.log.tick()
                if now - last_diag >= DIAGNOSTICS_PERIOD_S:
                    last_diag = now
                    self._diagnostics(time.time_ns())
                self._handle_commands()
                if item is None:
                    if capture.ended:
                        break
                    if not in_gap and now - last_frame > GAP_S:
                        in_gap = True
                        self.stats.gaps += 1
                        log.warning("camera gap: no frame for %.1f s", now - last_frame)
                        if self.serial is not None:   # the heartbeat tells the controller
                            self.serial.state = protocol.State.DEGRADED
                    continue
                in_gap = False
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
                # Schedule from the frame's arrival, so the next frame is taken as it arrives.
                next_allowed = t_ready + period
                t_take = time.perf_counter()
                try:
                    est = self.localizer.localize(frame)
                except UserError as exc:
                    self.stats.failed += 1
                    log.warning("frame %d skipped: %s", frame.seq, exc)
                    continue
                t_loc = time.perf_counter()
                latency = dict(est.latency_ms)
                self._emit(frame, est, latency)
                if self.thumbnail_hz > 0 and self.log is not None and \
                        now - last_thumb >= 1.0 / self.thumbnail_hz:
                    last_thumb = now
                    self._thumbnail(frame)
                t_out = time.perf_counter()
                self._account(frame, est, latency, t_take - t_ready, t_out - t_loc,
                              t_out - t_take)
                if self.on_frame is not None:
                    self.on_frame(est)
        finally:
            capture.stop = True
            self.source.close()
            with capture.cond:
                capture.cond.notify_all()
            capture.join(timeout=2.0)
            self.wall_s = clock() - start
            self._diagnostics(time.time_ns())
        if capture.error is not None and not isinstance(capture.error, KeyboardInterrupt):
            if isinstance(capture.error, UserError):
                raise capture.error
            raise UserError(f"source {self.source.spec} failed: {capture.error}") from None
        return self.stats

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
            "camera_gaps": s.gaps, "source_stats": self.source.stats.to_dict(),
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
        return report

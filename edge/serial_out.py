"""The serial feed: firmware_bridge protocol frames to a robot controller or a headset.

    /dev/ttyUSB0@115200   a USB serial adapter at 115200 baud (default baud 115200)
    loop://               pyserial's loopback (tests, demos)
    /dev/pts/N, a symlink a pseudo-terminal

The localization loop only ever appends to a bounded queue (`send_*` never blocks); a writer
thread owns the port. When the queue is full the oldest frame is dropped and counted (a newer
pose is worth more than an old one). A write that times out or fails closes the port, and the
thread reopens it in the background every `reopen_s` while localization goes on; every change of
link state is reported through `on_link_change`. A heartbeat goes out at 1 Hz whatever the
localizer state. Inbound commands (reset history, deck hint, set rate) are decoded and handed to
the runtime through `poll_commands()`: at most `command_rate` a second (a storm beyond it is
dropped and counted, unanswered), in a bounded queue whose overflow is counted too.
"""
from __future__ import annotations

import collections
import logging
import threading
import time

import serial

from proteus_edge.firmware_bridge import protocol
from proteus_edge.firmware_bridge.link import parse_serial_url

log = logging.getLogger("proteus_edge.edge.serial_out")

LINE_SHARE = 0.75      # of the line's bytes, what poses and heartbeats may take


class SerialFeed:
    def __init__(self, url: str, queue_frames: int = 32, heartbeat_s: float = 1.0,
                 reopen_s: float = 0.5, write_timeout_s: float = 0.2,
                 software_version: str = "", bundle_version: str = "", on_link_change=None,
                 command_rate: int = 20):
        self.url = url
        self.port_name, self.baud = parse_serial_url(url)
        self.protocol = protocol
        self.encoder = self.protocol.Encoder()
        self.heartbeat_s = heartbeat_s
        self.reopen_s = reopen_s
        self.write_timeout_s = write_timeout_s
        self.software_version = software_version
        self.bundle_version = bundle_version
        self.on_link_change = on_link_change
        self.state = self.protocol.State.STARTING     # the heartbeat's state, set by the runtime
        self._queue: collections.deque[bytes] = collections.deque()
        self._queue_frames = queue_frames
        self._cond = threading.Condition()
        self._commands: collections.deque = collections.deque(maxlen=64)
        self.command_rate = command_rate
        self._command_times: collections.deque = collections.deque()
        self._decoder = self.protocol.StreamDecoder()
        self._port = None
        self._stop = False
        self._started = time.monotonic()
        self.link = "closed"
        self._ever_open = False
        self.stats = {"frames_queued": 0, "frames_sent": 0, "bytes_sent": 0,
                      "frames_dropped": 0, "heartbeats": 0, "reconnects": 0,
                      "write_errors": 0, "commands": 0, "commands_rate_limited": 0,
                      "commands_dropped": 0}
        self._thread = threading.Thread(target=self._run, name="serial-feed", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ the loop's side
    def send_frame(self, frame: bytes) -> None:
        """Queue one encoded frame. Never blocks; a full queue drops its oldest frame."""
        with self._cond:
            if len(self._queue) >= self._queue_frames:
                self._queue.popleft()
                self.stats["frames_dropped"] += 1
            self._queue.append(frame)
            self.stats["frames_queued"] += 1
            self._cond.notify()

    def send(self, message) -> None:
        with self._cond:
            frame = self.encoder.encode(message)
        self.send_frame(frame)

    def send_pose(self, t_us: int, x: float | None, y: float | None, deck: int | None,
                  heading_deg: float | None, confidence: float, status: str,
                  latency_ms: float) -> None:
        p = self.protocol
        if x is None or y is None:
            # POS_UNKNOWN is only valid with status lost (protocol rule)
            pose = p.Pose(t_us=t_us, x=0.0, y=0.0, deck=deck, heading_deg=heading_deg,
                          confidence=0.0, status=p.Status.LOST, latency_ms=latency_ms)
        else:
            pose = p.Pose(t_us=t_us, x=x, y=y, deck=deck, heading_deg=heading_deg,
                          confidence=confidence, status=status, latency_ms=latency_ms)
        self.send(pose)

    def max_pose_rate_hz(self) -> float:
        """The highest POSE rate the line carries beside the heartbeat, with a quarter of it
        kept for ACKs and noise (8N1: 10 bits a byte): 20.4 Hz at 9600 baud, as PROTOCOL.md
        advises."""
        p = self.protocol
        pose = len(p.encode(p.Pose(t_us=0, x=0.0, y=0.0, deck=0), 0))
        heartbeat = len(p.encode(p.Heartbeat(0, p.State.TRACKING, "", ""), 0))
        return max(0.0, LINE_SHARE * self.baud / 10.0 - heartbeat / self.heartbeat_s) / pose

    def poll_commands(self) -> list:
        out = []
        while self._commands:
            out.append(self._commands.popleft())
        return out

    def snapshot(self) -> dict:
        with self._cond:
            return {"link": self.link, "port": self.port_name, "queued": len(self._queue),
                    **self.stats}

    def close(self, flush_s: float = 1.0) -> None:
        """Send what is queued (up to `flush_s`), then close the port and stop the thread."""
        deadline = time.monotonic() + flush_s
        with self._cond:
            while self._queue and self.link == "open" and time.monotonic() < deadline:
                self._cond.wait(0.05)
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=flush_s + 2.0)
        self._close_port("closed")

    # ------------------------------------------------------------ the writer thread
    def _set_link(self, state: str, reason: str = "") -> None:
        if state == self.link:
            return
        self.link = state
        log.info("serial %s: %s %s", self.port_name, state, reason)
        if self.on_link_change is not None:
            try:
                self.on_link_change({"state": state, "port": self.port_name, "reason": reason})
            except Exception:   # a logging failure must not take the link down
                log.exception("link-state callback failed")

    def _open(self) -> bool:
        try:
            if "://" in self.port_name:
                port = serial.serial_for_url(self.port_name, baudrate=self.baud, timeout=0,
                                             write_timeout=self.write_timeout_s)
            else:
                port = serial.Serial(self.port_name, baudrate=self.baud, timeout=0,
                                     write_timeout=self.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._set_link("disconnected", str(exc).splitlines()[0] if str(exc) else "open failed")
            return False
        self._port = port
        if self._ever_open:
            self.stats["reconnects"] += 1
        self._ever_open = True
        self._set_link("open")
        return True

    def _close_port(self, state: str, reason: str = "") -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
        self._set_link(state, reason)

    def _write(self, frame: bytes) -> bool:
        try:
            written = self._port.write(frame)
            if written is not None and written != len(frame):
                raise serial.SerialTimeoutException(f"short write {written}/{len(frame)}")
        except serial.SerialTimeoutException:
            # The far end is not reading (flow control, full buffer): drop, stay open; COBS lets
            # the receiver resynchronize on the next delimiter after a partial frame.
            self.stats["write_errors"] += 1
            self.stats["frames_dropped"] += 1
            return False
        except (serial.SerialException, OSError) as exc:
            self.stats["write_errors"] += 1
            self.stats["frames_dropped"] += 1
            self._close_port("disconnected", str(exc).splitlines()[0] if str(exc) else "error")
            return False
        self.stats["bytes_sent"] += len(frame)
        return True

    def _read_commands(self) -> None:
        try:
            waiting = self._port.in_waiting
            data = self._port.read(waiting) if waiting else b""
        except (serial.SerialException, OSError, TypeError) as exc:
            self._close_port("disconnected", str(exc).splitlines()[0] if str(exc) else "error")
            return
        if not data:
            return
        now = time.monotonic()
        times = self._command_times
        for msg in self._decoder.feed(data):
            if int(msg.TYPE) in self.protocol.COMMAND_TYPES:
                self.stats["commands"] += 1
                while times and now - times[0] >= 1.0:
                    times.popleft()
                if len(times) >= self.command_rate:
                    self.stats["commands_rate_limited"] += 1
                    continue
                times.append(now)
                if len(self._commands) == self._commands.maxlen:
                    self.stats["commands_dropped"] += 1     # the oldest goes
                self._commands.append(msg)

    def _heartbeat(self) -> bytes:
        p = self.protocol
        hb = p.Heartbeat(uptime_s=int(time.monotonic() - self._started), state=self.state,
                         software_version=self.software_version[:16],
                         bundle_version=self.bundle_version[:16])
        with self._cond:
            return self.encoder.encode(hb)

    def _run(self) -> None:
        next_heartbeat = time.monotonic()
        next_open = 0.0
        while True:
            with self._cond:
                if self._stop and (not self._queue or self._port is None):
                    return
                now = time.monotonic()
                if not self._queue and not self._stop:
                    self._cond.wait(max(0.0, min(next_heartbeat - now, 0.05)))
                frame = self._queue.popleft() if self._queue else None
            now = time.monotonic()
            if self._port is None:
                if now >= next_open:
                    next_open = now + self.reopen_s
                    self._open()
                if self._port is None:
                    if frame is not None:
                        self.stats["frames_dropped"] += 1   # nowhere to send it
                    if now >= next_heartbeat:
                        next_heartbeat = now + self.heartbeat_s   # missed while unplugged
                    time.sleep(0.01 if frame is not None else 0.0)
                    continue
            if frame is not None and self._write(frame):
                self.stats["frames_sent"] += 1
            if self._port is not None and now >= next_heartbeat:
                next_heartbeat = now + self.heartbeat_s
                if self._write(self._heartbeat()):
                    self.stats["heartbeats"] += 1
            if self._port is not None:
                self._read_commands()

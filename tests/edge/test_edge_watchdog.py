"""The systemd watchdog path: `proteus-edge run` under a NOTIFY_SOCKET the test reads says
READY once the bundle is loaded, pings WATCHDOG from its loop, and STOPPING at the end; no
command from the controller can stall the loop past the watchdog."""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from edge_testkit import PtyReader, build_bundle, pano_image, truth_xy, write_recording
from proteus_edge.firmware_bridge import protocol


def test_runtime_notifies_ready_watchdog_and_stopping(tmp_path):
    n = 12
    rec = tmp_path / "rec.mcap"
    write_recording(rec, n=n, period_ns=200_000_000)            # 2.4 s at real time
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(n)],
                          [truth_xy(i) for i in range(n)], ["L2"] * n)
    sock_path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(sock_path))
    server.settimeout(0.5)
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path), WATCHDOG_USEC="1600000")
    proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "run", "--bundle", str(bundle),
                             "--source", str(rec), "--speed", "1", "--allow-unsigned"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    messages, stamps = [], []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            messages.append(server.recv(512).decode())
            stamps.append(time.monotonic())
        except socket.timeout:
            if proc.poll() is not None:
                break
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode()
    assert messages[0].startswith("READY=1\nSTATUS=bundle ")
    pings = [t for m, t in zip(messages, stamps) if m == "WATCHDOG=1"]
    assert len(pings) >= 4                         # 2.4 s of replay, a ping per 0.4 s
    assert max(b - a for a, b in zip(pings, pings[1:])) < 0.8   # within half the 1.6 s period
    assert messages[-1] == "STOPPING=1"


class _Watch:
    """The notify socket a systemd unit would give, read on a thread."""

    def __init__(self, path):
        self.server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.server.bind(str(path))
        self.server.settimeout(0.2)
        self.pings: list[float] = []
        self.messages: list[str] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        while not self.stop.is_set():
            try:
                message = self.server.recv(512).decode()
            except socket.timeout:
                continue
            self.messages.append(message)
            if message == "WATCHDOG=1":
                self.pings.append(time.monotonic())

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.server.close()


def _ack(far_end, command_type, after: float):
    """The ACK of the first command of this type sent after `after`, waiting up to 3 s."""
    end = time.monotonic() + 3
    while time.monotonic() < end:
        acks = [m for m in far_end.since(after, protocol.Ack)
                if int(m.acked_type) == int(command_type)]
        if acks:
            return acks[0].result.value
        time.sleep(0.02)
    return None


def test_commands_cannot_stall_the_loop_or_take_it_out_of_range(tmp_path):
    """SET_RATE 0.05 Hz is refused (the loop would wait 20 s in one go); an accepted slow rate
    (0.5 Hz) and a pause keep the watchdog pinged and the heartbeat going; DECK_HINT of a deck
    the bundle does not have is refused."""
    n = 60
    rec = tmp_path / "rec.mcap"
    write_recording(rec, n=n, period_ns=200_000_000)            # 12 s at real time
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(12)],
                          [truth_xy(i) for i in range(12)], ["L2"] * 12)
    watch = _Watch(tmp_path / "notify.sock")
    report = tmp_path / "report.json"
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC="1600000",
               PROTEUS_NO_PROGRESS="1")
    with PtyReader() as far_end:
        proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "run", "--bundle",
                                 str(bundle), "--source", str(rec), "--serial", far_end.path,
                                 "--json", str(report), "--allow-unsigned"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert far_end.wait_for(lambda m: isinstance(m, protocol.Pose), 60), "no pose"
            t = time.monotonic()
            far_end.send(protocol.SetRate(0.05))
            assert _ack(far_end, protocol.MsgType.SET_RATE, t) == "rejected"
            t_slow = time.monotonic()
            far_end.send(protocol.SetRate(0.5))
            assert _ack(far_end, protocol.MsgType.SET_RATE, t_slow) == "ok"
            time.sleep(3.0)
            slow_poses = far_end.since(t_slow + 0.3, protocol.Pose)
            t_pause = time.monotonic()
            far_end.send(protocol.SetRate(0))
            assert _ack(far_end, protocol.MsgType.SET_RATE, t_pause) == "ok"
            time.sleep(2.0)
            paused = far_end.since(t_pause + 0.3)
            t_deck = time.monotonic()
            far_end.send(protocol.DeckHint(99))
            assert _ack(far_end, protocol.MsgType.DECK_HINT, t_deck) == "rejected"
            t_deck = time.monotonic()
            far_end.send(protocol.DeckHint(2))
            assert _ack(far_end, protocol.MsgType.DECK_HINT, t_deck) == "ok"
            t_back = time.monotonic()
            far_end.send(protocol.SetRate(5))
            assert _ack(far_end, protocol.MsgType.SET_RATE, t_back) == "ok"
            time.sleep(1.5)
            resumed = far_end.since(t_back + 0.3, protocol.Pose)
            t_end = time.monotonic()
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
            watch.close()
    assert proc.returncode == 0, err
    assert len(slow_poses) <= 2                            # 0.5 Hz for 3 s
    assert not [m for m in paused if isinstance(m, protocol.Pose)]
    states = [m.state.value for m in paused if isinstance(m, protocol.Heartbeat)]
    assert states and set(states) == {"paused"}            # heartbeats go on while paused
    assert len(resumed) >= 4                               # 5 Hz again
    pings = [p for p in watch.pings if t_slow <= p <= t_end]
    assert pings and max(b - a for a, b in zip(pings, pings[1:])) < 0.8
    r = json.loads(report.read_text())
    assert r["commands_rejected"] == 2
    assert "SET_RATE 0.05 Hz rejected: outside 0.5-30 Hz" in err
    assert "DECK_HINT 99 rejected: the bundle's decks are [0, 1, 2, 3]" in err

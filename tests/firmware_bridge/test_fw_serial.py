"""The serial path for real: pyserial on a pseudo-terminal (and loop://), `proteus-edge listen`
against a fake edge that answers commands, the Link helper, URL parsing and bad input."""
import json
import os
import select
import subprocess
import sys
import threading
import time
import tty

import pytest

from proteus_edge.cli import main
from proteus_edge.core.errors import UserError
from proteus_edge.firmware_bridge import protocol as P
from proteus_edge.firmware_bridge.link import Link, open_serial, parse_serial_url


class FakeEdge(threading.Thread):
    """The edge's end of a pty: poses at `hz`, heartbeats every `beat_s` (1 s on the real edge;
    shorter here, as pyserial flushes what arrived before it opened the port), an Ack for each
    command."""

    def __init__(self, master: int, hz: float = 20.0, beat_s: float = 0.2,
                 reject_rates_above: float = 10.0):
        super().__init__(daemon=True)
        self.master, self.hz, self.beat_s, self.max_rate = master, hz, beat_s, reject_rates_above
        self.enc = P.Encoder(first_seq=1000)
        self.dec = P.StreamDecoder()
        self.commands, self.sent = [], bytearray()
        self.stop = threading.Event()

    def write(self, msg):
        frame = self.enc.encode(msg)
        os.write(self.master, frame)
        self.sent += frame

    def run(self):
        start, next_pose, next_beat, i = time.monotonic(), 0.0, 0.0, 0
        while not self.stop.is_set():
            now = time.monotonic() - start
            if now >= next_beat:
                self.write(P.Heartbeat(int(now), "tracking", "0.1.0", "test-bundle"))
                next_beat += self.beat_s
            if now >= next_pose:
                self.write(P.Pose(int(now * 1e6), 1.0 + i, -25.0, 1, 90.0, 0.9, "ok", 42))
                next_pose += 1.0 / self.hz
                i += 1
            r, _, _ = select.select([self.master], [], [], 0.005)
            if r:
                for cmd in self.dec.feed(os.read(self.master, 1024)):
                    self.commands.append(cmd)
                    ok = not (isinstance(cmd, P.SetRate) and cmd.hz > self.max_rate)
                    self.write(P.Ack.for_command(cmd, "ok" if ok else "rejected"))


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)       # no echo, no CR/LF translation before pyserial takes the port
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_parse_serial_url():
    """The listener's --serial/--baud and the edge's --serial (edge/serial_out.py) alike."""
    assert parse_serial_url("/dev/ttyUSB0@9600") == ("/dev/ttyUSB0", 9600)
    assert parse_serial_url(" /dev/ttyUSB0@115200 ") == ("/dev/ttyUSB0", 115200)
    assert parse_serial_url("/dev/pts/3") == ("/dev/pts/3", 115200)
    assert parse_serial_url("loop://") == ("loop://", 115200)
    assert parse_serial_url("loop://", 57600) == ("loop://", 57600)
    assert parse_serial_url("/dev/ttyACM0@9600", 57600) == ("/dev/ttyACM0", 9600)  # suffix wins
    assert parse_serial_url("socket://localhost:7777@19200") == ("socket://localhost:7777", 19200)
    for bad, message in (("@9600", "empty serial URL"), ("", "empty serial URL"),
                         ("/dev/ttyUSB0@fast", "not a number"), ("/dev/ttyUSB0@", "not a number"),
                         ("/dev/ttyUSB0@0", "must be positive"), ("/dev/ttyUSB0@-5", "positive")):
        with pytest.raises(UserError, match=message):
            parse_serial_url(bad)
    with pytest.raises(UserError, match="must be positive"):
        parse_serial_url("/dev/ttyUSB0", 0)
    with pytest.raises(UserError):
        open_serial("/dev/does-not-exist@9600")


def test_link_over_a_real_pty_in_torn_chunks(pty_pair):
    master, name = pty_pair
    link = Link(open_serial(name + "@9600"))
    try:
        assert link.port.baudrate == 9600
        frames = [P.encode(P.Pose(i, i * 0.5, -1.0, 2), 500 + i) for i in range(20)]
        data = b"\xff\xfe boot noise " + b"".join(frames)
        for i in range(0, len(data), 7):        # 7-byte chunks: frames torn everywhere
            os.write(master, data[i:i + 7])
        got, deadline = [], time.monotonic() + 3
        while len(got) < 20 and time.monotonic() < deadline:
            got += link.poll()
        assert [m.seq for m in got] == list(range(500, 520))
        assert got[7].x == 3.5 and link.decoder.framing_errors + link.decoder.crc_errors == 1
        seq = link.send(P.SetRate(2.0))       # and the other direction, pyserial -> pty master
        r, _, _ = select.select([master], [], [], 2)
        assert r and P.StreamDecoder().feed(os.read(master, 64)) == [P.SetRate(2.0)]
        assert seq == 0 and link.frames_sent == 1 and link.bytes_sent == P.FRAME_SIZES["set_rate"]
    finally:
        link.close()


def test_listen_over_pty_sends_commands_and_reports(pty_pair, tmp_path, capsys):
    master, name = pty_pair
    edge = FakeEdge(master)
    edge.start()
    report, record = tmp_path / "listen.json", tmp_path / "rx.bin"
    try:
        rc = main(["listen", "--serial", name + "@115200", "--jsonl", "--count", "12",
                   "--timeout", "10", "--json", str(report), "--record", str(record),
                   "--send", "rate=5", "--send", "deck-hint=L2", "--send", "reset",
                   "--send", "rate=50"])
    finally:
        edge.stop.set()
        edge.join(2)
    out, err = capsys.readouterr()
    assert rc == 0, err
    rows = [json.loads(line) for line in out.splitlines()]
    assert len(rows) >= 12 and {r["type"] for r in rows} >= {"pose", "heartbeat", "ack"}
    poses = [r for r in rows if r["type"] == "pose"]
    assert poses[0]["deck"] == 1 and poses[0]["status"] == "ok" and poses[0]["y"] == -25.0
    # the fake edge got the four commands, in order, with the listener's seq 0..3
    assert edge.commands == [P.SetRate(5.0), P.DeckHint(2), P.ResetHistory(), P.SetRate(50.0)]
    assert [c.seq for c in edge.commands] == [0, 1, 2, 3]
    rep = json.loads(report.read_text())
    assert rep["frames_received"] == len(rows) and rep["crc_errors"] == 0
    assert rep["serial"] == name and rep["baud"] == 115200 and rep["exit_code"] == 0
    assert [c["result"] for c in rep["commands"]] == ["ok", "ok", "ok", "rejected"]
    assert rep["commands_unacked"] == 0 and rep["last"]["pose"]["x"] >= 1.0
    assert "sent set_rate seq=3: acked rejected" in err
    # --record kept the bytes exactly as the edge wrote them (from when the port was opened)
    rec = record.read_bytes()
    assert len(rec) > 300 and rec in bytes(edge.sent)


def test_listen_human_output_in_a_subprocess(pty_pair, tmp_path):
    master, name = pty_pair
    edge = FakeEdge(master, hz=10)
    edge.start()
    try:
        r = subprocess.run([sys.executable, "-m", "proteus_edge", "listen", "--serial", name,
                            "--count", "8", "--timeout", "10"], capture_output=True, text=True,
                           timeout=30)
    finally:
        edge.stop.set()
        edge.join(2)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) >= 8
    assert any(" pose " in ln and "deck=L1" in ln and "hdg= 90.00" in ln for ln in lines)
    assert any(" heartbeat " in ln and "state=tracking" in ln for ln in lines)
    assert "listen: " in r.stderr and "no errors" in r.stderr


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_listen_stopped_by_a_signal_writes_its_report_even_if_sigint_was_ignored(
        pty_pair, tmp_path, sig):
    """A background job of a non-interactive shell starts with SIGINT ignored (as `make test`
    run under `&` does); listen must still stop on SIGINT/SIGTERM and write its report."""
    import signal

    master, name = pty_pair
    report = tmp_path / "listen.json"
    edge = FakeEdge(master, hz=10)
    edge.start()
    try:
        proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "listen", "--serial", name,
                                 "--jsonl", "--json", str(report)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        first = proc.stdout.readline()          # listening: one frame has arrived
        proc.send_signal(getattr(signal, sig))
        out, err = proc.communicate(timeout=20)
    finally:
        edge.stop.set()
        edge.join(2)
    assert json.loads(first)["type"] in ("pose", "heartbeat")
    r = json.loads(report.read_text())
    assert r["interrupted"] is True and r["frames_received"] >= 1 and r["crc_errors"] == 0


def test_listen_on_loop_url_hears_its_own_commands_unacked(tmp_path, capsys):
    report = tmp_path / "r.json"
    rc = main(["listen", "--serial", "loop://", "--send", "reset", "--send", "deck-hint=none",
               "--count", "2", "--timeout", "0.5", "--json", str(report)])
    out, err = capsys.readouterr()
    assert rc == 1                                         # nobody acknowledged
    assert "reset_history" in out and "deck=None" in out
    rep = json.loads(report.read_text())
    assert rep["by_type"] == {"reset_history": 1, "deck_hint": 1}
    assert rep["commands_unacked"] == 2 and rep["exit_code"] == 1
    assert "NOT acknowledged" in err


def test_listen_times_out_on_a_silent_port(pty_pair, tmp_path, capsys):
    _, name = pty_pair
    report = tmp_path / "r.json"
    t0 = time.monotonic()
    rc = main(["listen", "--serial", name, "--count", "1", "--timeout", "0.4",
               "--json", str(report)])
    assert 0.35 < time.monotonic() - t0 < 5
    assert rc == 1 and "only 0 of 1 frames arrived" in capsys.readouterr().err
    assert json.loads(report.read_text())["frames_received"] == 0


@pytest.mark.parametrize("argv,message", [
    (["--serial", "loop://", "--send", "rate=fast"], "bad --send 'rate=fast'"),
    (["--serial", "loop://", "--send", "deck-hint=L300"], "bad --send"),
    (["--serial", "loop://", "--count", "0"], "--count must be at least 1"),
    (["--serial", "/dev/no-such-port@9600"], "cannot open serial port '/dev/no-such-port'"),
])
def test_listen_bad_input_is_one_clear_line(argv, message, capsys):
    assert main(["listen", *argv, "--timeout", "0.2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and err[0].startswith("proteus-edge listen: error")

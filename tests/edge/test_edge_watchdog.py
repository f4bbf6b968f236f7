"""The systemd watchdog path: `proteus-edge run` under a NOTIFY_SOCKET the test reads says
READY once the bundle is loaded, pings WATCHDOG from its loop, and STOPPING at the end."""
import os
import socket
import subprocess
import sys
import time

from edge_testkit import build_bundle, pano_image, truth_xy, write_recording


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

"""The files installed on the device: systemd unit, udev rules, config, watchdog, retention."""
import os
import re
import shutil
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from proteus_edge.deploy.retention import RetentionPolicy, enforce
from proteus_edge.edge.sdnotify import Notifier

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_systemd_unit_verifies(tmp_path):
    unit = (DEPLOY / "proteus-edge.service").read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=always", "MemoryMax=",
                 "StartLimitBurst="):
        assert line in unit
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed here; unit checked for its keys only")
    # Point ExecStart at this checkout's command (the device path does not exist here).
    exe = Path(sys.executable).with_name("proteus-edge")
    local = re.sub(r"^ExecStart=\S+", f"ExecStart={exe}", unit, flags=re.M)
    local = re.sub(r"^(User|Group|SupplementaryGroups)=.*$", "", local, flags=re.M)
    (tmp_path / "proteus-edge.service").write_text(local)
    proc = subprocess.run([analyze, "verify", str(tmp_path / "proteus-edge.service")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_udev_rules_and_config_parse():
    rules = [l for l in (DEPLOY / "99-proteus-edge.rules").read_text().splitlines()
             if l.strip() and not l.startswith("#")]
    pair = re.compile(r'^[A-Za-z{}]+(==|\+=|=)"[^"]*"$')
    for rule in rules:
        assert all(pair.match(part.strip()) for part in rule.split(",")), rule
    assert any('ATTRS{idVendor}=="03e7"' in r and 'MODE="0666"' in r for r in rules)
    assert sum('SYMLINK+="proteus-serial"' in r for r in rules) >= 2
    config = tomllib.loads((DEPLOY / "config.toml").read_text())
    assert config["run"]["rate"] == 5 and config["logs"]["directory"].startswith("/var/log")
    policy = RetentionPolicy.from_config(config["logs"])
    assert policy.rotate_bytes == 256 << 20 and policy.min_free_bytes == 1024 << 20


def test_notifier_sends_ready_and_rate_limited_watchdog(tmp_path, monkeypatch):
    path = tmp_path / "notify.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    server.settimeout(2)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", str(10_000_000))
    n = Notifier()
    assert n.enabled and n.watchdog_interval_s == 2.5
    assert n.ready("bundle loaded")
    assert server.recv(256) == b"READY=1\nSTATUS=bundle loaded"
    assert n.watchdog() and server.recv(64) == b"WATCHDOG=1"
    assert not n.watchdog()                      # within a quarter period: not sent again
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not Notifier().enabled and not Notifier().ready()


def _log(d: Path, name: str, size: int, mtime: int) -> Path:
    p = d / name
    p.write_bytes(b"\0" * size)
    os.utime(p, (mtime, mtime))
    return p


def test_retention_removes_oldest_but_never_the_active_log(tmp_path):
    old = _log(tmp_path, "a.mcap", 400, 100)
    mid = _log(tmp_path, "b.mcap", 400, 200)
    active = _log(tmp_path, "c.mcap", 400, 50)   # oldest mtime, but being written
    keep = _log(tmp_path, "notes.txt", 10_000, 10)
    policy = RetentionPolicy(max_total_bytes=900, min_free_bytes=0)
    assert enforce(tmp_path, policy, active=active) == [old]
    assert mid.exists() and active.exists() and keep.exists()
    # Low free space removes more, still never the active file.
    removed = enforce(tmp_path, RetentionPolicy(max_total_bytes=10**9, min_free_bytes=1),
                      active=active, free_bytes=lambda d: 0)
    assert removed == [mid] and active.exists()
    assert policy.needs_rotation(256, 0) is False
    assert RetentionPolicy(rotate_bytes=100).needs_rotation(100, 0)
    assert RetentionPolicy(rotate_s=60).needs_rotation(0, 61)

"""The files installed on the device: systemd unit, udev rules, config, watchdog, retention."""
import json
import os
import platform
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import pytest

from proteus_edge.deploy.retention import RetentionPolicy, enforce
from proteus_edge.edge.sdnotify import Notifier

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "edge"))
from edge_testkit import build_bundle, pano_image, truth_xy, write_recording  # noqa: E402

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
UNIT = DEPLOY / "proteus-edge.service"
MAX_EXPOSURE = 2.0


def _systemd_analyze() -> str:
    analyze = shutil.which("systemd-analyze")
    assert analyze, "systemd-analyze is missing: `make sysdeps` installs systemd"
    return analyze


def _unit_values(key: str) -> list[str]:
    return re.findall(rf"^{key}=(.*)$", UNIT.read_text(), flags=re.M)


def test_systemd_unit_verifies(tmp_path):
    for key, value in (("Type", "notify"), ("NotifyAccess", "main"), ("Restart", "always"),
                       ("StartLimitIntervalSec", "0"), ("MemoryDenyWriteExecute", "yes"),
                       ("PrivateUsers", "yes")):
        assert _unit_values(key) == [value], key
    assert _unit_values("WatchdogSec") and _unit_values("MemoryMax")
    # verify needs ExecStart's binary: point it at this checkout's command.
    exe = Path(sys.executable).with_name("proteus-edge")
    local = re.sub(r"^ExecStart=\S+", f"ExecStart={exe}", UNIT.read_text(), flags=re.M)
    (tmp_path / UNIT.name).write_text(local)
    proc = subprocess.run([_systemd_analyze(), "verify", str(tmp_path / UNIT.name)],
                          capture_output=True, text=True)
    # verify exits 0 on unknown or misspelt keys; the warnings on stderr are what catch them.
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr


def test_systemd_unit_sandbox_exposure():
    proc = subprocess.run([_systemd_analyze(), "security", "--offline=yes", str(UNIT)],
                          capture_output=True, text=True)
    found = re.search(r"Overall exposure level for \S+: ([0-9.]+)", proc.stdout)
    assert found, f"no exposure level (systemd 250+ needed for --offline): {proc.stderr}"
    exposure = float(found.group(1))
    assert exposure <= MAX_EXPOSURE, "\n".join(l for l in proc.stdout.splitlines() if "✗" in l)


# MemoryDenyWriteExecute= as systemd's seccomp filter has it: no mapping both writable and
# executable, no mprotect to executable. This process installs the same filter on itself, proves
# it refuses a W+X mapping, then runs `proteus-edge service` (ONNX Runtime, numpy, OpenCV).
MDWE_RUNNER = r"""
import ctypes, errno, mmap, platform, runpy, sys
MMAP, MPROTECT, PKEY_MPROTECT = {"x86_64": (9, 10, 329), "aarch64": (222, 226, 288)}[
    platform.machine()]
LD, JEQ, JSET, AND, RET = 0x20, 0x15, 0x45, 0x54, 0x06
ALLOW, DENY, ARG2 = 0x7FFF0000, 0x00050000 | errno.EPERM, 16 + 2 * 8
WX = mmap.PROT_WRITE | mmap.PROT_EXEC
prog = [(LD, 0, 0, 0), (JEQ, 3, 0, MPROTECT), (JEQ, 2, 0, PKEY_MPROTECT), (JEQ, 3, 0, MMAP),
        (RET, 0, 0, ALLOW),
        (LD, 0, 0, ARG2), (JSET, 4, 3, mmap.PROT_EXEC),             # mprotect: any PROT_EXEC
        (LD, 0, 0, ARG2), (AND, 0, 0, WX), (JEQ, 1, 0, WX),         # mmap: PROT_WRITE|EXEC
        (RET, 0, 0, ALLOW), (RET, 0, 0, DENY)]

class Insn(ctypes.Structure):
    _fields_ = [("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte),
                ("k", ctypes.c_uint)]

class Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(Insn))]

fprog = Prog(len(prog), (Insn * len(prog))(*[Insn(*i) for i in prog]))
libc = ctypes.CDLL(None, use_errno=True)
assert libc.prctl(38, 1, 0, 0, 0) == 0                            # PR_SET_NO_NEW_PRIVS
assert libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) == 0          # PR_SET_SECCOMP, FILTER
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | WX)
    sys.exit("the filter let a W+X mapping through")
except PermissionError:
    pass
sys.argv = ["proteus-edge", *sys.argv[1:]]
runpy.run_module("proteus_edge", run_name="__main__")
"""


def test_service_runs_with_memory_deny_write_execute(tmp_path):
    if platform.machine() not in ("x86_64", "aarch64"):
        pytest.skip(f"syscall numbers for {platform.machine()} are not in the test's filter")
    n = 6
    rec = tmp_path / "rec.mcap"
    write_recording(rec, n=n)
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(n)],
                          [truth_xy(i) for i in range(n)], ["L2"] * n)
    config = tmp_path / "config.toml"
    config.write_text(f'[run]\nbundle = "{bundle}"\nsource = "{rec}"\nspeed = "max"\n'
                      f'serial = "loop://"\nthreads = 2\nallow_unsigned = true\n\n'
                      f'[logs]\ndirectory = "{tmp_path / "logs"}"\n')
    report = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, "-c", MDWE_RUNNER, "service", "--config", str(config),
                           "--json", str(report)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(report.read_text())["processed"] == n


def test_private_users_keeps_supplementary_group_access():
    """PrivateUsers=yes leaves dialout/video/plugdev unmapped in the service's user namespace;
    the kernel still checks the real group, which the device access relies on."""
    setpriv, unshare = shutil.which("setpriv"), shutil.which("unshare")
    if os.geteuid() != 0 or not (setpriv and unshare):
        pytest.skip("needs root and util-linux's setpriv and unshare")
    with tempfile.TemporaryDirectory() as d:     # pytest's tmp_path is not traversable by others
        os.chmod(d, 0o755)
        device = Path(d) / "device"
        device.write_text("ok")
        os.chown(device, 0, 4242)
        device.chmod(0o660)

        def read_as(group: str) -> subprocess.CompletedProcess:
            return subprocess.run([setpriv, "--reuid", "4241", "--regid", "4241", "--groups",
                                   group, unshare, "--user", "sh", "-c", f"id -G; cat {device}"],
                                  capture_output=True, text=True)

        member = read_as("4242")
        if member.returncode != 0 and "unshare" in member.stderr:
            pytest.skip(f"no user namespaces here: {member.stderr.strip()}")
        groups, content = member.stdout.splitlines()
        assert "4242" not in groups.split() and content == "ok", member  # unmapped, allowed
        assert read_as("4243").returncode != 0                          # the group allows it


def test_udev_rules_and_config_parse():
    rules = [l for l in (DEPLOY / "99-proteus-edge.rules").read_text().splitlines()
             if l.strip() and not l.startswith("#")]
    pair = re.compile(r'^[A-Za-z{}]+(==|\+=|=)"[^"]*"$')
    for rule in rules:
        assert all(pair.match(part.strip()) for part in rule.split(",")), rule
        assert 'MODE="0660"' in rule and 'GROUP="' in rule, rule     # never world-writable
    oak = [r for r in rules if 'ATTRS{idVendor}=="03e7"' in r]
    assert len(oak) == 1 and 'GROUP="plugdev"' in oak[0]
    assert "plugdev" in _unit_values("SupplementaryGroups")[0].split()
    assert sum('SYMLINK+="proteus-serial"' in r and 'GROUP="dialout"' in r for r in rules) >= 2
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

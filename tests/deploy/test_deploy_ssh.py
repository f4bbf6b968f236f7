"""Flashing over SSH against a real sshd on 127.0.0.1 (and ::1) with a throwaway key."""
import getpass
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from proteus_edge.deploy.flash import Layout
from proteus_edge.core.bundle import generate_keypair, pack_bundle, sign_bundle
from proteus_edge.deploy.remote import SshHost, flash_remote, parse_host, trust_remote
from proteus_edge.deploy.trust import add_key
from proteus_edge.core.errors import UserError

SSHD = shutil.which("sshd") or "/usr/sbin/sshd"


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


def _free_port(ipv6: bool = False) -> int:
    """A port free on 127.0.0.1 (and on ::1 when ipv6)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if not ipv6:
            return port
        try:
            with socket.socket(socket.AF_INET6) as s:
                s.bind(("::1", port))
            return port
        except OSError:
            continue
    raise RuntimeError("no port free on both 127.0.0.1 and ::1")


@dataclass
class Sshd:
    user: str
    port: int               # a robot with rsync
    port_no_rsync: int      # the same sshd, but sessions get a PATH without rsync
    ipv6: bool              # also listening on ::1
    options: list[str]

    def host(self, port: int | None = None, address: str = "127.0.0.1") -> str:
        address = f"[{address}]" if ":" in address else address
        return f"{self.user}@{address}:{port or self.port}"


@pytest.fixture(scope="module")
def sshd(tmp_path_factory):
    assert Path(SSHD).exists(), "sshd is missing: `make sysdeps` installs openssh-server"
    d = tmp_path_factory.mktemp("sshd")
    for name in ("host_key", "client_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / name)],
                       check=True)
    (d / "authorized_keys").write_text((d / "client_key.pub").read_text())
    # What the remote side of a flash needs from PATH, and no rsync.
    (d / "bin").mkdir()
    for tool in ("mkdir", "rm"):
        (d / "bin" / tool).symlink_to(shutil.which(tool))
    ipv6 = _ipv6_loopback()
    port, port_no_rsync = _free_port(ipv6), _free_port(ipv6)
    listen = "ListenAddress 127.0.0.1\n" + ("ListenAddress ::1\n" if ipv6 else "")
    (d / "sshd_config").write_text(f"""Port {port}
Port {port_no_rsync}
{listen}HostKey {d / 'host_key'}
PidFile {d / 'sshd.pid'}
AuthorizedKeysFile {d / 'authorized_keys'}
PasswordAuthentication no
KbdInteractiveAuthentication no
PermitRootLogin prohibit-password
StrictModes no
UsePAM no
Subsystem sftp internal-sftp
Match LocalPort {port_no_rsync}
    SetEnv PATH={d / 'bin'}
""")
    Path("/run/sshd").mkdir(exist_ok=True)
    proc = subprocess.Popen([SSHD, "-D", "-e", "-f", str(d / "sshd_config")],
                            stderr=open(d / "sshd.log", "w"))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            break
        except OSError:
            time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail(f"sshd did not start: {(d / 'sshd.log').read_text()}")
    options = [f"IdentityFile={d / 'client_key'}", "UserKnownHostsFile=/dev/null",
               "StrictHostKeyChecking=no", "LogLevel=ERROR"]
    yield Sshd(getpass.getuser(), port, port_no_rsync, ipv6,
               [o for opt in options for o in ("-o", opt)])
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture
def no_local_rsync(tmp_path, monkeypatch):
    """PATH with ssh and scp but no rsync, so flashing falls back to scp."""
    bin_dir = tmp_path / "bin-no-rsync"
    bin_dir.mkdir()
    for tool in ("ssh", "scp"):
        (bin_dir / tool).symlink_to(shutil.which(tool))
    monkeypatch.setenv("PATH", str(bin_dir))
    assert shutil.which("rsync") is None


# The robot runs the proteus-edge under test: this interpreter, with its PYTHONPATH (an ssh
# session does not inherit the environment).
REMOTE_CMD = shlex.join(([shutil.which("env"), f"PYTHONPATH={os.environ['PYTHONPATH']}"]
                         if os.environ.get("PYTHONPATH") else [])
                        + [sys.executable, "-m", "proteus_edge"])


def test_parse_host():
    assert parse_host("ops@robot-3:2222") == SshHost("ops", "robot-3", 2222)
    assert parse_host("robot") == SshHost(None, "robot", 22)
    assert parse_host("10.0.0.7:2200") == SshHost(None, "10.0.0.7", 2200)
    v6 = parse_host("ops@[fe80::1%eth0]:2222")
    assert v6 == SshHost("ops", "fe80::1%eth0", 2222)
    assert (v6.login, v6.remote("/opt"), str(v6)) == \
        ("ops@fe80::1%eth0", "ops@[fe80::1%eth0]:/opt", "ops@[fe80::1%eth0]:2222")
    assert parse_host("[::1]") == parse_host("::1") == SshHost(None, "::1", 22)
    assert parse_host("ops@::1").remote("x") == "ops@[::1]:x"
    for bad, why in (("robot:ssh", "port 'ssh'"), ("robot:", "port ''"), ("robot:70000", "port"),
                     ("-oProxyCommand=sh", "starts with '-'"), ("ops@-F/tmp/c", "starts with '-'"),
                     ("-l@robot", "starts with '-'"), ("ro bot", "whitespace"),
                     ("robot\n-oX", "control"), ("robot\x1b", "control"), ("@robot", "empty user"),
                     ("ops@", "empty host"), ("[::1", "brackets"), ("[::1]2222", "brackets"),
                     ("[robot]:22", "not an IPv6"), ("fe80::zz:22", "in brackets")):
        with pytest.raises(UserError, match=re.escape(why)):
            parse_host(bad)


def test_host_that_reads_as_an_option_is_refused_before_ssh(tmp_path, bundles):
    """Without `--` and the check, ssh would take this host as -oProxyCommand and run it."""
    marker = tmp_path / "proxy-ran"
    proxy = tmp_path / "proxy.sh"
    proxy.write_text(f"#!/bin/sh\ntouch {marker}\n")
    proxy.chmod(0o755)
    with pytest.raises(UserError, match="starts with '-'"):
        flash_remote(bundles("x"), f"-oProxyCommand={proxy}", str(tmp_path / "root"),
                     health_check=False)
    proc = subprocess.run([sys.executable, "-m", "proteus_edge", "flash", str(bundles("y")),
                           f"--host=-oProxyCommand={proxy}", "--no-health-check"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "bad --host" in proc.stderr and "Traceback" not in proc.stderr
    assert not marker.exists()


def test_flash_over_ssh_then_tampered_then_rollback(sshd, tmp_path, bundles, release_tag,
                                                   fleet_key):
    host, options = sshd.host(), sshd.options
    root = tmp_path / "remote-root"
    with pytest.raises(UserError, match=r"on .*: no trusted key in .*trust add fleet.pub"):
        flash_remote(bundles("early"), host, str(root), remote_cmd=REMOTE_CMD,
                     ssh_options=options, health_check=False)
    added = trust_remote("add", host, str(root), key=fleet_key[1], remote_cmd=REMOTE_CMD,
                         ssh_options=options)
    assert added["added"] and added["name"] == "fleet" and added["host"] == host
    listed = trust_remote("list", host, str(root), remote_cmd=REMOTE_CMD, ssh_options=options)
    assert [k["fingerprint"] for k in listed["keys"]] == [added["fingerprint"]]
    first = flash_remote(bundles("one"), host, str(root), remote_cmd=REMOTE_CMD,
                         ssh_options=options, health_check=False)
    second = flash_remote(bundles("two"), host, str(root), remote_cmd=REMOTE_CMD,
                          ssh_options=options, health_check=False)
    assert release_tag(root) == "two" and second["previous"] == first["release"]
    bad = bundles("bad")
    (bad / "calib.yaml").write_text("model: fisheye\n")   # changed after the manifest
    with pytest.raises(UserError, match="calib.yaml: sha256 differs.*untouched"):
        flash_remote(bad, host, str(root), remote_cmd=REMOTE_CMD, ssh_options=options,
                     health_check=False)
    assert release_tag(root) == "two"
    assert not any((root / "opt/proteus-edge/.incoming").iterdir())   # copies cleaned up
    back = flash_remote(None, host, str(root), rollback=True, remote_cmd=REMOTE_CMD,
                        ssh_options=options, health_check=False)
    assert back["current"] == first["release"] and release_tag(root) == "one"
    assert Layout(root).history()[-1] == first["release"]
    assert Layout(root).state()["events"][-1]["event"] == "rollback"
    removed = trust_remote("remove", host, str(root), name="fleet", remote_cmd=REMOTE_CMD,
                           ssh_options=options)
    assert removed["name"] == "fleet"
    assert not (root / "etc/proteus-edge/trusted/fleet.pub").exists()


def test_unreachable_host_is_one_clear_error(tmp_path, bundles):
    with pytest.raises(UserError, match="cannot reach 127.0.0.1"):
        flash_remote(bundles("x"), f"127.0.0.1:{_free_port()}", str(tmp_path),
                     ssh_options=["-o", "ConnectTimeout=2"], health_check=False)


def _signed_tar(tmp_path: Path, bundles, tag: str) -> tuple[Path, Path]:
    priv, pub = generate_keypair(tmp_path / "keys" / tag)
    bundle = bundles(tag)
    sign_bundle(bundle, priv)
    return pack_bundle(bundle, tmp_path / f"{tag}.tar"), pub


def test_scp_fallback_flashes_a_tar_and_its_key(sshd, no_local_rsync, tmp_path, bundles,
                                                 release_tag, fleet_key):
    tar, pub = _signed_tar(tmp_path, bundles, "tarred")
    root = tmp_path / "remote-root"
    report = flash_remote(tar, sshd.host(), str(root), key=pub, remote_cmd=REMOTE_CMD,
                          ssh_options=sshd.options, health_check=False)
    assert release_tag(root) == "tarred" and report["host"] == sshd.host()
    assert report["trust"]["key"] == "tarred"          # --key replaced the (empty) store
    add_key(root, fleet_key[1])
    # A directory bundle goes file by file into the folder made for it.
    flash_remote(bundles("folder"), sshd.host(), str(root), remote_cmd=REMOTE_CMD,
                 ssh_options=sshd.options, health_check=False)
    assert release_tag(root) == "folder"
    assert not any((root / "opt/proteus-edge/.incoming").iterdir())   # tar and key removed


def test_scp_fallback_when_the_robot_has_no_rsync(sshd, tmp_path, bundles, release_tag):
    assert shutil.which("rsync"), "rsync is missing here: `make sysdeps` installs it"
    probe = subprocess.run(["ssh", "-p", str(sshd.port_no_rsync), *sshd.options, "--",
                            f"{sshd.user}@127.0.0.1", "command -v rsync"], capture_output=True)
    if probe.returncode == 0:
        pytest.skip("the login shell's startup files put rsync back on the robot's PATH")
    tar, pub = _signed_tar(tmp_path, bundles, "no-rsync")
    root = tmp_path / "remote-root"
    flash_remote(tar, sshd.host(sshd.port_no_rsync), str(root), key=pub, remote_cmd=REMOTE_CMD,
                 ssh_options=sshd.options, health_check=False)
    assert release_tag(root) == "no-rsync"


def test_flash_over_ipv6_loopback(sshd, tmp_path, bundles, release_tag, request, fleet_key):
    if not sshd.ipv6:
        pytest.skip("no IPv6 loopback (::1) on this machine")
    host = sshd.host(address="::1")
    root = tmp_path / "remote-root"
    add_key(root, fleet_key[1])
    flash_remote(bundles("v6-rsync"), host, str(root), remote_cmd=REMOTE_CMD,
                 ssh_options=sshd.options, health_check=False)
    assert release_tag(root) == "v6-rsync"
    tar, pub = _signed_tar(tmp_path, bundles, "v6-scp")
    request.getfixturevalue("no_local_rsync")        # scp addresses [::1] its own way
    flash_remote(tar, host, str(root), key=pub, remote_cmd=REMOTE_CMD, ssh_options=sshd.options,
                 health_check=False)
    assert release_tag(root) == "v6-scp"

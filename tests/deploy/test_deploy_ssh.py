"""Flashing over SSH against a real sshd on 127.0.0.1 with a throwaway key."""
import getpass
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proteus_edge.deploy.flash import Layout
from proteus_edge.deploy.remote import flash_remote, parse_host
from proteus_edge.core.errors import UserError

SSHD = shutil.which("sshd") or "/usr/sbin/sshd"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sshd(tmp_path_factory):
    assert Path(SSHD).exists(), "sshd is missing: `make sysdeps` installs openssh-server"
    d = tmp_path_factory.mktemp("sshd")
    for name in ("host_key", "client_key"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / name)],
                       check=True)
    (d / "authorized_keys").write_text((d / "client_key.pub").read_text())
    port = _free_port()
    (d / "sshd_config").write_text(f"""Port {port}
ListenAddress 127.0.0.1
HostKey {d / 'host_key'}
PidFile {d / 'sshd.pid'}
AuthorizedKeysFile {d / 'authorized_keys'}
PasswordAuthentication no
KbdInteractiveAuthentication no
PermitRootLogin prohibit-password
StrictModes no
UsePAM no
Subsystem sftp internal-sftp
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
    yield f"{getpass.getuser()}@127.0.0.1:{port}", [o for opt in options for o in ("-o", opt)]
    proc.terminate()
    proc.wait(timeout=10)


REMOTE_CMD = f"{sys.executable} -m proteus_edge"


def test_parse_host():
    assert parse_host("ops@robot-3:2222") == ("ops@robot-3", 2222)
    assert parse_host("robot") == ("robot", 22)
    with pytest.raises(UserError, match="user@robot"):
        parse_host("robot:ssh")


def test_flash_over_ssh_then_tampered_then_rollback(sshd, tmp_path, bundles, release_tag):
    host, options = sshd
    root = tmp_path / "remote-root"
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
                        ssh_options=options)
    assert back["current"] == first["release"] and release_tag(root) == "one"
    assert Layout(root).history()[-1] == first["release"]


def test_unreachable_host_is_one_clear_error(tmp_path, bundles):
    with pytest.raises(UserError, match="cannot reach 127.0.0.1"):
        flash_remote(bundles("x"), f"127.0.0.1:{_free_port()}", str(tmp_path),
                     ssh_options=["-o", "ConnectTimeout=2"], health_check=False)

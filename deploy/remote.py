"""Flash over SSH: copy the bundle with rsync (scp when rsync is missing on either side), then run
the same atomic `proteus-edge flash` on the robot, so the remote steps are exactly the local ones.

The host is `[user@]robot[:port]`, an IPv6 address in brackets (`[fe80::1]:2222`,
`ops@[::1]`) or bare (`::1`, port 22). Every ssh, scp and rsync command line puts `--` before
the host, and a host that could still read as an option is refused before any of them runs."""
from __future__ import annotations

import ipaddress
import json
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from proteus_edge.core.bundle import MANIFEST, bundle_id, sha256_file
from proteus_edge.core.errors import UserError

HOST_FORMS = "[user@]robot[:port] or [user@][ipv6]:port"
_FORBIDDEN = re.compile(r"[\s\x00-\x1f\x7f]")


@dataclass(frozen=True)
class SshHost:
    user: str | None
    host: str           # a name, an IPv4 address or an IPv6 address without brackets
    port: int = 22

    @property
    def login(self) -> str:
        """What ssh takes after `--`: user@host (ssh wants IPv6 without brackets here)."""
        return f"{self.user}@{self.host}" if self.user else self.host

    @property
    def bracketed(self) -> str:
        """The host as scp and rsync address it, `[...]` around an IPv6 address."""
        return f"[{self.host}]" if ":" in self.host else self.host

    def remote(self, path: str) -> str:
        """scp's `user@host:path` (`user@[v6]:path` for IPv6)."""
        return f"{self.user + '@' if self.user else ''}{self.bracketed}:{path}"

    def __str__(self) -> str:
        address = self.bracketed if self.port == 22 else f"{self.bracketed}:{self.port}"
        return f"{self.user}@{address}" if self.user else address


def parse_host(text: str) -> SshHost:
    """`ops@robot-3:2222`, `robot`, `[::1]:2200`, `ops@[fe80::1%eth0]`, `::1` -> SshHost.

    Refuses what ssh would read as an option (a leading `-`, in the user or the host),
    whitespace and control characters, an empty part and a port that is not 1-65535."""
    def bad(why: str) -> UserError:
        return UserError(f"bad --host {text!r}: {why} (expected {HOST_FORMS})")

    if _FORBIDDEN.search(text):
        raise bad("whitespace or control characters")
    user, at, rest = text.rpartition("@")
    if at and not user:
        raise bad("empty user")
    if user.startswith("-") or rest.startswith("-"):
        raise bad("starts with '-'")
    port = None
    if rest.startswith("["):
        host, close, after = rest[1:].partition("]")
        if not close or (after and not after.startswith(":")):
            raise bad("an IPv6 address in brackets is [addr] or [addr]:port")
        port = after[1:] if after else None
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise bad(f"{host!r} is not an IPv6 address") from None
    elif rest.count(":") > 1:          # a bare IPv6 address: no room for a port
        try:
            ipaddress.IPv6Address(rest)
        except ValueError:
            raise bad("an IPv6 address with a port goes in brackets, [addr]:port") from None
        host = rest
    else:
        host, colon, port = rest.partition(":")
        port = port if colon else None
    if not host:
        raise bad("empty host")
    if port is not None and not (port.isdigit() and 0 < int(port) < 65536):
        raise bad(f"port {port!r} is not a number from 1 to 65535")
    return SshHost(user or None, host, 22 if port is None else int(port))


def upload_name(bundle: Path) -> str:
    """A name for the uploaded copy from its content, so a retried upload resumes into the same
    place; the robot's flash verifies the copy and names the release from its manifest."""
    if bundle.is_dir():
        if not (bundle / MANIFEST).is_file():
            raise UserError(f"{bundle} has no {MANIFEST}: not a proteus-edge bundle")
        return bundle_id((bundle / MANIFEST).read_bytes())
    return sha256_file(bundle)[:16]


class Remote:
    def __init__(self, host: str, ssh_options: list[str] | None = None):
        self.host = parse_host(host)
        self.ssh_options = ["-o", "BatchMode=yes", "-o", "ConnectTimeout=10"] + (ssh_options or [])

    def ssh_cmd(self) -> list[str]:
        """ssh with every option; the caller appends `--`, the host and the command."""
        return ["ssh", "-p", str(self.host.port), *self.ssh_options]

    def run(self, argv: list[str], check: bool = True) -> subprocess.CompletedProcess:
        cmd = self.ssh_cmd() + ["--", self.host.login, " ".join(shlex.quote(a) for a in argv)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if check and proc.returncode == 255:
            raise UserError(f"cannot reach {self.host} over ssh: "
                            f"{(proc.stderr.strip().splitlines() or ['no answer'])[-1]}")
        return proc

    @cached_property
    def rsync(self) -> bool:
        """rsync on both ends (asked of the robot once)."""
        return shutil.which("rsync") is not None and \
            self.run(["command", "-v", "rsync"]).returncode == 0

    def copy(self, src: Path, dest: str) -> None:
        """Copy a file to the path dest, or a directory's contents into dest (which exists)
        (resumable with rsync --partial)."""
        if self.rsync:
            # rsync appends the host to -e's command, so the user goes in there, as -l.
            ssh = self.ssh_cmd() + (["-l", self.host.user] if self.host.user else []) + ["--"]
            source = f"{src}/" if src.is_dir() else str(src)
            cmd = ["rsync", "-a", "--partial", "--delete", "-e", shlex.join(ssh), "--",
                   source, f"{self.host.bracketed}:{dest}"]
        elif src.is_dir():
            cmd = ["scp", "-q", "-P", str(self.host.port), *self.ssh_options, "-r", "--",
                   *map(str, sorted(src.iterdir())), self.host.remote(dest + "/")]
        else:
            cmd = ["scp", "-q", "-P", str(self.host.port), *self.ssh_options, "--",
                   str(src), self.host.remote(dest)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise UserError(f"copying {src} to {self.host.remote(dest)} failed: "
                            f"{(proc.stderr.strip().splitlines() or ['?'])[-1]}")


def flash_remote(bundle: Path, host: str, root: str = "/", key: Path | None = None,
                 keep: int = 3, rollback: bool = False, remote_cmd: str = "proteus-edge",
                 ssh_options: list[str] | None = None, health_check: bool = True,
                 threads: int = 1, allow_unsigned: bool = False,
                 allow_downgrade: bool = False) -> dict:
    """`proteus-edge flash` (or `--rollback`) run on the robot, against its own trust store;
    `key` is copied there and passed as --key."""
    remote = Remote(host, ssh_options)
    base = f"{root.rstrip('/')}/opt/proteus-edge"
    argv = shlex.split(remote_cmd) + ["flash", "--json", "-", "--root", root]
    uploaded = []
    if rollback:
        argv.append("--rollback")
        remote.run(["mkdir", "-p", f"{base}/.incoming"])
    else:
        bundle = Path(bundle)
        if not bundle.exists():
            raise UserError(f"bundle {bundle} does not exist")
        rid = upload_name(bundle)
        incoming = f"{base}/.incoming/{rid}" + ("" if bundle.is_dir() else ".tar")
        remote.run(["mkdir", "-p", f"{base}/.incoming" + (f"/{rid}" if bundle.is_dir() else "")])
        uploaded.append(incoming)
        remote.copy(bundle, incoming)
        argv += [incoming, "--keep", str(keep)]
        if allow_downgrade:
            argv.append("--allow-downgrade")
    if key is not None:
        remote_key = f"{base}/.incoming/{Path(key).name}"     # its name names it in reports
        uploaded.append(remote_key)
        remote.copy(Path(key), remote_key)
        argv += ["--key", remote_key]
    if allow_unsigned:
        argv.append("--allow-unsigned")
    if not health_check:
        argv.append("--no-health-check")
    argv += ["--threads", str(threads)]
    proc = remote.run(argv)
    if uploaded:  # the release (or nothing) is installed now; drop the uploaded copies
        remote.run(["rm", "-rf", *uploaded], check=False)
    return _remote_report(remote, proc, remote_cmd, "flash", host)


def trust_remote(action: str, host: str, root: str = "/", key: Path | None = None,
                 name: str | None = None, remote_cmd: str = "proteus-edge",
                 ssh_options: list[str] | None = None) -> dict:
    """`proteus-edge trust add|list|remove` run on the robot (the key file copied there)."""
    remote = Remote(host, ssh_options)
    argv = shlex.split(remote_cmd) + ["trust", action, "--json", "-", "--root", root]
    uploaded = None
    if action == "add":
        from proteus_edge.core.bundle import TrustedKey

        local = TrustedKey.read(Path(key))   # refused here, in one line, before ssh
        incoming = f"{root.rstrip('/')}/opt/proteus-edge/.incoming"
        uploaded = f"{incoming}/{sha256_file(Path(key))[:16]}.pub"
        remote.run(["mkdir", "-p", incoming])
        remote.copy(Path(key), uploaded)
        argv += [uploaded, "--name", name or local.name]
    elif action == "remove":
        argv.append(name)
    proc = remote.run(argv)
    if uploaded:
        remote.run(["rm", "-f", uploaded], check=False)
    return _remote_report(remote, proc, remote_cmd, f"trust {action}", host)


def _remote_report(remote: Remote, proc, remote_cmd: str, what: str, host: str) -> dict:
    try:
        report = json.loads(proc.stdout)
    except json.JSONDecodeError:
        report = None
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or [f"remote {what} failed"])[-1]
        raise UserError(f"on {remote.host}: {last.split('error: ', 1)[-1]}")
    if report is None:
        raise UserError(f"on {remote.host}: `{remote_cmd} {what}` printed no JSON report")
    report["host"] = host
    return report

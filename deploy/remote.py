"""Flash over SSH: copy the bundle with rsync (scp when rsync is missing), then run the same
atomic `proteus-edge flash` on the robot, so the remote steps are exactly the local ones."""
from __future__ import annotations

import json
import shlex
import shutil
import subprocess
from pathlib import Path

from proteus_edge.core.bundle import MANIFEST, bundle_id, sha256_file
from proteus_edge.core.errors import UserError


def parse_host(host: str) -> tuple[str, int]:
    """`user@robot[:port]` -> ("user@robot", port)."""
    target, _, port = host.partition(":")
    if not target or (port and not port.isdigit()):
        raise UserError(f"bad --host {host!r}: expected user@robot[:port]")
    return target, int(port) if port else 22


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
        self.target, self.port = parse_host(host)
        self.ssh_options = ["-o", "BatchMode=yes", "-o", "ConnectTimeout=10"] + (ssh_options or [])

    def ssh_cmd(self) -> list[str]:
        return ["ssh", "-p", str(self.port), *self.ssh_options]

    def run(self, argv: list[str], check: bool = True) -> subprocess.CompletedProcess:
        cmd = self.ssh_cmd() + [self.target, " ".join(shlex.quote(a) for a in argv)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if check and proc.returncode == 255:
            raise UserError(f"cannot reach {self.target}:{self.port} over ssh: "
                            f"{(proc.stderr.strip().splitlines() or ['no answer'])[-1]}")
        return proc

    def copy(self, src: Path, dest: str) -> None:
        """Copy a file or a directory's contents to dest (resumable with rsync --partial)."""
        remote = f"{self.target}:{dest}"
        if shutil.which("rsync"):
            ssh = " ".join(shlex.quote(a) for a in self.ssh_cmd())
            source = f"{src}/" if src.is_dir() else str(src)
            cmd = ["rsync", "-a", "--partial", "--delete", "-e", ssh, source, remote]
        else:
            cmd = ["scp", "-q", "-P", str(self.port), *self.ssh_options, "-r",
                   *([f"{p}" for p in sorted(src.iterdir())] if src.is_dir() else [str(src)]),
                   remote + "/"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise UserError(f"copying {src} to {remote} failed: "
                            f"{(proc.stderr.strip().splitlines() or ['?'])[-1]}")


def flash_remote(bundle: Path, host: str, root: str = "/", key: Path | None = None,
                 keep: int = 3, rollback: bool = False, remote_cmd: str = "proteus-edge",
                 ssh_options: list[str] | None = None, health_check: bool = True,
                 threads: int = 1) -> dict:
    remote = Remote(host, ssh_options)
    base = f"{root.rstrip('/')}/opt/proteus-edge"
    argv = shlex.split(remote_cmd) + ["flash", "--json", "-", "--root", root]
    if rollback:
        argv.append("--rollback")
    else:
        bundle = Path(bundle)
        if not bundle.exists():
            raise UserError(f"bundle {bundle} does not exist")
        rid = upload_name(bundle)
        incoming = f"{base}/.incoming/{rid}" + ("" if bundle.is_dir() else ".tar")
        remote.run(["mkdir", "-p", f"{base}/.incoming" + (f"/{rid}" if bundle.is_dir() else "")])
        remote.copy(bundle, incoming)
        argv += [incoming, "--keep", str(keep)]
        if key is not None:
            remote_key = f"{base}/.incoming/{rid}.pub"
            remote.copy(Path(key), remote_key)
            argv += ["--key", remote_key]
        if not health_check:
            argv.append("--no-health-check")
        argv += ["--threads", str(threads)]
    proc = remote.run(argv)
    if not rollback:  # the release (or nothing) is installed now; drop the uploaded copy
        remote.run(["rm", "-rf", incoming] + ([f"{base}/.incoming/{rid}.pub"] if key else []),
                   check=False)
    try:
        report = json.loads(proc.stdout)
    except json.JSONDecodeError:
        report = None
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["remote flash failed"])[-1]
        raise UserError(f"on {remote.target}: {last.split('error: ', 1)[-1]}")
    if report is None:
        raise UserError(f"on {remote.target}: `{remote_cmd} flash` printed no JSON report")
    report["host"] = host
    return report

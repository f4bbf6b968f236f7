"""`proteus-edge service --config config.toml`: the runtime as the systemd unit starts it.

Reads deploy/config.toml's format, logs into the configured directory through a rotating log
(a new MCAP file by size or age), applies log retention at start and after every rotation, and
runs the same loop as `proteus-edge run` in this process (so systemd's notify socket and
watchdog reach the main PID, as `NotifyAccess=main` wants)."""
from __future__ import annotations

import argparse
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from proteus_edge.deploy.retention import RetentionPolicy, enforce
from proteus_edge.core.errors import UserError

RUN_KEYS = {"bundle": None, "source": None, "serial": None, "mavlink": None, "rate": 5.0,
            "speed": "1", "threads": 1, "key": None, "yaw": None, "thumbnails": 0.0,
            "single_view": False}


def register(sub) -> None:
    p = sub.add_parser("service", help="run as the systemd service does (config.toml, log "
                                       "rotation and retention)")
    p.add_argument("--config", type=Path, default=Path("/etc/proteus-edge/config.toml"))
    p.add_argument("--json", help="write the run report to PATH when the service stops")
    p.set_defaults(func=run_service)


class RotatingLog:
    """The run log (edge.mcap_log.McapLog) split into files by size and age; every file is a
    complete MCAP. Retention runs after each rotation and never touches the open file."""

    def __init__(self, directory: Path, policy: RetentionPolicy, thumbnails: bool = False):
        self.directory, self.policy, self.thumbnails = Path(directory), policy, thumbnails
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.files: list[Path] = []
        self.removed: list[Path] = []
        self.messages_before = 0
        self._open()

    def _open(self) -> None:
        from proteus_edge.edge.mcap_log import McapLog

        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
        path = self.directory / f"proteus-{stamp}-{len(self.files):04d}.mcap"
        self.current = McapLog(path, thumbnails=self.thumbnails)
        self.opened = time.monotonic()
        self.files.append(path)
        self.removed += enforce(self.directory, self.policy, active=path)

    def _rotate_if_due(self) -> None:
        size = self.current.path.stat().st_size
        if self.policy.needs_rotation(size, time.monotonic() - self.opened):
            self.messages_before += self.current.messages
            self.current.close()
            self._open()

    @property
    def path(self) -> Path:
        return self.current.path

    @property
    def messages(self) -> int:
        return self.messages_before + self.current.messages

    def tick(self) -> None:
        with self._lock:
            self.current.tick()
            self._rotate_if_due()

    def _forward(name):
        def call(self, *args, **kwargs):
            with self._lock:     # never write into a file that is being closed
                return getattr(self.current, name)(*args, **kwargs)
        return call

    pose = _forward("pose")
    json = _forward("json")
    ground_truth = _forward("ground_truth")
    thumbnail = _forward("thumbnail")

    def close(self) -> None:
        with self._lock:
            self.current.close()


def load_config(path: Path) -> dict:
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib

    if not path.is_file():
        raise UserError(f"config {path} does not exist (start from deploy/config.toml)")
    try:
        config = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: {exc}") from None
    unknown = set(config.get("run", {})) - set(RUN_KEYS)
    if unknown:
        raise UserError(f"{path}: unknown [run] keys {', '.join(sorted(unknown))}")
    if not config.get("run", {}).get("source"):
        raise UserError(f"{path}: [run] source is required (e.g. source = \"oak:\")")
    return config


def run_service(args) -> int:
    from proteus_edge.edge.runtime import run_from_args

    config = load_config(args.config)
    run = {**RUN_KEYS, "bundle": "/opt/proteus-edge/current", **config.get("run", {})}
    logs = config.get("logs", {})
    ns = argparse.Namespace(**run, log=None, max_frames=None, json=args.json)
    ns.speed, ns.rate, ns.threads = str(ns.speed), float(ns.rate), int(ns.threads)
    ns.single_view = bool(ns.single_view)
    log = None
    if logs.get("directory"):
        log = RotatingLog(Path(logs["directory"]), RetentionPolicy.from_config(logs),
                          thumbnails=float(ns.thumbnails) > 0)
    return run_from_args(ns, log_writer=log)

"""`proteus-edge service --config config.toml`: the runtime as the systemd unit starts it.

Reads deploy/config.toml's format into an edge.app.RunConfig, logs into the configured
directory through a rotating log (a new MCAP file by size or age), applies log retention at
start and after every rotation, and runs edge.app.run, the call behind `proteus-edge run`, in
this process (so systemd's notify socket and watchdog reach the main PID, as
`NotifyAccess=main` wants). Before it starts, when [run] bundle is a flashed robot's
`current` (`<root>/opt/proteus-edge/current`), deploy.flash.boot_check decides the release:
the last good one when `current` was left pending by an unfinished flash or fails to verify,
said in one line and in the report's `boot`. The trust store is then `<root>/etc/proteus-edge/
trusted` unless [run] trust_dir (or key) says otherwise."""
from __future__ import annotations

import logging
import sys
import threading
import time
import typing
from dataclasses import fields, replace
from datetime import datetime, timezone
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

from proteus_edge.core.bundle import TrustStore, trust_source
from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.deploy.flash import boot_check, layout_of
from proteus_edge.deploy.retention import RetentionPolicy, enforce
from proteus_edge.edge.app import RunConfig, run
from proteus_edge.edge.mcap_log import McapLog, write_error

log = logging.getLogger("proteus_edge.deploy.service")


class RotatingLog:
    """The run log (edge.mcap_log.McapLog) split into files by size and age; every file is a
    complete MCAP. Retention runs after each rotation and never touches the open file. Like
    McapLog, it turns itself off when the log cannot be written (disk full, its directory
    removed): `error` says why, and the run goes on without it."""

    def __init__(self, directory: Path, policy: RetentionPolicy, thumbnails: bool = False):
        self.directory, self.policy, self.thumbnails = Path(directory), policy, thumbnails
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.files: list[Path] = []
        self.removed: list[Path] = []
        self.messages_before = 0
        self._error: str | None = None
        self._scene = None           # every file carries the map scene
        self._open()

    def _open(self) -> None:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
        path = self.directory / f"proteus-{stamp}-{len(self.files):04d}.mcap"
        self.current = McapLog(path, thumbnails=self.thumbnails)
        if self._scene is not None:
            self.current.set_scene(*self._scene)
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
    def error(self) -> str | None:
        return self._error or self.current.error

    @property
    def path(self) -> Path:
        return self.current.path

    @property
    def messages(self) -> int:
        return self.messages_before + self.current.messages

    def tick(self) -> None:
        with self._lock:
            if self.error is not None:
                return
            try:
                self.current.tick()
                self._rotate_if_due()
            except (OSError, UserError) as exc:
                self._error = write_error(exc)
                self.current.close()
                log.warning("log directory %s: %s; logging is off, localization goes on",
                            self.directory, self._error)

    def _forward(name):
        def call(self, *args, **kwargs):
            with self._lock:     # never write into a file that is being closed
                if self._error is None:
                    return getattr(self.current, name)(*args, **kwargs)
        return call

    def set_scene(self, decks, plans) -> None:
        with self._lock:
            self._scene = (decks, plans)
            self.current.set_scene(decks, plans)

    pose = _forward("pose")
    estimate_marker = _forward("estimate_marker")
    json = _forward("json")
    ground_truth = _forward("ground_truth")
    thumbnail = _forward("thumbnail")

    def close(self) -> None:
        with self._lock:
            self.current.close()


# [run] takes RunConfig's fields but these: the service logs through [logs], runs until stopped
# and writes its report where --json says.
NOT_IN_CONFIG = ("log", "max_frames", "json")
LOGS_KEYS = ("directory", "rotate_mb", "rotate_s", "max_total_mb", "min_free_mb")
KIND_NAMES = {str: "a string", float: "a number", int: "a whole number", bool: "true or false"}
DEFAULT_BUNDLE = "/opt/proteus-edge/current"


def load_config(path: Path) -> dict:
    if not path.is_file():
        raise UserError(f"config {path} does not exist (start from deploy/config.toml)")
    try:
        config = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: {exc}") from None
    _known(path, "", config, ("run", "logs"))
    _known(path, "[logs] ", config.get("logs", {}), LOGS_KEYS)
    return config


def _known(path: Path, table: str, values: dict, known) -> None:
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise UserError(f"{path}: unknown {table}key{'s' * (len(unknown) > 1)} "
                        f"{', '.join(unknown)} (known: {', '.join(known)})")


def run_config(path: Path, config: dict, report: str | Path | None = None) -> RunConfig:
    """The [run] table as a RunConfig; a key or a value of the wrong kind is a one-line error."""
    table = dict(config.get("run", {}))
    _known(path, "[run] ", table,
           [f.name for f in fields(RunConfig) if f.name not in NOT_IN_CONFIG])
    if not table.get("source"):
        raise UserError(f"{path}: [run] source is required (e.g. source = \"oak:\")")
    hints = typing.get_type_hints(RunConfig)
    for key, value in table.items():
        kinds = typing.get_args(hints[key]) or (hints[key],)
        if float in kinds and type(value) is int:
            value = table[key] = float(value)     # TOML's `rate = 5`
        if type(value) not in kinds:              # type(): true is no number here
            wanted = " or ".join(KIND_NAMES[k] for k in kinds if k in KIND_NAMES)
            raise UserError(f"{path}: [run] {key} = {value!r}: give {wanted}")
    return RunConfig(**{"bundle": DEFAULT_BUNDLE, **table}, json=report)


def serve(config_path: Path, report: str | Path | None = None) -> dict:
    """Run as the service: the [run] table's RunConfig with the [logs] rotating log, until the
    source ends or SIGTERM; returns the run report (also written to `report`)."""
    config = load_config(config_path)
    run_cfg = run_config(config_path, config, report=report)
    boot = None
    layout = layout_of(run_cfg.bundle)
    if layout is not None:
        if run_cfg.trust_dir is None:
            run_cfg = replace(run_cfg, trust_dir=TrustStore.under(layout.root).directory)
        boot = boot_check(layout, trust_source(run_cfg.trust_dir, run_cfg.key),
                          run_cfg.allow_unsigned)
        if boot["fallback"]:
            print(f"proteus-edge service: {boot['message']}", file=sys.stderr, flush=True)
            run_cfg = replace(run_cfg, bundle=boot["bundle"])
    logs = config.get("logs", {})
    log = None
    if logs.get("directory"):
        log = RotatingLog(Path(logs["directory"]), RetentionPolicy.from_config(logs),
                          thumbnails=run_cfg.thumbnails > 0)
    result = run(run_cfg, log_writer=log)
    if boot is not None:
        result["boot"] = boot
        write_json(report, result)
    return result

"""Flash a bundle onto a robot: install, verify, switch atomically, health-check, roll back.

On the device (or under --root in tests):

    <root>/opt/proteus-edge/releases/<bundle-id>/   one verified bundle per release
    <root>/opt/proteus-edge/current -> releases/<bundle-id>   switched with a rename, never
                                                   a delete-then-create
    <root>/opt/proteus-edge/state.json            release history (newest last), the last good
                                                   release, the highest release number run, the
                                                   pending marker and a log of events
    <root>/opt/proteus-edge/.staging/             copies in progress (removed on failure or
                                                   by the next flash after a kill)
    <root>/etc/proteus-edge/trusted/*.pub         the keys a bundle's signature must verify with

A robot may lose power at any instant; at every instant `current` points to a complete,
verified release, because the new release is only renamed into place after its checks pass and
the switch is a single rename of a symlink. Before the switch the flash writes `pending` into
state.json; only a passed health check (and, under systemd, a service that came back up) clears
it. A flash killed in between leaves `pending`, and the next flash, `flash --rollback` or the
service's boot check (boot_check) returns to the last good release. A signal (SIGHUP when the
SSH session drops, SIGTERM, SIGINT), a timeout or any exception during the health check rolls
back before the flash exits.

The incoming bundle, a directory or a .tar, is read under the bundle rules of core/bundle.py
(unpack_bundle) and always verified against the robot's trust store, also when its release is
installed already; the release id is that of the verified manifest. A release number lower than
the highest one the robot has run is refused unless allow_downgrade.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from typing import Callable

from proteus_edge.core.bundle import (TrustStore, fsync_dir, load_bundle, trust_source,
                                      unpack_bundle)
from proteus_edge.core.errors import UserError

APP_DIR = Path("opt/proteus-edge")
UNIT = "proteus-edge.service"
HEALTH_TIMEOUT_S = 300        # the selftest of a release; longer counts as failed
SERVICE_WAIT_S = 60           # systemctl restart (Type=notify: until READY=1) and is-active
MAX_EVENTS = 50               # state.json keeps the newest events
# A test hook: flash prints "flash paused at PHASE" and sleeps at that phase, so a test can
# kill it there (tests/deploy/test_deploy_power_cut.py).
PAUSE_ENV = "PROTEUS_FLASH_PAUSE_AT"
PHASES = ("copied", "verified", "installed", "pending", "switched", "health", "committed")


@dataclass(frozen=True)
class Layout:
    root: Path

    @property
    def base(self) -> Path:
        return self.root / APP_DIR

    @property
    def releases(self) -> Path:
        return self.base / "releases"

    @property
    def current(self) -> Path:
        return self.base / "current"

    @property
    def staging(self) -> Path:
        return self.base / ".staging"

    @property
    def state_file(self) -> Path:
        return self.base / "state.json"

    @property
    def trust(self) -> TrustStore:
        return TrustStore.under(self.root)

    def current_release(self) -> str | None:
        try:
            return Path(os.readlink(self.current)).name
        except FileNotFoundError:
            return None

    def state(self) -> dict:
        """state.json with every key (a file from before `good`, `pending` and the release
        numbers: the current release was good, and no release number has been run)."""
        try:
            state = json.loads(self.state_file.read_text())
        except FileNotFoundError:
            state = {}
        if "good" not in state:
            state["good"] = self.current_release()
        for key, default in (("history", []), ("highest_release", 0), ("pending", None),
                             ("events", [])):
            state.setdefault(key, default)
        return state

    def history(self) -> list[str]:
        return self.state()["history"]

    def write_state(self, state: dict) -> None:
        state["events"] = state["events"][-MAX_EVENTS:]
        _atomic_write(self.state_file, json.dumps(state, indent=2) + "\n")


def layout_of(bundle) -> Layout | None:
    """The Layout whose `current` link `bundle` is (`<root>/opt/proteus-edge/current`), else
    None: the service's boot check applies to a flashed robot only."""
    p = Path(bundle)
    if p.name == "current" and p.parent.as_posix().endswith(APP_DIR.as_posix()):
        return Layout(p.parents[len(APP_DIR.parts)])
    return None


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _event(state: dict, event: str, **fields) -> None:
    state["events"].append({"time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                            "event": event, **fields})


@contextmanager
def _locked(layout: Layout):
    """One flash at a time per root (a second one waits)."""
    layout.base.mkdir(parents=True, exist_ok=True)
    with open(layout.base / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


@contextmanager
def _lock_if_free(layout: Layout):
    """Yields True holding the flash lock when no flash runs, False while one does. Opened
    read-only: the service's sandbox mounts /opt/proteus-edge read-only, and flock does not
    care."""
    try:
        fd = os.open(layout.base / ".lock", os.O_RDONLY)
    except FileNotFoundError:      # never flashed with a lock: nothing runs
        yield True
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)


def _say(log: Callable[[str], None], message: str) -> None:
    """Log, but never fail: after an SSH drop the terminal is gone and writes raise."""
    try:
        log(message)
    except OSError:
        pass


def _phase(name: str, log: Callable[[str], None]) -> None:
    if os.environ.get(PAUSE_ENV) == name:
        print(f"flash paused at {name}", file=sys.stderr, flush=True)
        time.sleep(3600)


class FlashInterrupted(BaseException):
    """SIGHUP, SIGTERM or SIGINT arrived during a flash (a BaseException, so that no `except
    Exception` on the way swallows it)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGHUP (the SSH session dropped), SIGTERM and SIGINT raise FlashInterrupted, once: while
    the flash undoes or commits a step they are noted (`held`) and raised after, so that state
    is never half written. Only the main thread receives signals; elsewhere this does nothing."""

    SIGNALS = (signal.SIGHUP, signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.old, self.received, self.holding = {}, None, 0

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> bool:
        for sig, handler in self.old.items():
            signal.signal(sig, handler)
        return False

    def _handle(self, signum, frame) -> None:
        if self.received is not None:
            return               # already unwinding
        self.received = signum
        if not self.holding:
            raise FlashInterrupted(signum)

    @contextmanager
    def held(self, reraise: bool = True):
        self.holding += 1
        try:
            yield
        finally:
            self.holding -= 1
        if reraise and self.received is not None and not self.holding:
            raise FlashInterrupted(self.received)


def trust_args(trust, allow_unsigned: bool) -> list[str]:
    """The `proteus-edge selftest` options that trust what this flash trusts."""
    args = ["--key", str(trust)] if not isinstance(trust, TrustStore) else \
        ["--trust-dir", str(trust.directory)]
    return args + (["--allow-unsigned"] if allow_unsigned else [])


def default_health_check(release: Path, threads: int = 1, trust: list[str] = ()
                         ) -> tuple[bool, str]:
    """Run `proteus-edge selftest` on the release, as the robot would at boot, with the ONNX
    Runtime threads its runtime uses (the latency budget holds for those) and the flash's trust
    options (`trust_args`; flash and rollback bind them)."""
    cmd = [sys.executable, "-m", "proteus_edge", "selftest", "--bundle", str(release),
           "--threads", str(threads), *trust]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=HEALTH_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return False, f"selftest did not finish within {HEALTH_TIMEOUT_S} s"
    text = proc.stdout if proc.returncode == 0 else proc.stderr
    lines = (text.strip() or proc.stdout.strip() or proc.stderr.strip() or "no output").splitlines()
    return proc.returncode == 0, lines[-1]


def _bind_health(check, threads: int, trust, allow_unsigned: bool):
    if check is default_health_check:
        return partial(default_health_check, threads=threads,
                       trust=trust_args(trust, allow_unsigned))
    return check


# ------------------------------------------------------------------ systemd
def find_systemctl(root: Path) -> str | None:
    """systemctl, when `root` is this machine's / and the unit is installed (never for a
    --root tree)."""
    if Path(root).resolve() != Path("/"):
        return None
    exe = shutil.which("systemctl")
    if exe is None:
        return None
    try:
        probe = subprocess.run([exe, "cat", UNIT], capture_output=True, timeout=10)
    except subprocess.TimeoutExpired:
        return None
    return exe if probe.returncode == 0 else None


def restart_service(systemctl: str) -> tuple[bool, str]:
    """Restart the unit and wait (bounded) until it is active: with Type=notify, `systemctl
    restart` returns once the runtime has loaded its bundle and sent READY=1."""
    try:
        proc = subprocess.run([systemctl, "restart", UNIT], capture_output=True, text=True,
                              timeout=SERVICE_WAIT_S)
        if proc.returncode != 0:
            why = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            return False, f"systemctl restart {UNIT} failed: {why}"
        state = subprocess.run([systemctl, "is-active", UNIT], capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except subprocess.TimeoutExpired:
        return False, f"{UNIT} was not active within {SERVICE_WAIT_S} s"
    if state != "active":
        return False, f"{UNIT} is {state or 'not active'} after the restart"
    return True, f"{UNIT} restarted, active"


def _service(root: Path, systemctl) -> str | None:
    return find_systemctl(root) if systemctl == "auto" else systemctl


# ------------------------------------------------------------------ the switch
def _switch(layout: Layout, release_id: str | None) -> None:
    """Point `current` at releases/<id> with one atomic rename of a fresh symlink."""
    if release_id is None:
        layout.current.unlink(missing_ok=True)
    else:
        tmp = layout.base / f".current.{os.getpid()}.tmp"
        tmp.unlink(missing_ok=True)
        os.symlink(Path("releases") / release_id, tmp)
        os.replace(tmp, layout.current)
    fsync_dir(layout.base)


def _clean_staging(layout: Layout) -> list[str]:
    """Remove copies left by a flash that was killed (we hold the lock, so none is live)."""
    removed = []
    if layout.staging.is_dir():
        for p in layout.staging.iterdir():
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
    return removed


def _prune(layout: Layout, state: dict, keep: int) -> list[str]:
    """Keep the newest `keep` releases of the history, never the current or the good one."""
    keep_ids = set(state["history"][-keep:]) | {layout.current_release(), state["good"]}
    removed = []
    for p in sorted(layout.releases.iterdir()):
        if p.name not in keep_ids:
            shutil.rmtree(p)
            removed.append(p.name)
    state["history"] = [h for h in state["history"] if h not in removed]
    layout.write_state(state)
    return removed


def resolve_pending(layout: Layout, state: dict, log=lambda s: None) -> dict | None:
    """A `pending` marker while we hold the lock was left by a flash that did not finish
    (killed, power cut): its release was never confirmed, so `current` returns to the release
    that ran before it. Returns what was done, or None."""
    pending = state["pending"]
    if not pending:
        return None
    rid, back = pending["release"], pending.get("previous")
    if back is not None and not (layout.releases / back).is_dir():
        back = None
    if back != rid:
        _switch(layout, back)
        state["history"] = [h for h in state["history"] if h != rid]
    state["pending"], state["good"] = None, back
    _event(state, "pending-resolved", release=rid, current=back)
    layout.write_state(state)
    _say(log, f"release {rid} was left pending by a flash that did not finish; "
              f"current is {back or '(none)'} again")
    return {"pending": rid, "current": back}


def flash(bundle: Path, root: Path, key: Path | None = None, keep: int = 3,
          health_check: Callable[[Path], tuple[bool, str]] | None = default_health_check,
          log: Callable[[str], None] = lambda s: None, allow_unsigned: bool = False,
          allow_downgrade: bool = False, threads: int = 1, systemctl: str | None = "auto"
          ) -> dict:
    """Install `bundle` under `root` and make it current; returns the flash report. The
    bundle must verify against `<root>/etc/proteus-edge/trusted` (or `key`, which replaces the
    store for this flash); `health_check` (default: the selftest with `threads`) runs on the
    switched release; `systemctl` "auto" restarts the service when root is / and the unit is
    installed (None: never; a path: that systemctl). Raises FlashRolledBack when the release
    was switched and then rolled back, UserError when nothing was switched."""
    bundle, layout = Path(bundle), Layout(Path(root))
    if not bundle.exists():
        raise UserError(f"bundle {bundle} does not exist")
    if keep < 1:
        raise UserError("--keep must be at least 1")
    t0 = time.monotonic()
    trust = trust_source(layout.trust.directory, key)
    health_check = _bind_health(health_check, threads, trust, allow_unsigned)
    report: dict = {"bundle": str(bundle), "root": str(layout.root)}
    with _locked(layout), _Signals() as signals:
        try:
            return _flash(bundle, layout, report, signals, trust, allow_unsigned,
                          allow_downgrade, health_check, systemctl, keep, t0, log)
        except FlashInterrupted as exc:     # between the steps that undo themselves
            raise UserError(f"interrupted by {exc}; current is "
                            f"{layout.current_release() or '(none)'}") from None


def _flash(bundle, layout, report, signals, trust, allow_unsigned, allow_downgrade,
           health_check, systemctl, keep, t0, log) -> dict:
    """flash()'s steps, under its lock and signal handlers."""
    report["stale_staging_removed"] = _clean_staging(layout)
    state = layout.state()
    report["pending_resolved"] = resolve_pending(layout, state, log)
    previous = layout.current_release()
    report["previous"] = previous
    layout.releases.mkdir(parents=True, exist_ok=True)
    layout.staging.mkdir(parents=True, exist_ok=True)
    # The incoming bundle is always unpacked and verified, even when its id is installed
    # already: the id comes from the verified manifest, never from the bundle as given.
    stage = layout.staging / f"incoming.{os.getpid()}"
    untouched = f"; the running release {previous or '(none)'} is untouched"
    try:
        _say(log, f"copying {bundle} -> {stage}")
        unpack_bundle(bundle, stage)
        _phase("copied", log)
        _say(log, "verifying checksums and signature")
        verified = load_bundle(stage, trust, allow_unsigned)
        _phase("verified", log)
        if verified.release < state["highest_release"] and not allow_downgrade:
            raise UserError(f"{bundle} is release {verified.release}, older than release "
                            f"{state['highest_release']} this robot has run: refused as a "
                            f"downgrade (pass --allow-downgrade to install it, or use "
                            f"`flash --rollback` to return to the previous release)")
    except OSError as exc:
        shutil.rmtree(stage, ignore_errors=True)
        why = "no space left on device" if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) \
            else exc.strerror or str(exc)
        raise UserError(f"copying the bundle failed ({why}){untouched}") from None
    except UserError as exc:
        shutil.rmtree(stage, ignore_errors=True)
        # Name the user's bundle, not our staging copy, in the message.
        raise UserError(str(exc).replace(str(stage), str(bundle)) + untouched) from None
    except FlashInterrupted as exc:
        shutil.rmtree(stage, ignore_errors=True)
        raise UserError(f"interrupted by {exc}{untouched}") from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    rid = verified.id
    report.update(release=rid, release_number=verified.release, trust=verified.trust,
                  downgrade=verified.release < state["highest_release"])
    final = layout.releases / rid
    installed_now = not final.is_dir()
    try:
        service = _service(layout.root, systemctl)
        if installed_now:
            os.rename(stage, final)
            fsync_dir(layout.releases)
        else:
            shutil.rmtree(stage)
            _say(log, f"release {rid} already installed; verifying the installed copy too")
            try:
                load_bundle(final, trust, allow_unsigned)
            except UserError as exc:
                raise UserError(f"{exc}; the installed copy of release {rid} is damaged, "
                                f"nothing was switched") from None
        _phase("installed", log)
        with signals.held():
            state["pending"] = {"release": rid, "previous": previous}
            layout.write_state(state)
        _phase("pending", log)
        with signals.held():
            _switch(layout, rid)
            state["history"] = [h for h in state["history"] if h != rid] + [rid]
            layout.write_state(state)
    except FlashInterrupted as exc:
        # Before the switch, or the switch done: `pending` says which, and undoing it
        # here is what the next boot would do.
        with signals.held(reraise=False):
            if state["pending"]:
                resolve_pending(layout, state)
        raise UserError(f"interrupted by {exc}{untouched}") from None
    report["switched"] = True

    def undo(reason: str) -> FlashRolledBack:
        """Back to `previous`, before flash exits; the report says why."""
        with signals.held(reraise=False):
            back = previous if previous != rid else rid
            _switch(layout, back)
            if previous != rid:
                state["history"] = [h for h in state["history"] if h != rid]
                if installed_now:
                    shutil.rmtree(final, ignore_errors=True)
            state["pending"] = None
            _event(state, "rolled-back", release=rid, current=back, why=reason)
            layout.write_state(state)
            if service and back is not None:
                report["service"] = restart_service(service)[1]
            report.update(rolled_back=previous != rid, current=back,
                          seconds=round(time.monotonic() - t0, 3))
            if previous == rid:
                return FlashRolledBack(f"{reason}; it is the running release, nothing to "
                                       f"roll back to", report)
            return FlashRolledBack(f"{reason}; rolled back to {previous or '(no release)'}",
                                   report)

    checked = f"health check of release {rid} failed"
    try:
        _phase("switched", log)
        _phase("health", log)
        if health_check is not None:
            _say(log, f"health check of release {rid}")
            ok, message = health_check(layout.current)
            report["health_check"] = {"ok": ok, "message": message}
            if not ok:
                raise undo(f"{checked} ({message})")
        if service:
            _say(log, f"restarting {UNIT}")
            ok, report["service"] = restart_service(service)
            if not ok:
                raise undo(f"release {rid}: {report['service']}")
        else:
            report["service"] = f"not restarted: no systemd unit {UNIT} for {layout.root}"
            _say(log, report["service"])
    except FlashRolledBack:
        raise
    except FlashInterrupted as exc:
        raise undo(f"{checked}: interrupted by {exc}") from None
    except Exception as exc:
        raise undo(f"{checked} ({type(exc).__name__}: {exc})") from None
    try:
        with signals.held():
            state["pending"], state["good"] = None, rid
            state["highest_release"] = max(state["highest_release"], verified.release)
            _event(state, "flashed", release=rid, release_number=verified.release,
                   previous=previous, **({"downgrade": True} if report["downgrade"] else {}),
                   **({"unsigned": True} if verified.unsigned_allowed else {}),
                   **({"key": verified.trusted_key.name} if verified.trusted_key else {}))
            layout.write_state(state)
        _phase("committed", log)
        report["pruned"] = _prune(layout, state, keep)
    except FlashInterrupted as exc:
        raise UserError(f"interrupted by {exc} after release {rid} passed its checks; "
                        f"it stays current") from None
    report.update(rolled_back=False, current=rid, seconds=round(time.monotonic() - t0, 3))
    return report


def rollback(root: Path, key: Path | None = None, allow_unsigned: bool = False,
             health_check: Callable[[Path], tuple[bool, str]] | None = default_health_check,
             threads: int = 1, systemctl: str | None = "auto",
             log: Callable[[str], None] = lambda s: None) -> dict:
    """Return `current` to the release flashed before it, once that release verifies (its
    checksums, and its signature against the trust store or `key`) and passes the health check
    run on it before the switch. The explicit way back: never refused as a downgrade, and
    recorded in state.json's events. A `pending` release (an unfinished flash) is itself
    rolled back."""
    layout = Layout(Path(root))
    trust = trust_source(layout.trust.directory, key)
    health_check = _bind_health(health_check, threads, trust, allow_unsigned)
    with _locked(layout), _Signals() as signals:
        try:
            state = layout.state()
            current = layout.current_release()
            report = {"root": str(layout.root), "previous": current}
            resolved = resolve_pending(layout, state, log)
            if resolved:
                return {**report, "current": resolved["current"], "rolled_back": True,
                        "pending_resolved": resolved}
            history = state["history"]
            if current is None or current not in history or history.index(current) == 0:
                raise UserError(f"no previous release to roll back to under {layout.base}")
            target = history[history.index(current) - 1]
            if not (layout.releases / target).is_dir():
                raise UserError(f"previous release {target} is no longer on disk")
            stays = f"; rollback refused, release {current} stays current"
            try:
                verified = load_bundle(layout.releases / target, trust, allow_unsigned)
            except UserError as exc:
                raise UserError(f"{exc}{stays}") from None
            report["trust"] = verified.trust
            if health_check is not None:
                _say(log, f"health check of release {target} before switching")
                ok, message = health_check(layout.releases / target)
                report["health_check"] = {"ok": ok, "message": message}
                if not ok:
                    raise UserError(f"health check of release {target} failed "
                                    f"({message}){stays}")
            with signals.held():
                _switch(layout, target)
                # The target becomes the newest entry, so a second rollback toggles back.
                state["history"] = [h for h in history if h not in (current, target)] + \
                    [current, target]
                state["good"] = target
                _event(state, "rollback", release=target, release_number=verified.release,
                       previous=current)
                layout.write_state(state)
            service = _service(layout.root, systemctl)
            if service:
                ok, report["service"] = restart_service(service)
                if not ok:
                    with signals.held(reraise=False):
                        _switch(layout, current)
                        state["good"] = current
                        _event(state, "rollback-undone", release=target, current=current,
                               why=report["service"])
                        layout.write_state(state)
                        restart_service(service)
                    raise UserError(f"{report['service']}{stays}")
            else:
                report["service"] = f"not restarted: no systemd unit {UNIT} for {layout.root}"
            return {**report, "current": target, "rolled_back": True}
        except FlashInterrupted as exc:
            raise UserError(f"interrupted by {exc}; current is "
                            f"{layout.current_release() or '(none)'}") from None


def boot_check(layout: Layout, trust, allow_unsigned: bool = False) -> dict:
    """What the service runs, decided before it starts the runtime: `current`, unless it was
    left pending by a flash that did not finish or fails to verify (files, signature against
    `trust`, model contract); then the last good release (else the newest in the history that
    verifies). Where it may (the layout writable and no flash running), `current` is switched
    back and the marker cleared and recorded; under the service's read-only sandbox the good
    release runs in place and the next flash resolves the marker. Returns the decision."""
    with _lock_if_free(layout) as free:
        state = layout.state()
        current = layout.current_release()
        pending = (state["pending"] or {}).get("release") if free else None
        if pending:
            reason = f"release {pending} was left pending by a flash that did not finish"
        else:
            try:
                load_bundle(layout.current, trust, allow_unsigned, contract=True)
                return {"bundle": str(layout.current), "release": current, "fallback": False}
            except UserError as exc:
                reason = (f"current release {current} is refused ({exc})" if current
                          else f"no current release under {layout.base}")
        bad = pending or current
        chosen = None
        for rid in dict.fromkeys([state["good"], *reversed(state["history"])]):
            if rid is None or rid == bad or not (layout.releases / rid).is_dir():
                continue
            try:
                load_bundle(layout.releases / rid, trust, allow_unsigned, contract=True)
            except UserError:
                continue
            chosen = rid
            break
        if chosen is None:
            raise UserError(f"{reason}, and no other installed release verifies; flash a good "
                            f"one (`proteus-edge flash BUNDLE`)")
        switched = bool(free) and os.access(layout.base, os.W_OK)
        if switched:
            _switch(layout, chosen)
            if pending:
                state["history"] = [h for h in state["history"] if h != pending]
            state["pending"], state["good"] = None, chosen
            _event(state, "boot-fallback", release=chosen, refused=bad, why=reason)
            layout.write_state(state)
        message = f"{reason}; running the last good release {chosen} instead" + (
            "" if switched else f" (current left as it is: {layout.base} is read-only here)")
        return {"bundle": str(layout.current if switched else layout.releases / chosen),
                "release": chosen, "fallback": True, "refused": bad, "reason": reason,
                "switched": switched, "message": message}


class FlashRolledBack(UserError):
    """The new release failed its health check; the previous one is running again."""

    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report

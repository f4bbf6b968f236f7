"""Flash a bundle onto a robot: install, verify, switch atomically, health-check, roll back.

On the device (or under --root in tests):

    <root>/opt/proteus-edge/releases/<bundle-id>/   one verified bundle per release
    <root>/opt/proteus-edge/current -> releases/<bundle-id>   switched with a rename, never
                                                   a delete-then-create
    <root>/opt/proteus-edge/state.json            release history, newest last
    <root>/opt/proteus-edge/.staging/             copies in progress (removed on failure or
                                                   by the next flash after a kill)

A robot may lose power at any instant; at every instant `current` points to a complete,
verified release, because the new release is only renamed into place after its checks pass and
the switch is a single rename of a symlink. The incoming bundle, a directory or a .tar, is
read under the bundle rules of core/bundle.py (unpack_bundle) and always verified, also when its
release is installed already; the release id is that of the verified manifest.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from proteus_edge.core.bundle import fsync_dir, load_bundle, unpack_bundle
from proteus_edge.core.errors import UserError

APP_DIR = Path("opt/proteus-edge")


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

    def current_release(self) -> str | None:
        try:
            return Path(os.readlink(self.current)).name
        except FileNotFoundError:
            return None

    def history(self) -> list[str]:
        try:
            return json.loads(self.state_file.read_text())["history"]
        except FileNotFoundError:
            return []

    def write_history(self, history: list[str]) -> None:
        _atomic_write(self.state_file, json.dumps({"history": history}, indent=2) + "\n")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


@contextmanager
def _locked(layout: Layout):
    """One flash at a time per root (a second one waits)."""
    layout.base.mkdir(parents=True, exist_ok=True)
    with open(layout.base / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        yield


def default_health_check(release: Path, threads: int = 1) -> tuple[bool, str]:
    """Run `proteus-edge selftest` on the switched release, as the robot would at boot, with
    the ONNX Runtime threads its runtime uses (the latency budget holds for those)."""
    cmd = [sys.executable, "-m", "proteus_edge", "selftest", "--bundle", str(release),
           "--threads", str(threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    text = proc.stdout if proc.returncode == 0 else proc.stderr
    lines = (text.strip() or proc.stdout.strip() or proc.stderr.strip() or "no output").splitlines()
    return proc.returncode == 0, lines[-1]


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


def _prune(layout: Layout, keep: int) -> list[str]:
    """Keep the newest `keep` releases of the history, never the current one."""
    history = layout.history()
    current = layout.current_release()
    keep_ids = set(history[-keep:]) | {current}
    removed = []
    for p in sorted(layout.releases.iterdir()):
        if p.name not in keep_ids:
            shutil.rmtree(p)
            removed.append(p.name)
    layout.write_history([h for h in history if h not in removed])
    return removed


def flash(bundle: Path, root: Path, key: Path | None = None, keep: int = 3,
          health_check: Callable[[Path], tuple[bool, str]] | None = default_health_check,
          log: Callable[[str], None] = lambda s: None) -> dict:
    bundle, layout = Path(bundle), Layout(Path(root))
    if not bundle.exists():
        raise UserError(f"bundle {bundle} does not exist")
    if keep < 1:
        raise UserError("--keep must be at least 1")
    t0 = time.monotonic()
    report: dict = {"bundle": str(bundle), "root": str(layout.root)}
    with _locked(layout):
        report["stale_staging_removed"] = _clean_staging(layout)
        previous = layout.current_release()
        report["previous"] = previous
        layout.releases.mkdir(parents=True, exist_ok=True)
        layout.staging.mkdir(parents=True, exist_ok=True)
        # The incoming bundle is always unpacked and verified, even when its id is installed
        # already: the id comes from the verified manifest, never from the bundle as given.
        stage = layout.staging / f"incoming.{os.getpid()}"
        try:
            log(f"copying {bundle} -> {stage}")
            unpack_bundle(bundle, stage)
            log("verifying checksums and signature")
            rid = load_bundle(stage, key=key).id
        except OSError as exc:
            shutil.rmtree(stage, ignore_errors=True)
            why = "no space left on device" if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) \
                else exc.strerror or str(exc)
            raise UserError(f"copying the bundle failed ({why}); the running release "
                            f"{previous or '(none)'} is untouched") from None
        except UserError as exc:
            shutil.rmtree(stage, ignore_errors=True)
            # Name the user's bundle, not our staging copy, in the message.
            raise UserError(str(exc).replace(str(stage), str(bundle))
                            + f"; the running release {previous or '(none)'} is untouched") from None
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        report["release"] = rid
        final = layout.releases / rid
        installed_now = not final.is_dir()
        if installed_now:
            os.rename(stage, final)
            fsync_dir(layout.releases)
        else:
            shutil.rmtree(stage)
            log(f"release {rid} already installed; verifying the installed copy too")
            try:
                load_bundle(final, key=key)
            except UserError as exc:
                raise UserError(f"{exc}; the installed copy of release {rid} is damaged, "
                                f"nothing was switched") from None
        _switch(layout, rid)
        history = [h for h in layout.history() if h != rid] + [rid]
        layout.write_history(history)
        report["switched"] = True
        if health_check is not None:
            ok, message = health_check(layout.current)
            report["health_check"] = {"ok": ok, "message": message}
            if not ok and previous != rid:
                _switch(layout, previous)
                layout.write_history([h for h in history if h != rid])
                if installed_now:
                    shutil.rmtree(final, ignore_errors=True)
                report.update(rolled_back=True, current=previous,
                              seconds=round(time.monotonic() - t0, 3))
                raise FlashRolledBack(f"health check of release {rid} failed ({message}); "
                                      f"rolled back to {previous or '(no release)'}", report)
            if not ok:
                raise FlashRolledBack(f"health check of the running release {rid} failed "
                                      f"({message}); nothing to roll back to", report)
        report["pruned"] = _prune(layout, keep)
        report.update(rolled_back=False, current=rid, seconds=round(time.monotonic() - t0, 3))
    return report


def rollback(root: Path) -> dict:
    """Return `current` to the release flashed before it."""
    layout = Layout(Path(root))
    with _locked(layout):
        history, current = layout.history(), layout.current_release()
        if current is None or current not in history or history.index(current) == 0:
            raise UserError(f"no previous release to roll back to under {layout.base}")
        target = history[history.index(current) - 1]
        if not (layout.releases / target).is_dir():
            raise UserError(f"previous release {target} is no longer on disk")
        _switch(layout, target)
        # The target becomes the newest entry, so a second rollback toggles back.
        layout.write_history([h for h in history if h not in (current, target)] + [current, target])
        return {"root": str(layout.root), "previous": current, "current": target,
                "rolled_back": True}


class FlashRolledBack(UserError):
    """The new release failed its health check; the previous one is running again."""

    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report

"""Machine-readable JSON reports and rich progress bars shared by every command, and the
machine and commit a benchmark's figures were measured on."""
from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterable, Iterator, TypeVar

T = TypeVar("T")


def _jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays and Paths; NaN/inf become null so the JSON stays valid."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | os.PathLike | None, data: dict) -> None:
    """Write a report atomically (tmp + rename) so a reader never sees half a file."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(data), indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def read_json(path: str | os.PathLike, what: str) -> Any:
    """A JSON file's content; a missing or unreadable file is a one-line UserError naming
    `what` it should have been."""
    from proteus_edge.core.errors import UserError

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{what} {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{what} {path} is not readable JSON ({exc})") from None


class ProgressBar:
    """A rich progress bar on stderr, the one every command shows:

        with ProgressBar("encoding", total=n) as bar:
            bar.advance()

    `status=True` adds a column of free text (`bar.update(status=...)`). A stderr that is not a
    terminal gets the final line only; PROTEUS_NO_PROGRESS=1 turns the bar off."""

    def __init__(self, description: str = "", total: int | None = None, status: bool = False):
        self.description, self.total, self.status = description, total, status
        self._bar = self._task = None

    def __enter__(self) -> "ProgressBar":
        if os.environ.get("PROTEUS_NO_PROGRESS") == "1":
            return self
        # rich is imported here, not at the top: the part CLIs import this module for
        # write_json, and `proteus-edge --help` should not pay for rich.
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), TimeRemainingColumn()]
        if self.status:
            columns.append(TextColumn("{task.fields[status]}"))
        self._bar = Progress(*columns, console=Console(file=sys.stderr))
        self._bar.start()
        self._task = self._bar.add_task(self.description, total=self.total, status="")
        return self

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.advance(self._task, n)

    def update(self, completed: int | None = None, status: str | None = None) -> None:
        if self._bar is not None:
            fields = {} if status is None else {"status": status}
            self._bar.update(self._task, completed=completed, **fields)

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.stop()
        return False


def progress(items: Iterable[T], total: int | None = None, description: str = "") -> Iterator[T]:
    """Iterate with a ProgressBar; it advances when the next item is asked for (so a consumer's
    work on an item counts before the bar moves)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with ProgressBar(description, total) as bar:
        for item in items:
            yield item
            bar.advance()


# ------------------------------------------------------------------------ the machine
# The CPU flags the runtime's speed turns on: SIMD width, and the int8 dot products (VNNI,
# AMX; asimddp on ARM) that decide ONNX Runtime's int8 kernel (core/ort_session.py).
SPEED_FLAGS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512_vnni",
               "avx_vnni", "avx512_bf16", "amx_int8", "amx_bf16", "asimd", "asimddp", "sve")


def cpu_info(path: Path = Path("/proc/cpuinfo")) -> dict:
    """The first CPU's model name and speed flags (the kernel's view, Linux, less any flags
    bench/hide_avx512.py hides from this process, listed in `hidden_flags`), and whether the
    runtime asks ONNX Runtime for its exact int8 kernels on it by default (for a model not
    known to have 7-bit weights: core/ort_session.py)."""
    from proteus_edge.core.ort_session import cpu_flags, int8_pairs_saturate

    model = None
    try:
        for line in Path(path).read_text().splitlines():
            key, _, val = (part.strip() for part in line.partition(":"))
            # x86 names the CPU "model name"; ARM kernels "Model" or "Hardware"
            if key in ("model name", "Model", "Hardware"):
                model = val
                break
    except OSError:
        pass
    model, flags = model or platform.processor() or platform.machine(), cpu_flags(path) or set()
    hidden = (cpu_flags(path, less_hidden=False) or set()) - flags
    return {"model": model, "machine": platform.machine(), "cores": os.cpu_count(),
            "avx2": "avx2" in flags, "avx512_vnni": "avx512_vnni" in flags,
            "flags": [f for f in SPEED_FLAGS if f in flags],
            "hidden_flags": [f for f in SPEED_FLAGS if f in hidden],
            "int8_exact_kernels": int8_pairs_saturate(path)}


def git_commit(repo: Path = Path(__file__).resolve().parents[1]) -> dict:
    """HEAD of the checkout at `repo` and whether tracked files differ from it (None where git
    cannot tell, e.g. an installed package)."""
    def git(*args):
        try:
            r = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                               timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    head = git("rev-parse", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": head, "dirty": None if dirty is None else bool(dirty)}

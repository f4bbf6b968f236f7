"""Machine-readable JSON reports and rich progress bars shared by every command."""
from __future__ import annotations

import json
import math
import os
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

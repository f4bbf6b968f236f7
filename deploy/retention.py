"""Log retention on the device: MCAP logs rotate by size and time (the logger asks
`needs_rotation`), and the oldest are removed when their total grows too large or free space
falls under a threshold. The file being written is never touched."""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RetentionPolicy:
    rotate_bytes: int = 256 << 20
    rotate_s: float = 3600.0
    max_total_bytes: int = 8 << 30
    min_free_bytes: int = 1 << 30

    @classmethod
    def from_config(cls, logs: dict) -> "RetentionPolicy":
        mb = 1 << 20
        return cls(int(logs.get("rotate_mb", 256) * mb), float(logs.get("rotate_s", 3600)),
                   int(logs.get("max_total_mb", 8192) * mb), int(logs.get("min_free_mb", 1024) * mb))

    def needs_rotation(self, size_bytes: int, age_s: float) -> bool:
        return size_bytes >= self.rotate_bytes or age_s >= self.rotate_s


def enforce(directory: Path, policy: RetentionPolicy, active: Path | None = None,
            free_bytes=lambda d: shutil.disk_usage(d).free) -> list[Path]:
    """Delete the oldest finished logs until the total and free-space limits hold.
    Returns the removed files, oldest first."""
    directory = Path(directory)
    active = Path(active).resolve() if active else None
    logs = sorted((p for p in directory.glob("*.mcap") if p.resolve() != active),
                  key=lambda p: (p.stat().st_mtime, p.name))
    total = sum(p.stat().st_size for p in directory.glob("*.mcap"))
    removed = []
    for p in logs:
        if total <= policy.max_total_bytes and free_bytes(directory) >= policy.min_free_bytes:
            break
        size = p.stat().st_size
        os.remove(p)
        total -= size
        removed.append(p)
    return removed

"""The map's stage-2 features on the device, read from their uncompressed .npy one row per frame.

A frame needs one row (its reference's feature). Memory-mapping the file would do that too, but
every page a frame faults in stays mapped, with the kernel's fault-around pages beside it: on
a 108k-crop map (830 MB of float16 features) the process's resident memory grew by ~70 KB a
frame, 33 MB to 575 MB over 10,000 random rows. A positioned read (pread) into one buffer
goes through the page cache and leaves the process's memory where it was (7 us a row).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from proteus_edge.core.errors import UserError

_PREADV = hasattr(os, "preadv")     # into the row buffer, no allocation (not on every platform)


class FeatureRows:
    """Rows of a C-ordered 2-D .npy, read on demand. `rows[i]` returns the row in a buffer that
    the next read overwrites: copy it (or widen it into an input tensor) before reading again."""

    def __init__(self, path: Path):
        self.path, self._fd = Path(path), None
        try:
            header = np.load(self.path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise UserError(f"{self.path}: cannot read the map features ({exc})") from None
        if header.ndim != 2 or not header.flags.c_contiguous or \
                header.dtype not in (np.float16, np.float32):
            raise UserError(f"{self.path}: map features must be a C-ordered float16 or float32 "
                            f"[M, F] array, not {header.dtype} {header.shape}; re-export the "
                            "bundle")
        self.shape, self.dtype, self.ndim = header.shape, header.dtype, 2
        self._offset = header.offset
        del header                  # the header was all the memory map was for
        self._row = np.empty(self.shape[1], self.dtype)
        self._fd = os.open(self.path, os.O_RDONLY)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, i) -> np.ndarray:
        i = int(i)
        if not 0 <= i < self.shape[0]:
            raise IndexError(f"map feature row {i} of {self.shape[0]}")
        at = self._offset + i * self._row.nbytes
        if _PREADV:
            got = os.preadv(self._fd, [self._row], at)
        else:                           # a platform without preadv
            data = os.pread(self._fd, self._row.nbytes, at)
            got = len(data)
            if got == self._row.nbytes:
                self._row[:] = np.frombuffer(data, self.dtype)
        if got != self._row.nbytes:
            raise UserError(f"{self.path}: the file ends inside feature row {i}; re-export "
                            "the bundle")
        return self._row

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self):
        self.close()

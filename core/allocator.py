"""glibc allocation policy for processes that allocate and free the same large numpy / torch
temporaries again and again (a sim render worker per frame, a fine-tuning step per batch).

glibc serves blocks over 128 KiB with mmap and hands them back with munmap at once, so every
temporary faults in fresh zeroed pages: measured at about a tenth of a render worker's CPU and
0.9 s of system time per 2.5 s fine-tuning step. Keeping freed memory for reuse removes that.
Allocation policy only: results are unchanged."""
from __future__ import annotations

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3


def keep_freed_memory(limit: int = 1 << 30, top_pad: int = 0) -> bool:
    """Serve blocks up to `limit` bytes from the heap and keep up to `limit` freed bytes
    (plus `top_pad` extra when the heap grows). Returns whether it took effect (False off
    glibc)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        ok = bool(libc.mallopt(M_MMAP_THRESHOLD, limit)) and \
            bool(libc.mallopt(M_TRIM_THRESHOLD, limit))
        if top_pad:
            ok = bool(libc.mallopt(M_TOP_PAD, top_pad)) and ok
        return ok
    except (OSError, AttributeError):
        return False

"""Two pseudo-terminals joined back to back, like a null-modem cable between two USB-serial
adapters: what a program writes to one end's tty, the program on the other end reads. Used by
the demo and the tests so the serial path runs through pyserial on real ttys."""
from __future__ import annotations

import os
import select
import threading
import tty


class NullModem:
    def __init__(self):
        self._fds = []
        self._masters, self.paths = [], []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)            # no echo, no newline translation: bytes as they are
            self._fds += [master, slave]
            self._masters.append(master)
            self.paths.append(os.ttyname(slave))
        self.bytes_forwarded = [0, 0]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="null-modem", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        a, b = self._masters
        peer = {a: b, b: a}
        while not self._stop.is_set():
            ready, _, _ = select.select([a, b], [], [], 0.1)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:          # no process holds the other end yet
                    continue
                os.write(peer[fd], data)
                self.bytes_forwarded[0 if fd == a else 1] += len(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        for fd in self._fds:
            os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

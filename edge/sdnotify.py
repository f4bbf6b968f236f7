"""systemd's notify protocol (READY, WATCHDOG, STATUS, STOPPING) without libsystemd: one
datagram to $NOTIFY_SOCKET. Outside systemd (no NOTIFY_SOCKET) every call is a no-op."""
from __future__ import annotations

import os
import socket
import time


class Notifier:
    def __init__(self, address: str | None = None):
        address = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        if address.startswith("@"):          # abstract namespace socket
            address = "\0" + address[1:]
        self.address = address or None
        self.sock = None
        if self.address:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec = os.environ.get("WATCHDOG_USEC")
        # Ping every quarter period: sd_watchdog_enabled(3) asks for at least every half, and
        # the loop only comes round every 0.2 s, so a quarter keeps pings well inside it.
        self.watchdog_interval_s = int(usec) / 4e6 if usec and usec.isdigit() else None
        self._last_ping = 0.0

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def send(self, *fields: str) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendto("\n".join(fields).encode(), self.address)
            return True
        except OSError:  # systemd gone or socket full: never fatal for the localizer
            return False

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        """Call from the main loop each iteration; sends at most once per half period."""
        now = time.monotonic()
        if self.watchdog_interval_s is not None and now - self._last_ping < self.watchdog_interval_s:
            return False
        self._last_ping = now
        return self.send("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

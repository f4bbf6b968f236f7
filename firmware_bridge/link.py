"""A serial port that speaks the protocol: open a pyserial URL, send messages, poll decoded ones.

The edge runtime may use this or write `protocol.encode()` frames to its own port; `proteus-edge
listen` uses it from the controller's side.
"""
from __future__ import annotations

import serial

from proteus_edge.core.errors import UserError
from proteus_edge.firmware_bridge.protocol import Encoder, Message, StreamDecoder

DEFAULT_BAUD = 115200


def parse_serial_url(url: str, baud: int | None = None) -> tuple[str, int]:
    """'/dev/ttyUSB0@115200' -> ('/dev/ttyUSB0', 115200): a device path or a pyserial URL
    (loop://, socket://host:port, ...) with an optional @BAUD suffix, which wins over `baud`
    (default DEFAULT_BAUD). A suffix that is not a positive whole number is an error, not part
    of the port's name."""
    url = url.strip()
    head, sep, tail = url.rpartition("@")
    if sep:
        try:
            baud = int(tail)
        except ValueError:
            raise UserError(f"serial URL {url!r}: baud rate {tail!r} is not a number "
                            "(e.g. /dev/ttyUSB0@115200)") from None
        url = head
    if not url:
        raise UserError("empty serial URL: give e.g. /dev/ttyUSB0@115200, /dev/pts/3 or loop://")
    baud = DEFAULT_BAUD if baud is None else int(baud)
    if baud <= 0:
        raise UserError(f"serial URL {url!r}: baud rate must be positive, got {baud}")
    return url, baud


def open_serial(url: str, baud: int | None = None, timeout: float = 0.05):
    """Open a pyserial URL (a device path, loop://, socket://host:port, ...) non-blocking-ish."""
    port_url, baudrate = parse_serial_url(url, baud)
    try:
        return serial.serial_for_url(port_url, baudrate=baudrate, timeout=timeout,
                                     write_timeout=1.0)
    except (serial.SerialException, ValueError, OSError) as exc:
        raise UserError(f"cannot open serial port {port_url!r}: {exc}") from None


class Link:
    """One end of the cable. Every frame it sends gets the next sequence number."""

    def __init__(self, port, first_seq: int = 0):
        self.port = port
        self.encoder = Encoder(first_seq)
        self.decoder = StreamDecoder()
        self.frames_sent = 0
        self.bytes_sent = 0

    def send(self, msg: Message) -> int:
        """Write one frame; returns its seq (also set on msg.seq)."""
        frame = self.encoder.encode(msg)
        self.port.write(frame)
        self.port.flush()
        self.frames_sent += 1
        self.bytes_sent += len(frame)
        return msg.seq

    def read_raw(self) -> bytes:
        """Whatever has arrived, waiting at most the port timeout for the first byte."""
        return self.port.read(max(1, self.port.in_waiting))

    def poll(self) -> list[Message]:
        return self.decoder.feed(self.read_raw())

    def close(self) -> None:
        self.port.close()

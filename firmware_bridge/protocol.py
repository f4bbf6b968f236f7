"""The proteus-edge serial wire protocol, version 1.0: messages, encoder and streaming decoder.

Spec: PROTOCOL.md beside this file. The C library in c/ implements the same bytes; the golden
vectors (golden.py) keep the two byte-identical.

Wire frame:  0x00 COBS( header | payload | crc16 ) 0x00
  header   version u8 (major << 4 | minor), type u8, seq u16 LE, payload length u8
  crc16    CRC-16/CCITT-FALSE over header and payload, LE
"""
from __future__ import annotations

import binascii
import enum
import math
import struct
from dataclasses import dataclass, field, fields
from typing import ClassVar, Union

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
VERSION_BYTE = (PROTOCOL_MAJOR << 4) | PROTOCOL_MINOR
HEADER_SIZE = 5
CRC_SIZE = 2
MAX_PAYLOAD = 255                                   # the length field is one byte
MAX_RAW = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE      # 262
MAX_ENCODED = MAX_RAW + MAX_RAW // 254 + 1          # COBS adds at most one byte per 254, +1

DECK_UNKNOWN = 255          # deck byte: no deck known / clear the hint
HEADING_UNKNOWN = 0xFFFF    # heading centi-degrees: no heading
POS_UNKNOWN = -2**31        # x/y millimetres: no position (only with status lost)
VERSION_STR_SIZE = 16       # heartbeat version strings, UTF-8, NUL padded

_HEADER = struct.Struct("<BBHB")
_CRC = struct.Struct("<H")


class MsgType(enum.IntEnum):
    POSE = 0x01
    HEARTBEAT = 0x02
    ACK = 0x03
    RESET_HISTORY = 0x10
    DECK_HINT = 0x11
    SET_RATE = 0x12


class _CodedEnum(str, enum.Enum):
    """A string enum (compares equal to 'ok', 'lost', ...) with a one-byte wire code."""

    def __new__(cls, value: str, code: int):
        obj = str.__new__(cls, value)
        obj._value_ = value
        obj.code = code
        return obj

    def __str__(self) -> str:
        return self.value

    @classmethod
    def from_code(cls, code: int):
        for member in cls:
            if member.code == code:
                return member
        return None


class Status(_CodedEnum):
    OK = ("ok", 0)
    COARSE = ("coarse", 1)      # stage-1 position only (history not full yet)
    LOST = ("lost", 2)          # x, y are the last known position or unknown


class State(_CodedEnum):
    STARTING = ("starting", 0)
    TRACKING = ("tracking", 1)
    LOST = ("lost", 2)
    DEGRADED = ("degraded", 3)  # running, but frames are being dropped (camera gap, overload)
    PAUSED = ("paused", 4)      # pose rate set to 0 by the controller
    ERROR = ("error", 5)
    UNKNOWN = ("unknown", 255)  # a code this decoder does not know (newer sender)


class AckResult(_CodedEnum):
    OK = ("ok", 0)
    REJECTED = ("rejected", 1)        # understood, but the value is out of range / not now
    UNSUPPORTED = ("unsupported", 2)  # this edge build does not implement the command
    UNKNOWN = ("unknown", 255)


class FrameError(ValueError):
    """A frame that cannot be accepted; `kind` names the counter it goes to."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


# ---------------------------------------------------------------- messages

def _enum(cls, value):
    return value if isinstance(value, cls) else cls(value)


@dataclass
class Pose:
    """One position estimate, edge -> controller. x, y: metres, ship frame (deck offset applied).
    heading_deg: clockwise seen from above from the ship +x axis, [0, 360), None when unknown."""

    TYPE: ClassVar[MsgType] = MsgType.POSE
    _FMT: ClassVar[struct.Struct] = struct.Struct("<QiiBHBBH")

    t_us: int
    x: float
    y: float
    deck: int | None
    heading_deg: float | None = None
    confidence: float = 1.0
    status: Status = Status.OK
    latency_ms: float = 0.0
    seq: int | None = field(default=None, compare=False)

    def __post_init__(self):
        self.status = _enum(Status, self.status)

    def _pack(self) -> bytes:
        t_us = int(self.t_us)
        if not 0 <= t_us < 2**64:
            raise ValueError(f"t_us out of range: {self.t_us}")
        c = float(self.confidence)
        conf = 0 if math.isnan(c) else round(min(max(c, 0.0), 1.0) * 255)
        if self.heading_deg is None or not math.isfinite(self.heading_deg):
            heading = HEADING_UNKNOWN
        else:
            heading = round((float(self.heading_deg) % 360.0) * 100) % 36000
        lat = self.latency_ms
        lat = 0 if lat is None or math.isnan(lat) else min(max(round(lat), 0), 0xFFFF)
        return self._FMT.pack(t_us, _mm(self.x, "x"), _mm(self.y, "y"), _deck_byte(self.deck),
                              heading, conf, self.status.code, lat)

    @classmethod
    def _unpack(cls, payload: bytes) -> "Pose":
        t_us, x, y, deck, heading, conf, flags, lat = cls._FMT.unpack_from(payload)
        status = Status.from_code(flags & 0x03)
        if status is None:
            raise FrameError("malformed", "pose status 3 is reserved")
        if heading >= 36000 and heading != HEADING_UNKNOWN:
            raise FrameError("malformed", f"pose heading {heading / 100} deg out of range")
        return cls(t_us=t_us, x=_metres(x), y=_metres(y),
                   deck=None if deck == DECK_UNKNOWN else deck,
                   heading_deg=None if heading == HEADING_UNKNOWN else heading / 100.0,
                   confidence=conf / 255.0, status=status, latency_ms=float(lat))


@dataclass
class Heartbeat:
    """Sent at 1 Hz whatever the localizer state, so a silent link and a lost robot differ."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    _FMT: ClassVar[struct.Struct] = struct.Struct(f"<IB{VERSION_STR_SIZE}s{VERSION_STR_SIZE}s")

    uptime_s: int
    state: State
    software_version: str
    bundle_version: str
    seq: int | None = field(default=None, compare=False)

    def __post_init__(self):
        self.state = _enum(State, self.state)

    def _pack(self) -> bytes:
        uptime = min(max(int(self.uptime_s), 0), 2**32 - 1)
        return self._FMT.pack(uptime, self.state.code, _version_bytes(self.software_version),
                              _version_bytes(self.bundle_version))

    @classmethod
    def _unpack(cls, payload: bytes) -> "Heartbeat":
        uptime, state, sw, bundle = cls._FMT.unpack_from(payload)
        return cls(uptime_s=uptime, state=State.from_code(state) or State.UNKNOWN,
                   software_version=_version_str(sw), bundle_version=_version_str(bundle))


@dataclass
class Ack:
    """Edge -> controller: the answer to one inbound command, matched by its type and seq."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    _FMT: ClassVar[struct.Struct] = struct.Struct("<BHB")

    acked_type: int
    acked_seq: int
    result: AckResult = AckResult.OK
    seq: int | None = field(default=None, compare=False)

    def __post_init__(self):
        self.result = _enum(AckResult, self.result)

    @classmethod
    def for_command(cls, command: "Command", result: AckResult | str = AckResult.OK) -> "Ack":
        if command.seq is None:
            raise ValueError("the command has no seq: acknowledge decoded commands only")
        return cls(acked_type=int(command.TYPE), acked_seq=command.seq, result=result)

    def _pack(self) -> bytes:
        return self._FMT.pack(self.acked_type, self.acked_seq, self.result.code)

    @classmethod
    def _unpack(cls, payload: bytes) -> "Ack":
        acked_type, acked_seq, result = cls._FMT.unpack_from(payload)
        try:
            acked_type = MsgType(acked_type)
        except ValueError:
            pass
        return cls(acked_type=acked_type, acked_seq=acked_seq,
                   result=AckResult.from_code(result) or AckResult.UNKNOWN)


@dataclass
class ResetHistory:
    """Controller -> edge: forget the two-frame history (e.g. after the robot was carried)."""

    TYPE: ClassVar[MsgType] = MsgType.RESET_HISTORY
    _FMT: ClassVar[struct.Struct] = struct.Struct("<")

    seq: int | None = field(default=None, compare=False)

    def _pack(self) -> bytes:
        return b""

    @classmethod
    def _unpack(cls, payload: bytes) -> "ResetHistory":
        return cls()


@dataclass
class DeckHint:
    """Controller -> edge: the robot is on this deck (None clears the hint)."""

    TYPE: ClassVar[MsgType] = MsgType.DECK_HINT
    _FMT: ClassVar[struct.Struct] = struct.Struct("<B")

    deck: int | None
    seq: int | None = field(default=None, compare=False)

    def _pack(self) -> bytes:
        return self._FMT.pack(_deck_byte(self.deck))

    @classmethod
    def _unpack(cls, payload: bytes) -> "DeckHint":
        (deck,) = cls._FMT.unpack_from(payload)
        return cls(deck=None if deck == DECK_UNKNOWN else deck)


@dataclass
class SetRate:
    """Controller -> edge: pose output rate in Hz (0 pauses poses; heartbeats continue)."""

    TYPE: ClassVar[MsgType] = MsgType.SET_RATE
    _FMT: ClassVar[struct.Struct] = struct.Struct("<H")

    hz: float
    seq: int | None = field(default=None, compare=False)

    def _pack(self) -> bytes:
        hz = float(self.hz)
        if not (math.isfinite(hz) and 0 <= hz <= 655.35):
            raise ValueError(f"rate must be 0..655.35 Hz, got {self.hz}")
        return self._FMT.pack(round(hz * 100))

    @classmethod
    def _unpack(cls, payload: bytes) -> "SetRate":
        (chz,) = cls._FMT.unpack_from(payload)
        return cls(hz=chz / 100.0)


Command = Union[ResetHistory, DeckHint, SetRate]
Message = Union[Pose, Heartbeat, Ack, ResetHistory, DeckHint, SetRate]
MESSAGE_CLASSES = {cls.TYPE: cls for cls in (Pose, Heartbeat, Ack, ResetHistory, DeckHint, SetRate)}
COMMAND_TYPES = frozenset({MsgType.RESET_HISTORY, MsgType.DECK_HINT, MsgType.SET_RATE})


def message_to_dict(msg: Message) -> dict:
    """JSON-ready dict: {"type": "pose", "seq": 12, ...fields}."""
    out = {"type": msg.TYPE.name.lower(), "seq": msg.seq}
    for f in fields(msg):
        if f.name != "seq":
            value = getattr(msg, f.name)
            if isinstance(value, enum.Enum):
                value = value.name.lower() if isinstance(value, MsgType) else value.value
            out[f.name] = value
    return out


# ---------------------------------------------------------------- field helpers

def _mm(metres: float, name: str) -> int:
    m = float(metres)
    if not math.isfinite(m):
        return POS_UNKNOWN
    mm = round(m * 1000.0)
    if not POS_UNKNOWN < mm < 2**31:
        raise ValueError(f"{name} = {metres} m is outside the int32 millimetre range")
    return mm


def _metres(mm: int) -> float:
    return math.nan if mm == POS_UNKNOWN else mm / 1000.0


def _deck_byte(deck: int | None) -> int:
    if deck is None:
        return DECK_UNKNOWN
    deck = int(deck)
    if not 0 <= deck < DECK_UNKNOWN:
        raise ValueError(f"deck id must be 0..254 or None, got {deck}")
    return deck


def _version_bytes(text: str) -> bytes:
    raw = str(text).replace("\x00", "").encode("utf-8")[:VERSION_STR_SIZE]
    return raw.decode("utf-8", "ignore").encode("utf-8")  # never cut a character in half


def _version_str(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("utf-8", "replace")


# ---------------------------------------------------------------- framing

def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout); check 0x29B1."""
    return binascii.crc_hqx(data, crc)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the result has no 0x00, one extra byte per 254.
    Canonical form: a full block (0xFF) that ends the data is not followed by a 0x01."""
    out = bytearray()
    chunks = bytes(data).split(b"\x00")
    for i, chunk in enumerate(chunks):
        full_blocks = 0
        while len(chunk) >= 254:
            out.append(0xFF)
            out += chunk[:254]
            chunk = chunk[254:]
            full_blocks += 1
        if not (full_blocks and not chunk and i == len(chunks) - 1):
            out.append(len(chunk) + 1)
            out += chunk
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise FrameError("framing", "COBS block runs past the end of the frame")
        block = data[i + 1:end]
        if 0 in block:
            raise FrameError("framing", "0x00 inside a COBS frame")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode(msg: Message, seq: int) -> bytes:
    """One complete frame on the wire: 0x00, COBS(header | payload | crc), 0x00. The leading
    delimiter ends whatever noise came before, so noise between frames never costs a frame."""
    if not 0 <= seq <= 0xFFFF:
        raise ValueError(f"seq must be 0..65535, got {seq}")
    payload = msg._pack()
    raw = _HEADER.pack(VERSION_BYTE, int(msg.TYPE), seq, len(payload)) + payload
    raw += _CRC.pack(crc16(raw))
    return b"\x00" + cobs_encode(raw) + b"\x00"


class Encoder:
    """Keeps the sender's sequence counter: one counter for every frame this side sends.
    encode() also sets msg.seq, so a sent command can be matched with its Ack."""

    def __init__(self, first_seq: int = 0):
        self.seq = first_seq & 0xFFFF

    def encode(self, msg: Message) -> bytes:
        frame = encode(msg, self.seq)
        msg.seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFF
        return frame


def check_raw(raw: bytes) -> tuple[int, int, int, bytes]:
    """Check length, CRC and version of one COBS-decoded frame; returns (version, type, seq,
    payload). Raises FrameError."""
    if len(raw) < HEADER_SIZE + CRC_SIZE:
        raise FrameError("framing", f"frame of {len(raw)} bytes is shorter than header + CRC")
    if crc16(raw[:-CRC_SIZE]) != _CRC.unpack_from(raw, len(raw) - CRC_SIZE)[0]:
        raise FrameError("crc", "CRC mismatch")
    version, mtype, seq, length = _HEADER.unpack_from(raw)
    if version >> 4 != PROTOCOL_MAJOR:
        raise FrameError("version", f"protocol major version {version >> 4} is not supported")
    if length != len(raw) - HEADER_SIZE - CRC_SIZE:
        raise FrameError("framing", "payload length field disagrees with the frame length")
    return version, mtype, seq, raw[HEADER_SIZE:-CRC_SIZE]


def parse_payload(version: int, mtype: int, seq: int, payload: bytes) -> Message | None:
    """The message of a checked frame; None for an unknown type. Raises FrameError."""
    cls = MESSAGE_CLASSES.get(mtype)
    if cls is None:
        return None
    # A newer minor version may append fields: read ours, ignore the rest.
    if len(payload) != cls._FMT.size and not (
            len(payload) > cls._FMT.size and (version & 0x0F) > PROTOCOL_MINOR):
        raise FrameError("malformed", f"{cls.__name__} payload of {len(payload)} bytes, "
                                      f"expected {cls._FMT.size}")
    msg = cls._unpack(payload)
    msg.seq = seq
    return msg


def decode_frame(encoded: bytes) -> Message | None:
    """Decode one frame, with or without its 0x00 delimiters."""
    encoded = encoded.strip(b"\x00")
    return parse_payload(*check_raw(cobs_decode(encoded)))


# ---------------------------------------------------------------- streaming decoder

COUNTERS = ("frames_ok", "crc_errors", "framing_errors", "version_errors", "unknown_types",
            "malformed", "oversize", "bytes_discarded", "seq_gaps", "bytes_received")
_KIND_COUNTER = {"crc": "crc_errors", "framing": "framing_errors", "version": "version_errors",
                 "malformed": "malformed"}


class StreamDecoder:
    """Feed it bytes as they come off the port, in chunks of any size; get decoded messages.

    Garbage never stops it: whatever precedes a 0x00 is one candidate frame, and a bad one is
    counted and dropped, so the decoder is back in step at the next delimiter. Memory is bounded:
    a run longer than the largest frame is discarded (counted as oversize)."""

    def __init__(self, max_encoded: int = MAX_ENCODED):
        self.max_encoded = max_encoded
        self._buf = bytearray()
        self._discarding = False
        self._last_seq: int | None = None
        for name in COUNTERS:
            setattr(self, name, 0)

    def stats(self) -> dict:
        return {name: getattr(self, name) for name in COUNTERS}

    def feed(self, data: bytes) -> list[Message]:
        out: list[Message] = []
        data = bytes(data)
        self.bytes_received += len(data)
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return out
            if self._buf or self._discarding:
                self._append(data[start:end])
                frame, self._buf = bytes(self._buf), bytearray()
            else:
                frame = data[start:end]
                if len(frame) > self.max_encoded:
                    self._discard(len(frame))
            if self._discarding:
                self._discarding = False
                self.oversize += 1
            elif frame:  # empty frames (0x00 0x00) are allowed as idle fill
                self._frame(frame, out)
            start = end + 1

    def _append(self, chunk: bytes) -> None:
        if self._discarding:
            self.bytes_discarded += len(chunk)
        elif len(self._buf) + len(chunk) > self.max_encoded:
            self._discard(len(self._buf) + len(chunk))
            self._buf = bytearray()
        else:
            self._buf += chunk

    def _discard(self, n: int) -> None:
        self._discarding = True
        self.bytes_discarded += n

    def _frame(self, frame: bytes, out: list) -> None:
        try:
            version, mtype, seq, payload = check_raw(cobs_decode(frame))
            # Any frame of our major version with a good CRC tells where the sender's count is.
            if self._last_seq is not None and seq != (self._last_seq + 1) & 0xFFFF:
                self.seq_gaps += 1
            self._last_seq = seq
            msg = parse_payload(version, mtype, seq, payload)
        except FrameError as exc:
            counter = _KIND_COUNTER[exc.kind]
            setattr(self, counter, getattr(self, counter) + 1)
            self.bytes_discarded += len(frame)
            return
        if msg is None:
            self.unknown_types += 1
            self.bytes_discarded += len(frame)
            return
        self.frames_ok += 1
        out.append(msg)


def frame_size(msg_type: MsgType) -> int:
    """Bytes on the wire for one frame of this type, both delimiters included."""
    raw = HEADER_SIZE + MESSAGE_CLASSES[msg_type]._FMT.size + CRC_SIZE
    return raw + raw // 254 + 1 + 2


FRAME_SIZES = {t.name.lower(): frame_size(t) for t in MsgType}

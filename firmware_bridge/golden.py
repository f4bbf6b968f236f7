"""Golden test vectors: frames made by the Python encoder, committed as a C header that the C
tests decode and re-encode byte-for-byte. Regenerate or check:

    python -m proteus_edge.firmware_bridge.golden --check        # exit 1 if the file is stale
    python -m proteus_edge.firmware_bridge.golden --write
"""
from __future__ import annotations

import argparse
import struct
import sys
from pathlib import Path

from proteus_edge.firmware_bridge import protocol as P

GOLDEN_PATH = Path(__file__).resolve().parent / "c" / "tests" / "golden_vectors.h"


def golden_messages() -> list[tuple[str, P.Message, int]]:
    """(name, message, seq): every type, the edge values of every field, seq wrap-around."""
    return [
        ("pose_ok", P.Pose(1_700_000_123_456, 12.345, -25.5, 1, 271.5, 0.87, "ok", 43), 0),
        ("pose_coarse_no_heading", P.Pose(5_000_000, -3.2, 74.999, 3, None, 0.25, "coarse", 120), 1),
        ("pose_lost_unknown", P.Pose(2**64 - 1, float("nan"), float("nan"), None, None, 0.0,
                                     "lost", 65535), 2),
        ("pose_extremes", P.Pose(0, 2147483.647, -2147483.647, 254, 359.99, 1.0, "ok", 0), 3),
        ("pose_zero_bytes", P.Pose(0, 0.0, 0.0, 0, 0.0, 0.0, "ok", 0), 256),
        ("heartbeat_tracking", P.Heartbeat(3600, "tracking", "0.1.0", "xhz-2024.06-a1b2"), 4),
        ("heartbeat_empty", P.Heartbeat(0, "starting", "", ""), 5),
        ("heartbeat_lost_utf8", P.Heartbeat(2**32 - 1, "lost", "1.2.3+dev", "décks-L0"), 6),
        ("ack_ok", P.Ack(P.MsgType.SET_RATE, 41, "ok"), 7),
        ("ack_rejected", P.Ack(P.MsgType.DECK_HINT, 65535, "rejected"), 8),
        ("ack_unsupported", P.Ack(P.MsgType.RESET_HISTORY, 0, "unsupported"), 9),
        ("reset_history", P.ResetHistory(), 10),
        ("deck_hint_l1", P.DeckHint(1), 11),
        ("deck_hint_clear", P.DeckHint(None), 12),
        ("set_rate_5hz", P.SetRate(5), 13),
        ("set_rate_pause", P.SetRate(0), 14),
        ("set_rate_wrap_seq", P.SetRate(655.35), 65535),
    ]


def raw_frame(version: int, mtype: int, seq: int, payload: bytes, crc_xor: int = 0) -> bytes:
    """A frame built by hand (for the cases the encoder never makes)."""
    raw = struct.pack("<BBHB", version, mtype, seq, len(payload)) + payload
    raw += struct.pack("<H", P.crc16(raw) ^ crc_xor)
    return b"\x00" + P.cobs_encode(raw) + b"\x00"


def rejected_frames() -> list[tuple[str, bytes, str]]:
    """(name, frame, expected C result): frames both decoders must skip, and one they accept."""
    pose = P.Pose(1, 1.0, 2.0, 0)._pack()
    return [
        ("bad_crc", raw_frame(0x10, P.MsgType.POSE, 20, pose, crc_xor=0x0100), "PFB_ERR_CRC"),
        ("major_2", raw_frame(0x20, P.MsgType.POSE, 21, pose), "PFB_ERR_VERSION"),
        ("unknown_type", raw_frame(0x10, 0x7E, 22, b"\x01\x02\x03"), "PFB_ERR_UNKNOWN_TYPE"),
        ("short_pose_same_minor", raw_frame(0x10, P.MsgType.POSE, 23, pose[:-1]),
         "PFB_ERR_MALFORMED"),
        ("long_pose_same_minor", raw_frame(0x10, P.MsgType.POSE, 24, pose + b"\x07"),
         "PFB_ERR_MALFORMED"),
        ("reserved_status", raw_frame(0x10, P.MsgType.POSE, 25, pose[:20] + b"\x03" + pose[21:]),
         "PFB_ERR_MALFORMED"),
        ("heading_36000", raw_frame(0x10, P.MsgType.POSE, 26,
                                    pose[:17] + (36000).to_bytes(2, "little") + pose[19:]),
         "PFB_ERR_MALFORMED"),
        ("truncated_cobs", P.encode(P.SetRate(1), 28)[:-3] + b"\x00", "PFB_ERR_FRAMING"),
        ("newer_minor_extra_field", raw_frame(0x13, P.MsgType.POSE, 29, pose + b"\xAA\xBB"),
         "PFB_MSG"),
    ]


def _c_bytes(data: bytes) -> str:
    rows = [", ".join(f"0x{b:02x}" for b in data[i:i + 12]) for i in range(0, len(data), 12)]
    return "{\n    " + ",\n    ".join(rows) + "\n}"


def _c_str(text: str) -> str:
    return '"' + "".join(f"\\x{b:02x}" for b in P._version_bytes(text)) + '"'


def _c_expect(msg: P.Message, seq: int) -> str:
    head = f".type = 0x{int(msg.TYPE):02x}, .version = 0x{P.VERSION_BYTE:02x}, .seq = {seq}"
    pl = msg._pack()
    if isinstance(msg, P.Pose):
        t, x, y, deck, hdg, conf, status, lat = P.Pose._FMT.unpack(pl)
        body = (f".u.pose = {{ .t_us = {t}ULL, .x_mm = {_c_i32(x)}, .y_mm = {_c_i32(y)}, "
                f".deck = {deck}, .heading_cdeg = {hdg}, .confidence = {conf}, "
                f".status = {status}, .latency_ms = {lat} }}")
    elif isinstance(msg, P.Heartbeat):
        up, state, _, _ = P.Heartbeat._FMT.unpack(pl)
        body = (f".u.heartbeat = {{ .uptime_s = {up}UL, .state = {state}, "
                f".software_version = {_c_str(msg.software_version)}, "
                f".bundle_version = {_c_str(msg.bundle_version)} }}")
    elif isinstance(msg, P.Ack):
        at, aseq, res = P.Ack._FMT.unpack(pl)
        body = f".u.ack = {{ .acked_type = 0x{at:02x}, .acked_seq = {aseq}, .result = {res} }}"
    elif isinstance(msg, P.DeckHint):
        body = f".u.deck_hint = {pl[0]}"
    elif isinstance(msg, P.SetRate):
        body = f".u.rate_chz = {struct.unpack('<H', pl)[0]}"
    else:
        body = ".u.deck_hint = 0"
    return "{ " + head + ", " + body + " }"


def _c_i32(v: int) -> str:
    return "INT32_MIN" if v == -2**31 else str(v)


def render() -> str:
    out = ["/* Generated by `python -m proteus_edge.firmware_bridge.golden --write`: do not edit.",
           " * Frames made by the Python encoder; test_proteus_fb.c decodes each and re-encodes it",
           " * byte-for-byte, and feeds the rejected ones expecting the given result. */",
           "#ifndef GOLDEN_VECTORS_H", "#define GOLDEN_VECTORS_H", "", '#include "proteus_fb.h"',
           "", "typedef struct {", "    const char *name;", "    const uint8_t *frame;",
           "    size_t len;", "    pfb_msg_t expect;", "} golden_frame_t;", "",
           "typedef struct {", "    const char *name;", "    const uint8_t *frame;",
           "    size_t len;", "    pfb_result_t result;", "} golden_reject_t;", ""]
    good = []
    for name, msg, seq in golden_messages():
        frame = P.encode(msg, seq)
        out.append(f"static const uint8_t g_{name}[{len(frame)}] = {_c_bytes(frame)};")
        good.append(f'    {{ "{name}", g_{name}, {len(frame)}, {_c_expect(msg, seq)} }},')
    bad = []
    for name, frame, result in rejected_frames():
        out.append(f"static const uint8_t r_{name}[{len(frame)}] = {_c_bytes(frame)};")
        bad.append(f'    {{ "{name}", r_{name}, {len(frame)}, {result} }},')
    out += ["", "static const golden_frame_t golden_frames[] = {", *good, "};",
            "", "static const golden_reject_t golden_rejects[] = {", *bad, "};",
            "", "#endif", ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="fail if the committed file differs")
    ap.add_argument("--write", action="store_true", help="rewrite the committed file")
    args = ap.parse_args(argv)
    text = render()
    if args.write:
        GOLDEN_PATH.write_text(text)
        print(f"wrote {GOLDEN_PATH}")
    if args.check and GOLDEN_PATH.read_text() != text:
        print(f"{GOLDEN_PATH} is stale: run python -m proteus_edge.firmware_bridge.golden --write",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

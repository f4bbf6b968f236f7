"""The Python codec of the serial protocol: framing, fields, versions, counters."""
import math

import pytest

from proteus_edge.firmware_bridge import protocol as P
from proteus_edge.firmware_bridge.golden import raw_frame


def roundtrip(msg, seq=7):
    frame = P.encode(msg, seq)
    dec = P.StreamDecoder()
    out = dec.feed(frame)
    assert len(out) == 1 and dec.frames_ok == 1
    assert out[0].seq == seq
    return out[0], frame


def test_crc16_ccitt_false_check_value():
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16(b"") == 0xFFFF


@pytest.mark.parametrize("raw,enc", [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
])
def test_cobs_reference_vectors(raw, enc):
    assert P.cobs_encode(raw) == enc
    assert P.cobs_decode(enc) == raw


def test_frame_sizes_fit_9600_baud_at_5hz():
    assert P.FRAME_SIZES["pose"] == len(P.encode(P.Pose(0, 0, 0, 0), 0)) == 33
    assert P.FRAME_SIZES["heartbeat"] == len(P.encode(P.Heartbeat(0, "lost", "", ""), 0)) == 47
    worst = 5 * P.FRAME_SIZES["pose"] + P.FRAME_SIZES["heartbeat"]  # bytes/s
    assert worst == 212 and worst / 960 < 0.25  # 9600 baud 8N1 carries 960 bytes/s


def test_pose_fields_roundtrip_with_stated_resolution():
    pose = P.Pose(1_700_000_123_456, 12.3456, -25.5004, 2, 271.456, 0.87, "coarse", 43.4)
    got, _ = roundtrip(pose)
    assert got.t_us == pose.t_us and got.deck == 2
    assert got.x == pytest.approx(12.346) and got.y == pytest.approx(-25.500)
    assert got.heading_deg == pytest.approx(271.46)
    assert abs(got.confidence - 0.87) <= 0.5 / 255
    assert got.status == "coarse" and got.status is P.Status.COARSE
    assert got.latency_ms == 43.0


def test_pose_unknowns_and_limits():
    got, _ = roundtrip(P.Pose(5, math.nan, math.inf, None, None, math.nan, "lost", 1e9))
    assert math.isnan(got.x) and math.isnan(got.y)
    assert got.deck is None and got.heading_deg is None
    assert got.confidence == 0.0 and got.latency_ms == 65535.0
    # heading wraps into [0, 360), confidence clamps into [0, 1]
    got, _ = roundtrip(P.Pose(5, 0, 0, 0, -90.0, 7.0))
    assert got.heading_deg == 270.0 and got.confidence == 1.0
    got, _ = roundtrip(P.Pose(5, 0, 0, 0, 359.999))
    assert got.heading_deg == 0.0
    with pytest.raises(ValueError):
        P.encode(P.Pose(5, 3e6, 0, 0), 0)          # outside int32 millimetres
    with pytest.raises(ValueError):
        P.encode(P.Pose(5, 0, 0, 255), 0)          # 255 means unknown: say None
    with pytest.raises(ValueError):
        P.encode(P.Pose(-1, 0, 0, 0), 0)
    with pytest.raises(ValueError):
        P.Pose(0, 0, 0, 0, status="great")
    with pytest.raises(ValueError):
        P.encode(P.Pose(0, 0, 0, 0), 65536)


def test_heartbeat_versions_are_truncated_on_character_boundaries():
    hb = P.Heartbeat(3600.7, "tracking", "0.1.0+abcdef0123456789", "pont-é-é-é-é-é-é")
    got, frame = roundtrip(hb)
    assert got.uptime_s == 3600 and got.state == "tracking"
    assert got.software_version == "0.1.0+abcdef0123"          # 16 bytes
    assert got.bundle_version == "pont-é-é-é-é"                # 15 bytes: no half 'é'
    assert len(frame) == 47


def test_commands_and_acks():
    for cmd in (P.ResetHistory(), P.DeckHint(3), P.DeckHint(None), P.SetRate(2.5)):
        got, _ = roundtrip(cmd, seq=41)
        assert got == cmd and type(got) is type(cmd)
        ack = P.Ack.for_command(got, "rejected")
        assert (ack.acked_type, ack.acked_seq, ack.result) == (cmd.TYPE, 41, P.AckResult.REJECTED)
        back, _ = roundtrip(ack)
        assert back == ack and back.acked_type is cmd.TYPE
    with pytest.raises(ValueError):
        P.Ack.for_command(P.ResetHistory())        # never decoded: no seq to acknowledge
    with pytest.raises(ValueError):
        P.encode(P.SetRate(-1), 0)


def test_newer_minor_is_read_and_other_major_is_skipped():
    pose = P.Pose(1, 1.0, 2.0, 0)._pack()
    dec = P.StreamDecoder()
    out = dec.feed(raw_frame(0x13, P.MsgType.POSE, 1, pose + b"\xaa\xbb")    # v1.3, 2 new bytes
                   + raw_frame(0x10, P.MsgType.POSE, 2, pose + b"\xaa")       # v1.0 too long
                   + raw_frame(0x20, P.MsgType.POSE, 3, pose)                 # v2.0
                   + raw_frame(0x10, 0x55, 4, b"future")                      # unknown type
                   + P.encode(P.SetRate(5), 5))
    assert [type(m) for m in out] == [P.Pose, P.SetRate]
    assert (out[0].x, out[0].y, out[0].seq) == (1.0, 2.0, 1)
    assert (dec.malformed, dec.version_errors, dec.unknown_types, dec.frames_ok) == (1, 1, 1, 2)
    # seqs 1, 2, 4, 5 are read (also from skipped frames); a v2.0 header is not: one gap
    assert dec.seq_gaps == 1


def test_reserved_values_are_malformed():
    pose = bytearray(P.Pose(1, 1.0, 2.0, 0)._pack())
    bad_status = bytes(pose[:20]) + b"\x03" + bytes(pose[21:])
    bad_heading = bytes(pose[:17]) + (36000).to_bytes(2, "little") + bytes(pose[19:])
    dec = P.StreamDecoder()
    assert dec.feed(raw_frame(0x10, 1, 0, bad_status) + raw_frame(0x10, 1, 1, bad_heading)) == []
    assert dec.malformed == 2
    # an unknown heartbeat state from a newer sender is kept, as "unknown"
    hb = P.Heartbeat(1, "tracking", "a", "b")._pack()
    got = P.StreamDecoder().feed(raw_frame(0x11, 2, 0, hb[:4] + b"\x63" + hb[5:]))
    assert got[0].state == P.State.UNKNOWN


def test_counters_for_noise_idle_fill_and_runaway_bytes():
    good = P.encode(P.DeckHint(1), 9)
    dec = P.StreamDecoder()
    bad_crc = bytearray(good)
    bad_crc[3] ^= 0x40
    out = dec.feed(b"\x00\x00" + bytes(bad_crc) + b"\x05\x01\x02\x00" + b"\x7f" * 5000 + b"\x00"
                   + good)
    assert out == [P.DeckHint(1)]
    assert dec.crc_errors == 1 and dec.framing_errors == 1 and dec.oversize == 1
    assert dec.bytes_discarded == (len(good) - 2) + 3 + 5000     # delimiters not counted
    assert len(dec._buf) == 0
    # memory stays bounded while a run without delimiter goes on, chunk after chunk
    for _ in range(50):
        dec.feed(b"\x42" * 1000)
    assert len(dec._buf) <= P.MAX_ENCODED
    assert dec.feed(b"\x00" + good) == [P.DeckHint(1)] and dec.oversize == 2


def test_seq_gaps_and_encoder_wraps():
    enc = P.Encoder(first_seq=65534)
    frames = [enc.encode(P.ResetHistory()) for _ in range(4)]
    dec = P.StreamDecoder()
    out = dec.feed(b"".join(frames[:3]))
    assert [m.seq for m in out] == [65534, 65535, 0]
    assert dec.seq_gaps == 0
    dec.feed(P.encode(P.ResetHistory(), 10))
    assert dec.seq_gaps == 1


def test_message_to_dict_is_plain_json():
    import json
    d = P.message_to_dict(roundtrip(P.Pose(1, 1.5, -2.0, 3, None, 1.0, "ok", 4))[0])
    assert d == {"type": "pose", "seq": 7, "t_us": 1, "x": 1.5, "y": -2.0, "deck": 3,
                 "heading_deg": None, "confidence": 1.0, "status": "ok", "latency_ms": 4.0}
    ack = P.message_to_dict(P.Ack(P.MsgType.SET_RATE, 3, "ok", seq=1))
    assert json.loads(json.dumps(ack))["acked_type"] == "set_rate"

"""Property tests of the stream decoder: whatever arrives on the wire, it never crashes, never
hands out a frame whose CRC is wrong, and is back in step at the next delimiter."""
import math

from hypothesis import HealthCheck, given, settings, strategies as st

from proteus_edge.firmware_bridge import protocol as P

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(-2_000_000, 2_000_000, allow_nan=False)
maybe_deck = st.one_of(st.none(), st.integers(0, 254))
poses = st.builds(P.Pose, t_us=st.integers(0, 2**64 - 1), x=finite, y=finite, deck=maybe_deck,
                  heading_deg=st.one_of(st.none(), st.floats(-720, 720)),
                  confidence=st.floats(0, 1), status=st.sampled_from(list(P.Status)),
                  latency_ms=st.floats(0, 70000))
text = st.text(max_size=20)
heartbeats = st.builds(P.Heartbeat, uptime_s=st.integers(0, 2**32 - 1),
                       state=st.sampled_from([s for s in P.State if s != P.State.UNKNOWN]),
                       software_version=text, bundle_version=text)
acks = st.builds(P.Ack, acked_type=st.sampled_from(sorted(P.COMMAND_TYPES)),
                 acked_seq=st.integers(0, 65535),
                 result=st.sampled_from([r for r in P.AckResult if r != P.AckResult.UNKNOWN]))
commands = st.one_of(st.builds(P.ResetHistory), st.builds(P.DeckHint, maybe_deck),
                     st.builds(P.SetRate, st.floats(0, 655.35)))
messages = st.one_of(poses, heartbeats, acks, commands)
streams = st.lists(st.tuples(messages, st.integers(0, 65535)), min_size=1, max_size=8)


def encode_all(items):
    frames = [P.encode(m, s) for m, s in items]
    return frames, b"".join(frames)


def in_stream_as_whole_frame(msg, data: bytes) -> bool:
    """The accepted message's frame is in the input between two delimiters (or the start):
    so the decoder checked a real frame's CRC and did not glue pieces together."""
    core = P.encode(msg, msg.seq).strip(b"\x00")
    return (b"\x00" + core + b"\x00") in (b"\x00" + data)


@FAST
@given(items=streams)
def test_roundtrip_any_message_is_stable(items):
    frames, data = encode_all(items)
    out = P.StreamDecoder().feed(data)
    assert len(out) == len(items)
    for (msg, seq), got, frame in zip(items, out, frames):
        assert got.seq == seq and type(got) is type(msg)
        assert P.encode(got, seq) == frame          # decode -> encode gives the same bytes
    for (msg, _), got in zip(items, out):
        if isinstance(msg, P.Pose):
            assert abs(got.x - msg.x) <= 0.0005 + 1e-9 and abs(got.y - msg.y) <= 0.0005 + 1e-9


@FAST
@given(data=st.binary(max_size=600))
def test_random_bytes_never_crash_and_every_delimiter_has_one_outcome(data):
    dec = P.StreamDecoder()
    out = dec.feed(data)
    for msg in out:
        assert in_stream_as_whole_frame(msg, data)
    outcomes = (dec.frames_ok + dec.crc_errors + dec.framing_errors + dec.version_errors
                + dec.unknown_types + dec.malformed + dec.oversize)
    complete_segments = [s for s in data.split(b"\x00")[:-1] if s]
    assert outcomes == len(complete_segments)
    assert dec.bytes_received == len(data)


@FAST
@given(garbage=st.binary(max_size=300), items=streams)
def test_resync_on_the_next_delimiter_after_garbage(garbage, items):
    frames, data = encode_all(items)
    out = P.StreamDecoder().feed(garbage + b"\x00" + data)
    # Garbage may hide a valid frame of its own, but every real frame after it comes out.
    assert len(out) >= len(items)
    assert [P.encode(m, m.seq) for m in out[len(out) - len(items):]] == frames
    for msg in out:
        assert in_stream_as_whole_frame(msg, garbage + b"\x00" + data)


@FAST
@given(items=streams, data=st.data())
def test_truncation_delivers_exactly_the_complete_frames(items, data):
    frames, stream = encode_all(items)
    cut = data.draw(st.integers(0, len(stream)))
    dec = P.StreamDecoder()
    out = dec.feed(stream[:cut])
    ends = [sum(len(f) for f in frames[:i + 1]) for i in range(len(frames))]
    assert [m.seq for m in out] == [s for (_, s), end in zip(items, ends) if end <= cut]
    assert dec.crc_errors == dec.framing_errors == 0
    # the rest of the stream completes the torn frame: nothing lost, nothing doubled
    out += dec.feed(stream[cut:])
    assert [m.seq for m in out] == [s for _, s in items]


@FAST
@given(items=streams, data=st.data())
def test_bit_flip_loses_at_most_the_frames_it_touches(items, data):
    frames, stream = encode_all(items)
    bit = data.draw(st.integers(0, len(stream) * 8 - 1))
    hurt = bytearray(stream)
    hurt[bit // 8] ^= 1 << (bit % 8)
    hurt = bytes(hurt)
    out = P.StreamDecoder().feed(hurt)
    for msg in out:
        assert in_stream_as_whole_frame(msg, hurt)       # never a frame with a wrong CRC
    # Every frame but the one holding the flipped byte (delimiters included) survives intact.
    pos, k, expected = 0, bit // 8, []
    for frame in frames:
        if not pos <= k < pos + len(frame):
            expected.append(frame)
        pos += len(frame)
    got = [P.encode(m, m.seq) for m in out]
    assert all(frame in got for frame in expected)
    assert len(out) >= len(frames) - 1


@FAST
@given(items=streams, cuts=st.lists(st.integers(0, 2000), max_size=10))
def test_any_chunking_gives_the_same_result(items, cuts):
    _, stream = encode_all(items)
    noisy = b"\x01\x02junk\x00" + stream + b"\x05\x06"
    whole = P.StreamDecoder()
    expected = whole.feed(noisy)
    dec = P.StreamDecoder()
    out, last = [], 0
    for c in sorted(min(c, len(noisy)) for c in cuts) + [len(noisy)]:
        out += dec.feed(noisy[last:c])
        last = c
    assert [P.encode(m, m.seq) for m in out] == [P.encode(m, m.seq) for m in expected]
    assert dec.stats() == whole.stats()


def test_split_at_every_boundary():
    """Deterministic: two chunks, split at every byte of a stream of every message type."""
    msgs = [P.Pose(1, 1.0, -2.0, 1, 10.0), P.Heartbeat(3, "lost", "0.1", "b"), P.ResetHistory(),
            P.DeckHint(2), P.SetRate(5), P.Ack(P.MsgType.SET_RATE, 4)]
    stream = b"".join(P.encode(m, i) for i, m in enumerate(msgs))
    for i in range(len(stream) + 1):
        dec = P.StreamDecoder()
        out = dec.feed(stream[:i]) + dec.feed(stream[i:])
        assert [m.seq for m in out] == list(range(len(msgs))), i
        assert dec.frames_ok == len(msgs) and dec.bytes_discarded == 0


def test_every_single_bit_flip_of_a_pose_is_rejected():
    frame = P.encode(P.Pose(1_700_000_000_000, 12.5, -25.0, 1, 90.0, 0.9), 3)
    for bit in range((len(frame) - 1) * 8):                # all but the delimiter
        hurt = bytearray(frame)
        hurt[bit // 8] ^= 1 << (bit % 8)
        dec = P.StreamDecoder()
        assert dec.feed(bytes(hurt)) == [], bit
        assert dec.frames_ok == 0
    assert not math.isnan(P.decode_frame(frame).x)

"""Python <-> C: golden frames from the Python encoder (decoded and re-encoded by the C tests in
ctest), frames encoded by C decoded here, and the example firmware fed a Python-made stream.

The C tools are built with cmake into build/firmware_bridge (the same tree `make test-c` uses);
if it is missing this test builds it. No cmake is a failure, not a skip."""
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from proteus_edge.firmware_bridge import golden, protocol as P

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "firmware_bridge" / "c"
BUILD = ROOT / "build" / "firmware_bridge"


@pytest.fixture(scope="module")
def c_tools():
    cmake = shutil.which("cmake")
    if cmake is None:
        pytest.fail("cmake is needed to build firmware_bridge/c (apt-get install cmake ninja-build)")
    if not (BUILD / "CMakeCache.txt").exists():
        gen = ["-G", "Ninja"] if shutil.which("ninja") else []
        subprocess.run([cmake, "-S", SRC, "-B", BUILD, *gen, "-DCMAKE_BUILD_TYPE=Debug"],
                       check=True, capture_output=True)
    # Always build: a no-op when up to date, a rebuild when the C sources changed.
    r = subprocess.run([cmake, "--build", BUILD, "--target", "pfb_encode_demo",
                        "example_firmware"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return BUILD


def test_golden_file_matches_the_python_encoder_byte_for_byte():
    assert golden.GOLDEN_PATH.read_text() == golden.render()
    assert golden.main(["--check"]) == 0
    # and it really holds what the encoder makes now
    name, msg, seq = golden.golden_messages()[0]
    frame = P.encode(msg, seq)
    assert ", ".join(f"0x{b:02x}" for b in frame[:12]) in golden.GOLDEN_PATH.read_text()


def _wire_fields(msg) -> dict:
    """The integers C sees for a decoded Python message."""
    if isinstance(msg, P.Pose):
        t, x, y, deck, hdg, conf, status, lat = P.Pose._FMT.unpack(msg._pack())
        return dict(t_us=t, x_mm=x, y_mm=y, deck=deck, heading_cdeg=hdg, confidence=conf,
                    status=status, latency_ms=lat)
    if isinstance(msg, P.Heartbeat):
        return dict(uptime_s=msg.uptime_s, state=msg.state.code,
                    software_version=msg.software_version, bundle_version=msg.bundle_version)
    if isinstance(msg, P.Ack):
        return dict(acked_type=int(msg.acked_type), acked_seq=msg.acked_seq,
                    result=msg.result.code)
    if isinstance(msg, P.DeckHint):
        return dict(deck=P.DECK_UNKNOWN if msg.deck is None else msg.deck)
    if isinstance(msg, P.SetRate):
        return dict(rate_chz=round(msg.hz * 100))
    return {}


def test_python_decodes_frames_encoded_by_c(c_tools):
    out = subprocess.run([c_tools / "pfb_encode_demo"], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert len(out) == 10
    stream = b""
    types = []
    for line in out:
        hexframe, *kv = line.split()
        frame = bytes.fromhex(hexframe)
        fields = dict(item.split("=", 1) for item in kv)
        msg = P.decode_frame(frame)
        assert msg is not None
        assert int(msg.TYPE) == int(fields.pop("type")) and msg.seq == int(fields.pop("seq"))
        want = {k: (v if k.endswith("version") else int(v)) for k, v in fields.items()}
        assert _wire_fields(msg) == want, line
        assert P.encode(msg, msg.seq) == frame        # Python re-encodes C's bytes exactly
        stream += frame
        types.append(msg.TYPE)
    dec = P.StreamDecoder()
    msgs = dec.feed(stream)
    assert len(msgs) == 10 and dec.seq_gaps == 0      # 65530 .. 65535, 0 .. 3: wraps cleanly
    assert set(types) == set(P.MsgType)
    lost = [m for m in msgs if isinstance(m, P.Pose) and m.status == "lost"][0]
    assert lost.x != lost.x and lost.deck is None and lost.heading_deg is None


def test_example_firmware_runs_on_a_python_stream(c_tools, tmp_path):
    enc = P.Encoder(first_seq=100)
    poses = [P.Pose(200_000 * i, 10.0 + i * 0.25, -25.0 - i * 0.125, 1, 45.0 * i, 0.9, "ok",
                    40 + i) for i in range(6)]
    chunks = [enc.encode(P.Heartbeat(1, "tracking", "0.1.0", "demo-bundle"))]
    for i, pose in enumerate(poses):
        chunks.append(b"\x13\x37 line noise" if i == 2 else b"")     # garbage before a frame
        if i == 3:
            bad = golden.raw_frame(0x10, P.MsgType.POSE, enc.seq, pose._pack(), crc_xor=0x0001)
            chunks += [bad, golden.raw_frame(0x10, 0x66, 0, b"?")]    # CRC error, unknown type
        chunks.append(enc.encode(pose))
    chunks.append(enc.encode(P.Ack(P.MsgType.SET_RATE, 1, "ok")))     # the firmware's 2nd frame
    chunks.append(b"\x00" * 3000)                                     # > 3 s of idle at 9600
    chunks.append(enc.encode(P.Heartbeat(5, "lost", "0.1.0", "demo-bundle")))
    chunks.append(enc.encode(P.Pose(2_000_000, float("nan"), float("nan"), None, None, 0.0,
                                    "lost", 0)))
    rx = tmp_path / "rx.bin"
    tx = tmp_path / "tx.bin"
    rx.write_bytes(b"".join(chunks))

    r = subprocess.run([c_tools / "example_firmware", rx, tx], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    pose_lines = [dict(kv.split("=", 1) for kv in ln.split()[1:]) for ln in lines
                  if ln.startswith("pose ") and "position=unknown" not in ln]
    assert len(pose_lines) == len(poses)
    for got, pose in zip(pose_lines, poses):
        w = _wire_fields(pose)
        assert int(got["x_mm"]) == w["x_mm"] and int(got["y_mm"]) == w["y_mm"]
        assert int(got["t_us"]) == pose.t_us and int(got["heading_cdeg"]) == w["heading_cdeg"]
        assert got["status"] == "ok" and int(got["deck"]) == 1
    assert any("position=unknown status=lost" in ln for ln in lines)
    assert lines.index("link silent: no heartbeat for 3 s") < lines.index("link back")
    summary = dict(kv.split("=") for kv in lines[-1].split()[1:])
    assert summary["frames_ok"] == "10" and summary["crc_errors"] == "1"
    assert summary["unknown_types"] == "1" and summary["rate_acked"] == "1"
    assert summary["framing_errors"] == "1"                           # the noise before pose 2
    assert summary["seq_gaps"] == "2"                    # to the unknown type's seq 0 and back

    # What the C firmware sent, decoded by Python: its three commands, seq 0, 1, 2.
    dec = P.StreamDecoder()
    cmds = dec.feed(tx.read_bytes())
    assert cmds == [P.ResetHistory(), P.SetRate(5.0), P.DeckHint(1)]
    assert [c.seq for c in cmds] == [0, 1, 2] and dec.bytes_discarded == 0

"""Firmware-bridge codec benchmark: Python encode and decode rates, C decode throughput and the
C parser's RAM, measured side by side in one run, with the ratios between them.

    python bench/firmware_bridge_codec.py [--json PATH] [--frames N]

The C side is built here without sanitizers, optimized (-O2 Release), into
build/firmware_bridge_bench. Best of three repeats for every figure (the machine is shared).
"""
from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

from proteus_edge.firmware_bridge import protocol as P
from proteus_edge.core.report import write_json

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "build" / "firmware_bridge_bench"
LINK_9600 = 960.0   # bytes/s on a 9600-baud 8N1 line


def link_messages(n: int) -> list:
    """Five poses to one heartbeat, as on the wire at 5 Hz."""
    out = []
    for i in range(n):
        if i % 6 == 5:
            out.append(P.Heartbeat(i, "tracking", "0.1.0", "bench-bundle"))
        else:
            out.append(P.Pose(200_000 * i, 10.0 + i * 0.01, -25.0 + i * 0.005, 1,
                              (i * 7.5) % 360, 0.9, "ok", 45))
    return out


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_python(n: int) -> dict:
    msgs = link_messages(n)
    enc = P.Encoder()
    t_enc = best_of(lambda: [enc.encode(m) for m in msgs])
    frames = [P.encode(m, i & 0xFFFF) for i, m in enumerate(msgs)]
    stream = b"".join(frames)

    def bulk():
        dec = P.StreamDecoder()
        for i in range(0, len(stream), 4096):
            dec.feed(stream[i:i + 4096])
        assert dec.frames_ok == n, dec.stats()

    def per_frame():
        dec = P.StreamDecoder()
        for f in frames:
            dec.feed(f)
        assert dec.frames_ok == n

    t_bulk = best_of(bulk)
    t_frame = best_of(per_frame)
    return {
        "frames": n, "stream_bytes": len(stream),
        "encode_frames_per_s": n / t_enc,
        "decode_bulk_frames_per_s": n / t_bulk, "decode_bulk_mb_per_s": len(stream) / t_bulk / 1e6,
        "decode_per_frame_frames_per_s": n / t_frame,
    }


def bench_c() -> dict:
    cmake = shutil.which("cmake")
    if cmake is None:
        raise SystemExit("cmake is needed for the C half of this benchmark")
    gen = ["-G", "Ninja"] if shutil.which("ninja") else []
    subprocess.run([cmake, "-S", ROOT / "firmware_bridge" / "c", "-B", BUILD, *gen,
                    "-DCMAKE_BUILD_TYPE=Release", "-DPFB_SANITIZE=OFF", "-DPFB_FUZZ=OFF"], check=True,
                   capture_output=True)
    subprocess.run([cmake, "--build", BUILD, "--target", "pfb_bench"], check=True,
                   capture_output=True)
    out = subprocess.run([BUILD / "pfb_bench", "64"], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--frames", type=int, default=60_000, help="frames per Python run")
    args = ap.parse_args(argv)

    py = bench_python(args.frames)
    c = bench_c()
    wire_per_s = 5 * P.FRAME_SIZES["pose"] + P.FRAME_SIZES["heartbeat"]
    ratios = {
        "c_over_python_decode_mb_per_s": c["mb_per_s"] / py["decode_bulk_mb_per_s"],
        "python_bulk_over_per_frame_decode": (py["decode_bulk_frames_per_s"]
                                              / py["decode_per_frame_frames_per_s"]),
        "python_encode_over_needed_6_frames_per_s": py["encode_frames_per_s"] / 6.0,
        "python_decode_over_needed_6_frames_per_s": py["decode_per_frame_frames_per_s"] / 6.0,
        "link_9600_use_at_5hz_plus_heartbeat": wire_per_s / LINK_9600,
    }
    report = {
        "benchmark": "firmware_bridge_codec", "python": platform.python_version(),
        "machine": platform.machine(), "frame_sizes": P.FRAME_SIZES,
        "wire_bytes_per_s_5hz_plus_1hz_heartbeat": wire_per_s,
        "python_codec": py, "c_decoder": c, "ratios": ratios,
    }
    print(f"frame sizes (bytes on the wire): {P.FRAME_SIZES}")
    print(f"link: 5 Hz pose + 1 Hz heartbeat = {wire_per_s} B/s = "
          f"{100 * ratios['link_9600_use_at_5hz_plus_heartbeat']:.1f} % of 9600 baud")
    print(f"python encode          {py['encode_frames_per_s']:>12,.0f} frames/s")
    print(f"python decode (4 KiB)  {py['decode_bulk_frames_per_s']:>12,.0f} frames/s  "
          f"{py['decode_bulk_mb_per_s']:8.2f} MB/s")
    print(f"python decode (1/feed) {py['decode_per_frame_frames_per_s']:>12,.0f} frames/s")
    print(f"C decode, byte by byte {c['frames_per_s']:>12,.0f} frames/s  "
          f"{c['mb_per_s']:8.2f} MB/s   parser state {c['parser_state_bytes']} bytes "
          f"(PFB_MAX_PAYLOAD {c['max_payload']})")
    print(f"ratio C / Python decode throughput: {ratios['c_over_python_decode_mb_per_s']:.1f}x")
    print(f"ratio Python encode / needed (6 frames/s): "
          f"{ratios['python_encode_over_needed_6_frames_per_s']:,.0f}x")
    write_json(args.json, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

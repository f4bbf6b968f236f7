"""Helpers for the edge tests: small MCAP recordings written with the real mcap writer and the
Foxglove protobuf schemas, in the layout sim/ records (`/camera/pano`, `/ground_truth/*`)."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

T0_NS = 1_700_000_000_000_000_000


def pano_image(i: int, width: int = 512, height: int = 256) -> np.ndarray:
    """A textured 2:1 image that differs per frame (so JPEGs differ and decode to something)."""
    rng = np.random.default_rng(i)
    small = rng.integers(0, 255, (height // 16, width // 16, 3), dtype=np.uint8)
    img = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)
    cv2.putText(img, str(i), (width // 3, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 2,
                (255, 255, 255), 3)
    return img


def jpeg(img: np.ndarray, quality: int = 85) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def truth_xy(i: int) -> tuple[float, float]:
    return 1.5 * i, 25.0 + 0.25 * i


def write_recording(path: Path, n: int = 6, width: int = 512, height: int = 256,
                    period_ns: int = 100_000_000, corrupt: set[int] = frozenset(),
                    topic: str = "/camera/pano", chunk_size: int = 64 * 1024,
                    finish: bool = True, with_truth: bool = True) -> list[bytes]:
    """Write an MCAP recording of `n` frames; frames in `corrupt` carry garbage instead of a JPEG.
    Returns the image payloads in order. `finish=False` leaves it without summary/footer."""
    payloads = []
    fh = open(path, "wb")
    writer = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    writer.start(profile="", library="edge-tests")

    def schema(cls):
        return writer.register_schema(cls.DESCRIPTOR.full_name, "protobuf",
                                      build_file_descriptor_set(cls).SerializeToString())

    img_ch = writer.register_channel(topic, "protobuf", schema(CompressedImage))
    pose_ch = writer.register_channel("/ground_truth/pose", "protobuf", schema(PoseInFrame))
    info_ch = writer.register_channel("/ground_truth/info", "json", writer.register_schema(
        "proteus.GroundTruthInfo", "jsonschema", json.dumps({"type": "object"}).encode()))
    for i in range(n):
        t = T0_NS + i * period_ns
        data = b"\xff\xd8\xff\xe0 not really a jpeg" + bytes(range(50)) if i in corrupt \
            else jpeg(pano_image(i, width, height))
        payloads.append(data)
        msg = CompressedImage(frame_id="camera", format="jpeg", data=data)
        msg.timestamp.FromNanoseconds(t)
        writer.add_message(img_ch, t, msg.SerializeToString(), t, sequence=i)
        if with_truth:
            x, y = truth_xy(i)
            pose = PoseInFrame(frame_id="ship")
            pose.timestamp.FromNanoseconds(t)
            pose.pose.position.x, pose.pose.position.y = x, y
            pose.pose.orientation.w = 1.0
            writer.add_message(pose_ch, t, pose.SerializeToString(), t, sequence=i)
            info = {"deck": "L2", "scene": "008", "frame": i, "heading_deg": 10.0 * i}
            writer.add_message(info_ch, t, json.dumps(info).encode(), t, sequence=i)
    if finish:
        writer.finish()
    else:
        writer.flush()
    fh.close()
    return payloads

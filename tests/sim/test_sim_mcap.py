"""MCAP recordings: readable with CRC validation, right topics/schemas/counts, ground truth =
labels."""
import csv
import json
import math

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from proteus_edge.core import topics
from proteus_edge.core.xhz import XHZDataset


def _read(path):
    """All messages, protobuf ones decoded by mcap-protobuf-support, JSON ones left raw."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        decode = DecoderFactory()
        msgs = {topics.CAMERA_PANO: [], topics.GROUND_TRUTH_POSE: [], topics.GROUND_TRUTH_INFO: []}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                decoded = decode.decoder_for("protobuf", schema)(message.data)
            else:
                decoded = None
            msgs[channel.topic].append((message, decoded))
    return summary, msgs, None


def test_recordings_match_labels(tiny_sim):
    out, report = tiny_sim
    for run in ("survey", "inspect_01", "inspect_02"):
        summary, msgs, raw = _read(out / "recordings" / f"{run}.mcap")
        chans = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in chans.values()}
        assert schemas[topics.CAMERA_PANO].name == "foxglove.CompressedImage"
        assert schemas[topics.GROUND_TRUTH_POSE].name == "foxglove.PoseInFrame"
        assert schemas[topics.GROUND_TRUTH_INFO].encoding == "jsonschema"
        assert chans[topics.GROUND_TRUTH_INFO].message_encoding == "json"
        assert summary.chunk_indexes, "the recording is chunked"
        n = report["frames"][run]
        assert all(len(v) == n for v in msgs.values())
        # ground truth equals the labels of the XHZ copy of the same run
        root = out / "survey" if run == "survey" else out / "runs" / run
        labels = {(f.scene, f.frame): f for f in XHZDataset.load(root).frames()}
        times = [m.log_time for m, _ in msgs[topics.CAMERA_PANO]]
        assert times == sorted(times) and len(set(times)) == n
        for (mi, img), (mp, pose), (mj, info) in zip(msgs[topics.CAMERA_PANO],
                                                    msgs[topics.GROUND_TRUTH_POSE],
                                                    msgs[topics.GROUND_TRUTH_INFO]):
            assert mi.log_time == mi.publish_time == mp.log_time == mj.log_time
            info = json.loads(mj.data)
            f = labels[(info["scene"], info["frame"])]
            assert info["deck"] == f.deck
            assert mi.log_time == f.timestamp_ms * 1_000_000
            assert img.format == "jpeg" and img.frame_id == "camera"
            assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == mi.log_time
            assert pose.frame_id == "ship"
            assert abs(pose.pose.position.x - f.x) < 1e-3 and abs(pose.pose.position.y - f.y) < 1e-3
            assert abs(pose.pose.position.z - float(f.extra["cam_z"])) < 1e-2
            yaw = math.degrees(2 * math.atan2(pose.pose.orientation.z, pose.pose.orientation.w))
            assert abs((yaw - float(f.extra["heading_deg"]) + 180) % 360 - 180) < 0.05
            assert abs((info["heading_deg"] - yaw + 180) % 360 - 180) < 0.05
        pano = cv2.imdecode(np.frombuffer(msgs[topics.CAMERA_PANO][0][1].data, np.uint8),
                            cv2.IMREAD_COLOR)
        assert pano.shape == (256, 512, 3)

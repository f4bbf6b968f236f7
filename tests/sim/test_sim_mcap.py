"""MCAP recordings: readable with CRC validation, right topics/schemas/counts, ground truth =
labels, and the vessel's scene (walls, survey references, deck exits) before the first frame."""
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
        scene = {topics.MAP_SCENE: [], topics.MAP_FRAMES: [], topics.GROUND_TRUTH_MARKER: []}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                decoded = decode.decoder_for("protobuf", schema)(message.data)
            else:
                decoded = None
            (msgs if channel.topic in msgs else scene)[channel.topic].append((message, decoded))
    return summary, msgs, scene


def test_recordings_match_labels(tiny_sim):
    out, report = tiny_sim
    for run in ("survey", "inspect_01", "inspect_02"):
        summary, msgs, _ = _read(out / "recordings" / f"{run}.mcap")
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


def test_recordings_carry_the_vessel_scene(tiny_sim):
    from proteus_edge.core import scene as fscene
    from proteus_edge.core.ship import XHZ_DECKS

    out, report = tiny_sim
    survey = XHZDataset.load(out / "survey")
    for run in ("survey", "inspect_01"):
        _, msgs, scene = _read(out / "recordings" / f"{run}.mcap")
        first = msgs[topics.CAMERA_PANO][0][0].log_time
        (m_sc, sc), = scene[topics.MAP_SCENE]
        (m_tf, tf), = scene[topics.MAP_FRAMES]
        assert m_sc.log_time == m_tf.log_time == first
        assert {(t.child_frame_id, t.translation.y) for t in tf.transforms} == \
            {(fscene.deck_frame(d.name), d.y_offset) for d in XHZ_DECKS.decks}
        entities = {e.id: e for e in sc.entities}
        assert len(entities) == len(sc.entities)
        for d in XHZ_DECKS.decks:
            plan = entities[f"{d.name}/plan"]
            assert {m.key: m.value for m in plan.metadata}["what"] == "walls"
            seg = np.array([(p.x, p.y) for p in plan.lines[0].points]).reshape(-1, 2, 2)
            assert len(seg) >= 8
            # walls are axis-aligned (the room grid's edges and the hull)
            assert np.all((seg[:, 0, 0] == seg[:, 1, 0]) | (seg[:, 0, 1] == seg[:, 1, 1]))
            # every survey frame of the deck stands within the deck's walls' extent
            xy = np.array([(f.x, f.y - d.y_offset) for f in survey.frames() if f.deck == d.name])
            lo, hi = seg.reshape(-1, 2).min(axis=0), seg.reshape(-1, 2).max(axis=0)
            assert np.all((xy >= lo - 0.5) & (xy <= hi + 0.5))
            refs = entities[f"{d.name}/references"].spheres
            assert len(refs) == len(fscene.distinct_points(xy))
        assert any(entities[f"{d.name}/exits"].cylinders for d in XHZ_DECKS.decks)
        # the ground truth as an entity per frame, where the pose is
        assert len(scene[topics.GROUND_TRUTH_MARKER]) == report["frames"][run]
        for (mm, mk), (mp, pose) in zip(scene[topics.GROUND_TRUTH_MARKER],
                                        msgs[topics.GROUND_TRUTH_POSE]):
            (e,) = mk.entities
            assert mm.log_time == mp.log_time and e.id == "ground_truth"
            p = e.spheres[0].pose.position
            assert (p.x, p.y) == (pose.pose.position.x, pose.pose.position.y)

"""Output writers: the XHZ layout (labels through proteus_edge.core.xhz.SceneWriter) and one MCAP
camera log per run (foxglove.CompressedImage panoramas + ground truth, and the vessel's scene:
core/scene.py, written once before the first frame), written like a real camera log: chunked,
CRCs on, log_time = publish_time = capture time in integer nanoseconds."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from proteus_edge.core import scene as fscene
from proteus_edge.core import topics
from proteus_edge.core.xhz import SceneWriter

EXTRA_COLUMNS = ["deck", "heading_deg", "cam_z", "run"]


class XHZRunWriter:
    """labels.csv of every scene of one run; the images are written by the render workers at
    the paths `image_paths` names (same names SceneWriter would use)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.scenes: dict[str, SceneWriter] = {}

    def scene(self, scene_id: str) -> SceneWriter:
        if scene_id not in self.scenes:
            self.scenes[scene_id] = SceneWriter(self.root, scene_id, extra_columns=EXTRA_COLUMNS)
        return self.scenes[scene_id]

    def add(self, scene_id: str, frame: int, x: float, y: float, timestamp_ms: int, deck: str,
            heading_deg: float, cam_z: float, run: str) -> None:
        self.scene(scene_id).add(frame, x, y, timestamp_ms, extra={
            "deck": deck, "heading_deg": f"{heading_deg:.2f}", "cam_z": f"{cam_z:.3f}", "run": run})

    def close(self) -> list[Path]:
        return [w.close() for w in self.scenes.values()]


class McapRunWriter:
    """One run's camera log. Written to `<path>.partial` and renamed on close, so a crash
    never leaves a file that looks complete."""

    def __init__(self, path: Path, run: str, scene: tuple | None = None):
        """`scene`: (DeckTable, [core.scene.DeckPlan]) to write before the first frame."""
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".partial")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.tmp, "wb")
        # JPEG payloads do not compress; chunks stay uncompressed (CRCs are on)
        self._w = Writer(self._fh, chunk_size=4 * 1024 * 1024, compression=CompressionType.NONE,
                         enable_crcs=True)
        self._w.start(profile="", library="proteus-edge sim")
        self._CompressedImage, self._PoseInFrame = CompressedImage, PoseInFrame
        img_schema = register_schema(self._w, CompressedImage)
        pose_schema = register_schema(self._w, PoseInFrame)
        info_schema = self._w.register_schema(
            "proteus.GroundTruthInfo", "jsonschema",
            json.dumps(topics.GROUND_TRUTH_INFO_SCHEMA).encode())
        self._ch_img = self._w.register_channel(topics.CAMERA_PANO, "protobuf", img_schema,
                                                metadata={"run": run})
        self._ch_pose = self._w.register_channel(topics.GROUND_TRUTH_POSE, "protobuf", pose_schema)
        self._ch_info = self._w.register_channel(topics.GROUND_TRUTH_INFO, "json", info_schema)
        scene_schema = register_schema(self._w, SceneUpdate)
        self._ch_scene = self._w.register_channel(topics.MAP_SCENE, "protobuf", scene_schema)
        self._ch_marker = self._w.register_channel(topics.GROUND_TRUTH_MARKER, "protobuf",
                                                   scene_schema)
        self._ch_frames = self._w.register_channel(topics.MAP_FRAMES, "protobuf",
                                                   register_schema(self._w, FrameTransforms))
        self._w.add_metadata("proteus.run", {"run": run})
        self._scene = scene
        self._seq = 0
        self.count = 0

    def add(self, t_ns: int, jpeg: bytes, x: float, y: float, z: float, heading_deg: float,
            deck: str, scene: str, frame: int) -> None:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        img = self._CompressedImage(frame_id="camera", format="jpeg", data=jpeg)
        img.timestamp.seconds, img.timestamp.nanos = sec, nsec
        pose = self._PoseInFrame(frame_id="ship")
        pose.timestamp.seconds, pose.timestamp.nanos = sec, nsec
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
        half = math.radians(heading_deg) / 2
        pose.pose.orientation.w, pose.pose.orientation.z = math.cos(half), math.sin(half)
        info = json.dumps({"deck": deck, "scene": scene, "frame": int(frame),
                           "heading_deg": round(float(heading_deg), 3)}).encode()
        messages = [(self._ch_img, img.SerializeToString()),
                    (self._ch_pose, pose.SerializeToString()), (self._ch_info, info),
                    (self._ch_marker, fscene.marker("ground_truth", t_ns, x, y, fscene.TRUTH_COLOUR,
                                                    heading_deg).SerializeToString())]
        if self._scene is not None:
            decks, plans = self._scene
            self._scene = None
            messages = [(self._ch_frames, fscene.frame_transforms(decks, t_ns).SerializeToString()),
                        (self._ch_scene, fscene.map_scene(plans, t_ns).SerializeToString())
                        ] + messages
        for ch, data in messages:
            self._w.add_message(ch, log_time=int(t_ns), data=data, publish_time=int(t_ns),
                                sequence=self._seq)
        self._seq += 1
        self.count += 1

    def close(self) -> Path:
        self._w.finish()
        self._fh.close()
        os.replace(self.tmp, self.path)
        return self.path

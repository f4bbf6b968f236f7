"""The run log: MCAP with Foxglove schemas, so a log opens in Foxglove as it is.

Channels (names in `topics.py`):
    /localization/pose     foxglove.PoseInFrame, frame "ship" (x, y metres, heading as yaw)
    /localization/deck     JSON {deck, deck_index, switched}
    /localization/status   JSON {status ok|coarse|lost, confidence, latency_ms{…}, reference…}
    /diagnostics           JSON counters (dropped frames, decode failures, serial link …)
    /serial/link           JSON serial link state changes
    /ground_truth/pose     foxglove.PoseInFrame, carried through from a replay
    /ground_truth/info     JSON {deck, scene, frame, heading_deg}
    /camera/thumbnail      foxglove.CompressedImage, low rate, optional
    /map/scene             foxglove.SceneUpdate: the decks' plans, references, exits (core/scene.py)
    /tf                    foxglove.FrameTransforms: ship -> deck_<name>
    /localization/marker   foxglove.SceneUpdate: entity "estimate", coloured by status
    /ground_truth/marker   foxglove.SceneUpdate: entity "ground_truth", with its heading

The map scene and the frames are written once, just before the first message of the first
frame (at its time, so a player that seeks shows them from the start); Foxglove keeps them.

Crash safety: messages go into chunks (zstd, CRC-32 of each chunk) that are closed and flushed
to the file when they reach `chunk_bytes` OR when `chunk_seconds` have passed since the chunk's
first message, so a process killed with SIGKILL loses at most about one second. The summary
and footer are written by `close()`; `recover()` rewrites a log that never got them.

A log that cannot be written any more (disk full, a file-size limit) turns itself off: `error`
says why, one warning goes to stderr, and every later call does nothing, so localization and
the serial feed go on without it.
"""
from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from pathlib import Path

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from proteus_edge.core import scene, topics
from proteus_edge.core.errors import UserError
from proteus_edge.edge.source_mcap import CHUNK_LIMIT, inflate_chunk

log = logging.getLogger("proteus_edge.edge.mcap_log")

PROFILE = ""
LIBRARY = "proteus-edge"
JSON_SCHEMAS = {
    topics.EST_DECK: ("proteus.Deck", {"type": "object", "properties": {
        "deck": {"type": "string"}, "deck_index": {"type": "integer"},
        "switched": {"type": "boolean"}}}),
    topics.EST_STATUS: ("proteus.Status", {"type": "object", "properties": {
        "status": {"type": "string", "enum": ["ok", "coarse", "lost"]},
        "confidence": {"type": "number"}, "latency_ms": {"type": "object"},
        "reference_id": {"type": "string"}, "similarity": {"type": "number"},
        "frame_seq": {"type": "integer"}, "x": {"type": "number"}, "y": {"type": "number"},
        "deck": {"type": "string"}, "error_m": {"type": "number"}}}),
    topics.DIAGNOSTICS: ("proteus.Diagnostics", {"type": "object"}),
    topics.SERIAL_LINK: ("proteus.SerialLink", {"type": "object", "properties": {
        "state": {"type": "string"}, "port": {"type": "string"}, "reason": {"type": "string"}}}),
    topics.LOG_GROUND_TRUTH_INFO: ("proteus.GroundTruthInfo", {"type": "object"}),
}
# The topics of a frame: the map scene goes out before the first of these, at its time.
FRAME_TOPICS = frozenset({topics.EST_POSE, topics.EST_DECK, topics.EST_STATUS, topics.EST_MARKER,
                          topics.LOG_GROUND_TRUTH_POSE, topics.THUMBNAIL})


def _schema_bytes(cls) -> bytes:
    return build_file_descriptor_set(cls).SerializeToString()


def _yaw_quaternion(heading_deg: float | None):
    """Quaternion (x, y, z, w) for a rotation about the ship's Z axis; identity when unknown."""
    if heading_deg is None or not math.isfinite(heading_deg):
        return 0.0, 0.0, 0.0, 1.0
    half = math.radians(heading_deg) / 2.0
    return 0.0, 0.0, math.sin(half), math.cos(half)


def write_error(exc: Exception) -> str:
    """One line for a failed write: 'No space left on device (ENOSPC)'."""
    if isinstance(exc, OSError) and exc.errno is not None:
        import errno  # noqa: PLC0415

        name = errno.errorcode.get(exc.errno, str(exc.errno))
        return f"{exc.strerror or os.strerror(exc.errno)} ({name})"
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


class McapLog:
    """Thread-safe writer of the run log. `close()` finalizes it (summary, footer)."""

    def __init__(self, path: str | os.PathLike, chunk_bytes: int = 256 * 1024,
                 chunk_seconds: float = 1.0, thumbnails: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fh = open(self.path, "wb")
        except OSError as exc:
            raise UserError(f"--log {path}: cannot write ({exc.strerror})") from None
        self._writer = Writer(self._fh, chunk_size=chunk_bytes, compression=CompressionType.ZSTD,
                              enable_crcs=True)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._lock = threading.Lock()
        self.chunk_seconds = chunk_seconds
        self._chunk_started: float | None = None
        self._seq: dict[int, int] = {}
        self.messages = 0
        self.closed = False
        self.error: str | None = None      # why the log turned itself off
        self._PoseInFrame = PoseInFrame
        self._CompressedImage = CompressedImage

        pose_schema = self._writer.register_schema("foxglove.PoseInFrame", "protobuf",
                                                   _schema_bytes(PoseInFrame))
        self._ch: dict[str, int] = {}
        self._ch[topics.EST_POSE] = self._writer.register_channel(
            topics.EST_POSE, "protobuf", pose_schema)
        self._ch[topics.LOG_GROUND_TRUTH_POSE] = self._writer.register_channel(
            topics.LOG_GROUND_TRUTH_POSE, "protobuf", pose_schema)
        for name, cls, chans in (("foxglove.SceneUpdate", SceneUpdate,
                                  (topics.MAP_SCENE, topics.EST_MARKER, topics.GROUND_TRUTH_MARKER)),
                                 ("foxglove.FrameTransforms", FrameTransforms, (topics.MAP_FRAMES,))):
            sid = self._writer.register_schema(name, "protobuf", _schema_bytes(cls))
            for topic in chans:
                self._ch[topic] = self._writer.register_channel(topic, "protobuf", sid)
        self._scene = None             # (decks, plans) until written
        self._last_xy: tuple[float, float] | None = None
        for topic, (name, schema) in JSON_SCHEMAS.items():
            sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            self._ch[topic] = self._writer.register_channel(topic, "json", sid)
        if thumbnails:
            sid = self._writer.register_schema("foxglove.CompressedImage", "protobuf",
                                               _schema_bytes(CompressedImage))
            self._ch[topics.THUMBNAIL] = self._writer.register_channel(
                topics.THUMBNAIL, "protobuf", sid)
        try:
            self._writer.flush()   # header, schemas and channels reach the disk at once
        except (OSError, ValueError) as exc:
            self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        """Stop writing for good; the run goes on without a log. Called with the lock held."""
        self.error = write_error(exc)
        self.closed = True
        try:
            self._fh.close()
        except (OSError, ValueError):   # flushing what is buffered fails the same way
            pass
        log.warning("log %s: cannot write (%s); logging is off, localization goes on",
                    self.path, self.error)

    # ---------------------------------------------------------------- writing
    def set_scene(self, decks, plans: list) -> None:
        """The map scene (core.scene.DeckPlan per deck) to write before the first frame."""
        with self._lock:
            self._scene = (decks, plans)

    def _add(self, topic: str, t_ns: int, data: bytes) -> None:
        with self._lock:
            if self.closed:
                return
            if self._scene is not None and topic in FRAME_TOPICS:
                decks, plans = self._scene
                self._scene = None
                self._add_locked(topics.MAP_FRAMES, t_ns,
                                 scene.frame_transforms(decks, t_ns).SerializeToString())
                self._add_locked(topics.MAP_SCENE, t_ns,
                                 scene.map_scene(plans, t_ns).SerializeToString())
            self._add_locked(topic, t_ns, data)

    def _add_locked(self, topic: str, t_ns: int, data: bytes) -> None:
        if self.closed:        # a failed write just now turned the log off
            return
        ch = self._ch[topic]
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        try:
            self._writer.add_message(ch, int(t_ns), data, int(t_ns), sequence=seq)
            self.messages += 1
            now = time.monotonic()
            if self._chunk_started is None:
                self._chunk_started = now
            elif now - self._chunk_started >= self.chunk_seconds:
                self._flush_locked()
        except (OSError, ValueError) as exc:
            self._fail(exc)

    def _flush_locked(self) -> None:
        self._writer.flush()          # closes the chunk (with its CRC) and writes it out
        self._chunk_started = None

    def tick(self) -> None:
        """Close a chunk that is older than `chunk_seconds` even when no message arrives."""
        with self._lock:
            if not self.closed and self._chunk_started is not None and \
                    time.monotonic() - self._chunk_started >= self.chunk_seconds:
                try:
                    self._flush_locked()
                except (OSError, ValueError) as exc:
                    self._fail(exc)

    def pose(self, t_ns: int, x: float, y: float, heading_deg: float | None = None,
             topic: str = topics.EST_POSE, z: float = 0.0) -> None:
        msg = self._PoseInFrame(frame_id="ship")
        msg.timestamp.FromNanoseconds(int(t_ns))
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = float(x), float(y), z
        qx, qy, qz, qw = _yaw_quaternion(heading_deg)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        self._add(topic, t_ns, msg.SerializeToString())

    def json(self, topic: str, t_ns: int, data: dict) -> None:
        self._add(topic, t_ns, json.dumps(data, separators=(",", ":"), default=_json_default)
                  .encode())

    def estimate_marker(self, t_ns: int, x: float, y: float, status: str) -> None:
        """The estimate as an entity coloured by its status; a frame without a position shows
        the last one in the lost colour."""
        if math.isfinite(x) and math.isfinite(y):
            self._last_xy = (float(x), float(y))
        elif self._last_xy is None:
            return
        x, y = self._last_xy
        rgba = scene.STATUS_COLOURS.get(status, scene.STATUS_COLOURS["lost"])
        self._add(topics.EST_MARKER, t_ns,
                  scene.marker("estimate", t_ns, x, y, rgba).SerializeToString())

    def ground_truth(self, t_ns: int, truth) -> None:
        self.pose(t_ns, truth.x, truth.y, truth.heading_deg, topic=topics.LOG_GROUND_TRUTH_POSE)
        self._add(topics.GROUND_TRUTH_MARKER, t_ns, scene.marker(
            "ground_truth", t_ns, truth.x, truth.y, scene.TRUTH_COLOUR, truth.heading_deg)
            .SerializeToString())
        self.json(topics.LOG_GROUND_TRUTH_INFO, t_ns, {
            "deck": truth.deck, "scene": truth.scene, "frame": truth.frame,
            "heading_deg": truth.heading_deg})

    def thumbnail(self, t_ns: int, jpeg: bytes) -> None:
        if topics.THUMBNAIL not in self._ch:
            return
        msg = self._CompressedImage(frame_id="camera", format="jpeg", data=jpeg)
        msg.timestamp.FromNanoseconds(int(t_ns))
        self._add(topics.THUMBNAIL, t_ns, msg.SerializeToString())

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                self._writer.finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
                self._fh.close()
            except (OSError, ValueError) as exc:
                self._fail(exc)
            self.closed = True


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)


# -------------------------------------------------------------------- recovery
def recover(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """Rewrite an unfinished (or truncated) log into a complete one: every message of every
    complete, CRC-valid chunk, with its schemas and channels, then summary and footer.
    Returns {"messages", "topics", "truncated", "reason"}."""
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise UserError(f"{src} does not exist")
    if src.resolve() == dst.resolve():
        raise UserError("log recover: IN and OUT must be different files")
    with open(src, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise UserError(f"{src} is not an MCAP file (bad magic bytes)")
    tmp = dst.with_name(dst.name + ".tmp")
    counts: dict[str, int] = {}
    truncated, reason = False, ""
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    channel_topic: dict[int, str] = {}
    with open(src, "rb") as fin, open(tmp, "wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=f"{LIBRARY} log recover")
        records = StreamReader(fin, validate_crcs=True, emit_chunks=True,
                               record_size_limit=CHUNK_LIMIT).records

        def handle(record) -> None:
            if isinstance(record, Schema):
                if record.id not in schema_map:
                    schema_map[record.id] = writer.register_schema(record.name, record.encoding,
                                                                   record.data)
            elif isinstance(record, Channel):
                if record.id not in channel_map:
                    channel_map[record.id] = writer.register_channel(
                        record.topic, record.message_encoding,
                        schema_map.get(record.schema_id, 0), dict(record.metadata))
                    channel_topic[record.id] = record.topic
            elif isinstance(record, Message):
                ch = channel_map.get(record.channel_id)
                if ch is None:
                    return
                writer.add_message(ch, record.log_time, record.data, record.publish_time,
                                   record.sequence)
                topic = channel_topic[record.channel_id]
                counts[topic] = counts.get(topic, 0) + 1

        while True:
            try:
                record = next(records)
                if isinstance(record, Chunk):
                    # Decompress (within its declared size, capped) and CRC-check the whole
                    # chunk before taking any of it; an oversized one ends the salvage there.
                    inner = inflate_chunk(record, f"{src} at offset {fin.tell()}")
                    for r in inner:
                        handle(r)
                else:
                    handle(record)
            except StopIteration:
                break
            except Exception as exc:  # the unfinished tail: EOF mid-record, bad CRC, bad zstd
                truncated, reason = True, f"{type(exc).__name__}: {exc}".rstrip(": ")
                break
        writer.finish()
        fout.flush()
        os.fsync(fout.fileno())
    os.replace(tmp, dst)
    return {"messages": sum(counts.values()), "topics": counts, "truncated": truncated,
            "reason": reason, "out": str(dst)}

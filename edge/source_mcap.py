"""MCAP replay: `foxglove.CompressedImage` frames (panoramas or perspective images), with the
ground truth of the recording (`foxglove.PoseInFrame` + a JSON info topic) attached when present.

Reads with the non-seeking stream reader, so an unfinished recording (no summary, no footer,
a chunk cut short) replays up to its last complete record and then stops cleanly.
"""
from __future__ import annotations

import json
import logging
import os
import time
from typing import Iterator

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from proteus_edge.core import topics
from proteus_edge.edge.sources import Frame, FrameSource, GroundTruth, decode_image
from proteus_edge.core.errors import UserError

log = logging.getLogger("proteus_edge.edge.source_mcap")

IMAGE_SCHEMA = "foxglove.CompressedImage"
POSE_SCHEMAS = ("foxglove.PoseInFrame", "foxglove.Pose")


def iter_messages(path, validate_crcs: bool = True, on_truncation=None):
    """(channel, schema, message) for every message of `path`, in file order, through unfinished
    or truncated files: at the first damaged or missing byte it calls `on_truncation(reason)`
    and stops."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, validate_crcs=validate_crcs, record_size_limit=1 << 30)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception as exc:  # EndOfFile, struct.error, CRC mismatch, bad zstd frame
                if on_truncation is not None:
                    on_truncation(f"{type(exc).__name__}: {exc}".strip(": "))
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue
                yield channel, schemas.get(channel.schema_id), record


class McapSource(FrameSource):
    name = "mcap"

    def __init__(self, path: str, topic: str | None = None, **kwargs):
        super().__init__(path, **kwargs)
        self.path = path
        self.topic = topic

    def expected_frames(self) -> int | None:
        """Image messages per the summary; None for an unfinished file (no summary)."""
        try:
            with open(self.path, "rb") as fh:
                summary = make_reader(fh).get_summary()
            if summary is None or summary.statistics is None:
                return None
            n = 0
            for cid, count in summary.statistics.channel_message_counts.items():
                ch = summary.channels.get(cid)
                schema = summary.schemas.get(ch.schema_id) if ch is not None else None
                if schema is not None and schema.name == IMAGE_SCHEMA and \
                        (self.topic is None or ch.topic == self.topic):
                    n += count
            return n
        except Exception:      # no summary, damaged footer: the bar just has no total
            return None

    def _truncated(self, reason: str) -> None:
        self.stats.truncated = True
        self.stats.notes.append(f"recording ends mid-record ({reason}); replayed up to there")
        log.warning("%s: recording is unfinished or truncated (%s); stopping at the last "
                    "complete record", self.path, reason)

    def _frames(self) -> Iterator[Frame]:
        factory = DecoderFactory()
        decoders: dict[int, object] = {}
        gt_pose: dict[int, tuple[float, float]] = {}
        gt_info: dict[int, dict] = {}
        pending: tuple | None = None    # the last image, waiting for its ground truth

        def decoder(channel, schema):
            if channel.id not in decoders:
                decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
            return decoders[channel.id]

        def finish(p) -> Frame | None:
            t_ns, data, kind, topic, log_seq = p
            t0 = time.perf_counter()
            image, factor = decode_image(data, self.min_pano_width, panorama=(kind == "pano"))
            decode_ms = (time.perf_counter() - t0) * 1e3
            pose = gt_pose.pop(t_ns, None)
            info = gt_info.pop(t_ns, None)
            for old in [k for k in gt_pose if k < t_ns]:
                del gt_pose[old]
            for old in [k for k in gt_info if k < t_ns]:
                del gt_info[old]
            if image is None:
                self.failed(f"{topic} @ {t_ns}", "image cannot be decoded")
                return None
            truth = None
            if pose is not None:
                info = info or {}
                truth = GroundTruth(pose[0], pose[1], info.get("deck"), info.get("heading_deg"),
                                    info.get("scene"), info.get("frame"))
            return Frame(t_ns, image, kind, None, truth, source_id=f"{topic}#{log_seq}",
                         decode_scale=factor, decode_ms=decode_ms)

        count = 0
        for channel, schema, message in iter_messages(self.path, on_truncation=self._truncated):
            if self._closed:
                return
            schema_name = schema.name if schema is not None else ""
            if schema_name == IMAGE_SCHEMA and (self.topic is None or channel.topic == self.topic):
                decode = decoder(channel, schema)
                try:
                    msg = decode(message.data)
                except Exception as exc:  # a damaged protobuf is one bad frame, not a crash
                    self.failed(f"{channel.topic} @ {message.log_time}", f"bad message ({exc})")
                    continue
                kind = "pano" if channel.topic == topics.CAMERA_PANO or "pano" in channel.topic \
                    else "perspective"
                if pending is not None:
                    frame = finish(pending)
                    if frame is not None:
                        yield frame
                pending = (message.log_time, msg.data, kind, channel.topic, count)
                count += 1
            elif channel.topic == topics.GROUND_TRUTH_POSE and schema_name in POSE_SCHEMAS:
                decode = decoder(channel, schema)
                try:
                    msg = decode(message.data)
                    pose = msg.pose if schema_name == "foxglove.PoseInFrame" else msg
                    gt_pose[message.log_time] = (pose.position.x, pose.position.y)
                except Exception:
                    pass
            elif channel.topic == topics.GROUND_TRUTH_INFO and channel.message_encoding == "json":
                try:
                    gt_info[message.log_time] = json.loads(message.data)
                except ValueError:
                    pass
        if pending is not None:
            frame = finish(pending)
            if frame is not None:
                yield frame
        if count == 0:
            self.stats.notes.append("no foxglove.CompressedImage messages in the recording")


def create(spec: str, speed=1.0, min_pano_width=None) -> McapSource:
    if not os.path.isfile(spec):
        raise UserError(f"--source {spec}: no such MCAP file")
    with open(spec, "rb") as fh:
        magic = fh.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise UserError(f"--source {spec}: not an MCAP file (bad magic bytes)")
    return McapSource(spec, speed=speed, min_pano_width=min_pano_width)

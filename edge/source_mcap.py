"""MCAP replay: `foxglove.CompressedImage` frames (panoramas or perspective images), with the
ground truth of the recording (`foxglove.PoseInFrame` + a JSON info topic) attached when present.

Reads with the non-seeking stream reader, so an unfinished recording (no summary, no footer,
a chunk cut short) replays up to its last complete record and then stops cleanly. Chunks are
decompressed here, not by the library: a chunk declaring more than CHUNK_LIMIT bytes, or
decompressing past what it declares, is refused with the file and offset before any of it is
inflated. A ground-truth message that is not plain data (non-finite numbers, not UTF-8, over
MAX_JSON_BYTES) is counted and skipped; a recording without a camera message is an error.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from typing import Iterator

import zstandard
from mcap.exceptions import RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_protobuf.decoder import DecoderFactory

from proteus_edge.core import topics
from proteus_edge.edge.sources import (Frame, FrameSource, GroundTruth, ImageRefused,
                                       decode_image)
from proteus_edge.core.errors import UserError

log = logging.getLogger("proteus_edge.edge.source_mcap")

IMAGE_SCHEMA = "foxglove.CompressedImage"
POSE_SCHEMAS = ("foxglove.PoseInFrame", "foxglove.Pose")
CHUNK_LIMIT = 256 << 20        # bytes a chunk may hold uncompressed (writers close them at ~1 MB)
MAX_JSON_BYTES = 64 << 10      # a ground-truth info message is a few dozen bytes
MAX_NAME_CHARS = 64            # deck and scene names


def inflate_chunk(chunk: Chunk, where: str, limit: int = CHUNK_LIMIT,
                  validate_crc: bool = True) -> list:
    """The chunk's records, decompressed to at most its declared size (itself at most
    `limit`) and CRC-checked; a chunk that declares more, or holds more than it declares, is
    refused (UserError naming `where`); a damaged one raises ValueError."""
    size = chunk.uncompressed_size
    if size > limit:
        raise UserError(f"{where}: chunk declares {size} bytes uncompressed, over the "
                        f"{limit >> 20} MB limit (damaged, or not a recording)")
    if chunk.compression == "zstd":
        with zstandard.ZstdDecompressor().stream_reader(chunk.data) as reader:
            parts, got = [], 0
            while got <= size:
                part = reader.read(size + 1 - got)
                if not part:
                    break
                parts.append(part)
                got += len(part)
        data = b"".join(parts)
    elif chunk.compression == "lz4":
        import lz4.frame  # noqa: PLC0415 - only recordings written with lz4 need it

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"chunk compression {chunk.compression!r} is not supported")
    if len(data) > size:
        raise UserError(f"{where}: chunk decompresses to more than the {size} bytes it "
                        "declares (damaged, or not a recording)")
    if len(data) < size:
        raise ValueError(f"chunk holds {len(data)} of the {size} bytes it declares")
    return breakup_chunk(dataclasses.replace(chunk, compression="", data=data),
                         validate_crc=validate_crc)


def iter_messages(path, validate_crcs: bool = True, on_truncation=None,
                  chunk_limit: int = CHUNK_LIMIT):
    """(channel, schema, message) for every message of `path`, in file order, through unfinished
    or truncated files: at the first damaged or missing byte it calls `on_truncation(reason)`
    and stops. A record or chunk over `chunk_limit` bytes raises UserError naming the file
    and its offset."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, validate_crcs=validate_crcs, emit_chunks=True,
                              record_size_limit=chunk_limit)
        records = reader.records
        pending: list = []
        while True:
            offset = max(fh.tell(), 8)          # where the next record starts (after the magic)
            try:
                if pending:
                    record = pending.pop()
                else:
                    record = next(records)
                    if isinstance(record, Chunk):
                        pending = inflate_chunk(record, f"{path} at offset {offset}",
                                                chunk_limit, validate_crcs)[::-1]
                        continue
            except StopIteration:
                return
            except RecordLengthLimitExceeded as exc:
                raise UserError(f"{path} at offset {offset}: {exc} (damaged, or not a "
                                "recording)") from None
            except UserError:
                raise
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


def _no_constant(name: str):
    raise ValueError(f"{name} is not a number here")


def truth_info(data: bytes) -> dict:
    """A `/ground_truth/info` message as {deck, scene, frame, heading_deg}; ValueError (one
    line) when it is not a small JSON object of plain, finite values."""
    if len(data) > MAX_JSON_BYTES:
        raise ValueError(f"{len(data)} bytes, over the {MAX_JSON_BYTES >> 10} KB limit")
    info = json.loads(bytes(data).decode("utf-8"), parse_constant=_no_constant)
    if not isinstance(info, dict):
        raise ValueError("not a JSON object")
    out = {}
    for key in ("deck", "scene"):
        value = info.get(key)
        if value is not None and not (isinstance(value, str) and len(value) <= MAX_NAME_CHARS):
            raise ValueError(f"{key} must be a name of at most {MAX_NAME_CHARS} characters")
        out[key] = value
    frame = info.get("frame")
    if frame is not None and (type(frame) is not int or abs(frame) >= 2 ** 63):
        raise ValueError("frame must be a whole number")
    heading = info.get("heading_deg")
    if heading is not None and (type(heading) not in (int, float) or
                                not math.isfinite(heading)):
        raise ValueError("heading_deg must be a finite number")
    out["frame"], out["heading_deg"] = frame, None if heading is None else float(heading)
    return out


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
            try:
                image, factor = decode_image(data, self.min_pano_width,
                                             panorama=(kind == "pano"))
                refused = None
            except ImageRefused as exc:
                image, factor, refused = None, 1, str(exc)
            decode_ms = (time.perf_counter() - t0) * 1e3
            pose = gt_pose.pop(t_ns, None)
            info = gt_info.pop(t_ns, None)
            for old in [k for k in gt_pose if k < t_ns]:
                del gt_pose[old]
            for old in [k for k in gt_info if k < t_ns]:
                del gt_info[old]
            if image is None:
                self.failed(f"{topic} @ {t_ns}", refused or "image cannot be decoded")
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
                    xy = (pose.position.x, pose.position.y)
                    if not all(map(math.isfinite, xy)):
                        raise ValueError("position is not finite")
                    gt_pose[message.log_time] = xy
                except Exception as exc:  # a damaged protobuf too: the frame has no truth
                    self._bad_message(channel.topic, message.log_time, exc)
            elif channel.topic == topics.GROUND_TRUTH_INFO and channel.message_encoding == "json":
                try:
                    gt_info[message.log_time] = truth_info(message.data)
                except ValueError as exc:     # UnicodeDecodeError and JSONDecodeError too
                    self._bad_message(channel.topic, message.log_time, exc)
        if pending is not None:
            frame = finish(pending)
            if frame is not None:
                yield frame
        if count == 0 and not self._closed:
            cut = " before the recording is cut short" if self.stats.truncated else ""
            raise UserError(f"--source {self.path}: no {topics.CAMERA_PANO} or "
                            f"{topics.CAMERA_IMAGE} messages (foxglove.CompressedImage){cut}")

    def _bad_message(self, topic: str, t_ns: int, exc: Exception) -> None:
        self.stats.bad_messages += 1
        note = f"{topic} @ {t_ns}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        self.stats.notes.append(note[:200])
        if self.stats.bad_messages <= 10:          # counted always, told the first few times
            log.warning("skipped message %s", note[:200])


def create(spec: str, speed=1.0, min_pano_width=None, camera_size=None) -> McapSource:
    # camera_size is not used: a recording's images carry their own size
    if not os.path.isfile(spec):
        raise UserError(f"--source {spec}: no such MCAP file")
    with open(spec, "rb") as fh:
        magic = fh.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise UserError(f"--source {spec}: not an MCAP file (bad magic bytes)")
    return McapSource(spec, speed=speed, min_pano_width=min_pano_width)

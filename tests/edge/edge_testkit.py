"""Helpers for the edge tests: small MCAP recordings written with the real mcap writer and the
Foxglove protobuf schemas, in the layout sim/ records (`/camera/pano`, `/ground_truth/*`)."""
from __future__ import annotations

import json
import os
import select
import threading
import time
import tty
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from proteus_edge.firmware_bridge import protocol

T0_NS = 1_700_000_000_000_000_000


class PtyReader:
    """The far end of a serial cable: a pseudo-terminal whose tty (`path`) the program under
    test writes to, while a thread decodes the protocol frames into `received` (with the
    monotonic time each arrived in `stamps`); `send(command)` writes a controller's command.
    Used as a context manager; on a clean exit it waits for the frames still in flight."""

    def __init__(self):
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.received: list = []
        self.stamps: list[float] = []
        self.decoder = protocol.StreamDecoder()
        self.encoder = protocol.Encoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)

    def _read(self) -> None:
        while not self._stop.is_set():
            if select.select([self._master], [], [], 0.05)[0]:
                try:
                    msgs = self.decoder.feed(os.read(self._master, 4096))
                except OSError:
                    return
                now = time.monotonic()
                self.stamps.extend([now] * len(msgs))
                self.received.extend(msgs)

    def send(self, *commands) -> None:
        """Write commands as the controller would (all in one write)."""
        os.write(self._master, b"".join(self.encoder.encode(c) for c in commands))

    def since(self, t: float, kind=None) -> list:
        """What arrived at or after monotonic time `t` (of one message class)."""
        return [m for m, s in zip(list(self.received), list(self.stamps))
                if s >= t and (kind is None or isinstance(m, kind))]

    def wait_for(self, cond, seconds: float):
        """The first message arrived so far that satisfies `cond`, waiting up to `seconds`."""
        end = time.monotonic() + seconds
        while True:
            for m in list(self.received):
                if cond(m):
                    return m
            if time.monotonic() > end:
                return None
            time.sleep(0.02)

    def __enter__(self) -> "PtyReader":
        self._thread.start()
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            time.sleep(0.3)
        self._stop.set()
        self._thread.join(2)
        os.close(self._master)
        os.close(self._slave)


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
                    finish: bool = True, with_truth: bool = True,
                    times_ns: list[int] | None = None, images: dict[int, bytes] | None = None,
                    infos: dict[int, bytes] | None = None) -> list[bytes]:
    """Write an MCAP recording of `n` frames; frames in `corrupt` carry garbage instead of a JPEG,
    frames in `images` those bytes, and `infos` replaces frames' /ground_truth/info bytes.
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
        t = T0_NS + (times_ns[i] if times_ns is not None else i * period_ns)
        data = b"\xff\xd8\xff\xe0 not really a jpeg" + bytes(range(50)) if i in corrupt \
            else (images or {}).get(i) or jpeg(pano_image(i, width, height))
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
            writer.add_message(info_ch, t, (infos or {}).get(i) or json.dumps(info).encode(), t,
                               sequence=i)
    if finish:
        writer.finish()
    else:
        writer.flush()
    fh.close()
    return payloads


# ---------------------------------------------------------------------------- a tiny bundle
CROP = {"hfov_deg": 120.0, "width": 64, "height": 64}
DESC_DIM, FEAT_DIM = 32, 16


def _stage1_model(path: Path, seed: int = 0, nan_on_black: bool = False) -> None:
    """A small stage-1 graph honouring the contract: image [N,3,64,64] -> 8x8 average pool ->
    descriptor = L2norm(flat @ W1) [N,32], feature = flat @ W2 [N,16]. `nan_on_black` divides
    the raw descriptor by the image's maximum first: the same descriptor for any image but an
    all-black one, whose descriptor is then NaN (as a broken model's output may be)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    flat = 3 * 8 * 8
    w1 = rng.standard_normal((flat, DESC_DIM)).astype(np.float32)
    w2 = rng.standard_normal((flat, FEAT_DIM)).astype(np.float32) * 0.1
    mean = np.full((1, 3, 1, 1), 0.5, np.float32)
    nodes = [
        helper.make_node("Sub", ["image", "mean"], ["centred"]),        # normalization inside
        helper.make_node("AveragePool", ["centred"], ["pooled"], kernel_shape=[8, 8],
                         strides=[8, 8]),
        helper.make_node("Flatten", ["pooled"], ["flat"], axis=1),
        helper.make_node("MatMul", ["flat", "w1"], ["raw0"]),
        *([helper.make_node("ReduceMax", ["image"], ["peak"], keepdims=0),
           helper.make_node("Div", ["raw0", "peak"], ["raw"])] if nan_on_black else
          [helper.make_node("Identity", ["raw0"], ["raw"])]),
        helper.make_node("LpNormalization", ["raw"], ["descriptor"], axis=1, p=2),
        helper.make_node("MatMul", ["flat", "w2"], ["feature"]),
    ]
    graph = helper.make_graph(
        nodes, "stage1_tiny",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 64, 64])],
        [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, ["N", DESC_DIM]),
         helper.make_tensor_value_info("feature", TensorProto.FLOAT, ["N", FEAT_DIM])],
        [numpy_helper.from_array(w1, "w1"), numpy_helper.from_array(w2, "w2"),
         numpy_helper.from_array(mean, "mean")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _stage2_model(path: Path) -> None:
    """A stand-in stage 2 with the contract's IO: position = weighted mean of the three
    reference positions (0.5 retrieved, 0.3 previous frame, 0.2 the one before). The features and azimuths
    enter through a zero-weighted term so they stay live inputs."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    weights = np.array([[[0.5], [0.3], [0.2]]], np.float32)
    zero = np.zeros((1,), np.float32)
    nodes = [
        helper.make_node("Mul", ["ref_positions", "w"], ["weighted"]),
        helper.make_node("ReduceSum", ["weighted", "axes1"], ["mean"], keepdims=0),
        helper.make_node("ReduceSum", ["query_feature", "axes1"], ["qsum"], keepdims=1),
        helper.make_node("ReduceSum", ["azimuths", "axes1"], ["asum"], keepdims=1),
        helper.make_node("ReduceSum", ["ref_features", "axes12"], ["rsum"], keepdims=0),
        helper.make_node("Unsqueeze", ["rsum", "axes1"], ["rsum2"]),
        helper.make_node("Add", ["qsum", "asum"], ["s1"]),
        helper.make_node("Add", ["s1", "rsum2"], ["s2"]),
        helper.make_node("Mul", ["s2", "zero"], ["nothing"]),
        helper.make_node("Add", ["mean", "nothing"], ["position"]),
        # like the real graph: p_init (here the retrieved reference) and similarity weights
        helper.make_node("Gather", ["ref_positions", "zero_i"], ["p_init"], axis=1),
        helper.make_node("Shape", ["ref_positions"], ["rp_shape"]),
        helper.make_node("Slice", ["rp_shape", "zero_i1", "one_i1"], ["n1"]),
        helper.make_node("Concat", ["n1", "three_i1"], ["w_shape"], axis=0),
        helper.make_node("Expand", ["w_row", "w_shape"], ["weights"]),
    ]
    graph = helper.make_graph(
        nodes, "stage2_tiny",
        [helper.make_tensor_value_info("query_feature", TensorProto.FLOAT, ["N", FEAT_DIM]),
         helper.make_tensor_value_info("ref_features", TensorProto.FLOAT, ["N", 3, FEAT_DIM]),
         helper.make_tensor_value_info("ref_positions", TensorProto.FLOAT, ["N", 3, 2]),
         helper.make_tensor_value_info("azimuths", TensorProto.FLOAT, ["N", 4])],
        [helper.make_tensor_value_info("position", TensorProto.FLOAT, ["N", 2]),
         helper.make_tensor_value_info("p_init", TensorProto.FLOAT, ["N", 2]),
         helper.make_tensor_value_info("weights", TensorProto.FLOAT, ["N", 3])],
        [numpy_helper.from_array(weights, "w"), numpy_helper.from_array(zero, "zero"),
         numpy_helper.from_array(np.array(0, np.int64), "zero_i"),
         numpy_helper.from_array(np.array([0], np.int64), "zero_i1"),
         numpy_helper.from_array(np.array([1], np.int64), "one_i1"),
         numpy_helper.from_array(np.array([3], np.int64), "three_i1"),
         numpy_helper.from_array(np.array([[0.5, 0.3, 0.2]], np.float32), "w_row"),
         numpy_helper.from_array(np.array([1], np.int64), "axes1"),
         numpy_helper.from_array(np.array([1, 2], np.int64), "axes12")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def crop_for_map(pano: np.ndarray, yaw: float) -> np.ndarray:
    from proteus_edge.calib.equirect import CropSpec, crop

    return crop(pano, CropSpec(float(yaw), 0.0, CROP["hfov_deg"], CROP["width"], CROP["height"]))


def build_bundle(out: Path, panos: list[np.ndarray], positions: list[tuple[float, float]],
                 decks: list[str], yaws=(0, 60, 120, 180, 240, 300), view_offsets=None,
                 nan_on_black: bool = False) -> Path:
    """A complete bundle: the two tiny graphs, a map of every pano's six crops computed with the
    bundle's own stage 1 (as export does), calib.yaml, and a manifest with sha256s. With
    `view_offsets` (e.g. (0, 180)) the map carries view_partners and the manifest the retrieval
    views, as export writes them."""
    import hashlib
    import onnxruntime as ort

    from proteus_edge.calib.camera import CameraModel, save_calib
    from proteus_edge.core.ship import XHZ_DECKS, CoordNorm

    out.mkdir(parents=True, exist_ok=True)
    _stage1_model(out / "stage1.onnx", nan_on_black=nan_on_black)
    _stage2_model(out / "stage2.onnx")
    sess = ort.InferenceSession(str(out / "stage1.onnx"), providers=["CPUExecutionProvider"])
    descs, feats, pos, yaw_out, deck_out, ids = [], [], [], [], [], []
    for i, (pano, xy, deck) in enumerate(zip(panos, positions, decks)):
        for yaw in yaws:
            c = crop_for_map(pano, yaw)
            x = (cv2.cvtColor(c, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)
            d, f = sess.run(["descriptor", "feature"], {"image": x.transpose(2, 0, 1)[None]})
            descs.append(d[0]); feats.append(f[0]); pos.append(xy); yaw_out.append(yaw)
            deck_out.append(XHZ_DECKS.by_name(deck).index); ids.append(f"{i:06d}@yaw{yaw}")
    positions_arr = np.asarray(pos, np.float32)
    norm = CoordNorm.fit(positions_arr)
    extra = {}
    if view_offsets is not None:
        from proteus_edge.core.views import partner_rows

        frame_of = np.repeat(np.arange(len(panos)), len(yaws))
        extra["view_partners"] = partner_rows(frame_of, np.asarray(yaw_out), view_offsets)
    np.savez(out / "map.npz", descriptors=np.asarray(descs, np.float16),
             features=np.asarray(feats, np.float16), positions=positions_arr,
             yaw=np.asarray(yaw_out, np.int16), deck=np.asarray(deck_out, np.int8),
             source_ids=np.asarray(ids), **extra)
    camera = CameraModel("pinhole", 320, 240, [[160.0, 0, 159.5], [0, 160.0, 119.5], [0, 0, 1]],
                         [0.0, 0.0, 0.0, 0.0], mount_yaw_deg=0.0, mount_pitch_deg=0.0)
    save_calib(out / "calib.yaml", camera)
    files = {}
    for name in ("stage1.onnx", "stage2.onnx", "map.npz", "calib.yaml"):
        data = (out / name).read_bytes()
        files[name] = {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
    manifest = {
        "format_version": 1, "precision": "fp32",
        "contract": {
            "stage1": {"input": {"image": {"dtype": "float32", "shape": ["N", 3, 64, 64]}},
                       "outputs": {"descriptor": {"shape": ["N", DESC_DIM]},
                                   "feature": {"shape": ["N", FEAT_DIM]}}},
            "stage2": {"inputs": {"query_feature": {}, "ref_features": {}, "ref_positions": {},
                                  "azimuths": {}},
                       "output": {"position": {"shape": ["N", 2]}}}},
        "crop": CROP, "coord_norm": norm.to_dict(), "decks": XHZ_DECKS.to_dict(),
        "calibration": {"pano_yaw_deg": 0.0}, "files": files, "latency_budget_ms": 50,
    }
    if view_offsets is not None:
        manifest["retrieval"] = {"view_offsets_deg": list(view_offsets)}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return out

"""The ship in the run log: `run --log` writes the map scene and the deck frames once and a
marker per frame for the estimate and the ground truth; read back by both MCAP readers (Python
mcap with CRC validation, the Rust mcap crate) and decoded with the Foxglove schemas, the log's
own (for the Rust reader's bytes) and the package's. The layout opens what the log holds, and the
renderer draws it."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge_testkit import build_bundle, pano_image, truth_xy, write_recording
from proteus_edge.core import scene, topics
from proteus_edge.core.ship import XHZ_DECKS

N = 12          # frames of the recording (L2), each mapped; plus L1_REFS map places on L1
L1_REFS = 6
EXITS = {"L1": [[16.5, -25.0]], "L2": [[16.5, 25.0]]}
SCENE_TOPICS = (topics.MAP_SCENE, topics.MAP_FRAMES, topics.EST_MARKER, topics.GROUND_TRUTH_MARKER)
LAYOUT = os.path.join(os.path.dirname(__file__), "..", "..", "deploy", "foxglove-layout.json")


def l1_xy(k: int) -> tuple[float, float]:
    return 2.0 * k, -25.0 - 0.5 * k


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    rec = root / "rec.mcap"
    write_recording(rec, n=N)
    panos = [pano_image(i) for i in range(N + L1_REFS)]
    bundle = build_bundle(root / "bundle", panos,
                          [truth_xy(i) for i in range(N)] + [l1_xy(k) for k in range(L1_REFS)],
                          ["L2"] * N + ["L1"] * L1_REFS)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["deck_exits"] = EXITS
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    log = root / "run.mcap"
    result = subprocess.run([sys.executable, "-m", "proteus_edge", "run", "--allow-unsigned",
                             "--bundle", str(bundle), "--source", str(rec), "--speed", "max",
                             "--log", str(log)], capture_output=True, text=True, timeout=120,
                            env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    assert result.returncode == 0, result.stderr
    return log


def _python_reader(path):
    """(topic, log_time, decoded) of every message: protobuf through mcap-protobuf-support
    (the schema stored in the log), JSON parsed."""
    out = []
    with open(path, "rb") as fh:
        factory = DecoderFactory()
        for schema, channel, message in make_reader(fh, validate_crcs=True).iter_messages():
            data = factory.decoder_for("protobuf", schema)(message.data) \
                if channel.message_encoding == "protobuf" else json.loads(message.data)
            out.append((channel.topic, message.log_time, schema.name, data))
    return out


def _rust_reader(mcap_check, path):
    """The scene topics as the Rust reader found them, each decoded with the FileDescriptorSet
    that reader returned for its schema (not the one Python read)."""
    rust = mcap_check(path, dump=SCENE_TOPICS)
    assert rust["ok"], rust
    classes = {}
    for sid, s in rust["dump"]["schemas"].items():
        assert s["encoding"] == "protobuf"
        fds = descriptor_pb2.FileDescriptorSet.FromString(bytes.fromhex(s["data"]))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        classes[sid] = (s["name"], message_factory.GetMessageClass(
            pool.FindMessageTypeByName(s["name"])))
    out = []
    for m in rust["dump"]["messages"]:
        name, cls = classes[str(m["schema_id"])]
        out.append((m["topic"], m["log_time"], name, cls.FromString(bytes.fromhex(m["data"]))))
    return rust, out


def test_both_readers_decode_the_same_scene(run_log, mcap_check):
    py = [m for m in _python_reader(run_log) if m[0] in SCENE_TOPICS]
    rust, rs = _rust_reader(mcap_check, run_log)
    assert len(py) == len(rs) == sum(rust["topics"][t] for t in SCENE_TOPICS)
    names = {topics.MAP_FRAMES: "foxglove.FrameTransforms"}
    package = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransforms": FrameTransforms}
    for (t1, lt1, n1, m1), (t2, lt2, n2, m2) in zip(py, rs):
        assert (t1, lt1, n1) == (t2, lt2, n2)
        assert n1 == names.get(t1, "foxglove.SceneUpdate")
        # one content through three decoders: the log's schema in each reader, the package's
        data = m1.SerializeToString(deterministic=True)
        assert m2.SerializeToString(deterministic=True) == data
        assert package[n1].FromString(data).SerializeToString(deterministic=True) == data
    assert rust["topics"][topics.MAP_SCENE] == rust["topics"][topics.MAP_FRAMES] == 1
    assert rust["topics"][topics.EST_MARKER] == rust["topics"][topics.GROUND_TRUTH_MARKER] == N


def test_the_map_scene_draws_the_decks_the_map_holds(run_log):
    msgs = _python_reader(run_log)
    first_frame = min(lt for t, lt, _, _ in msgs if t == topics.EST_DECK)
    (t_tf, tf), = [(lt, m) for t, lt, _, m in msgs if t == topics.MAP_FRAMES]
    (t_sc, sc), = [(lt, m) for t, lt, _, m in msgs if t == topics.MAP_SCENE]
    assert t_tf == t_sc == first_frame           # once, at the start of the frames' timeline
    frames = {f.child_frame_id: f for f in tf.transforms}
    assert set(frames) == {scene.deck_frame(d.name) for d in XHZ_DECKS.decks}
    for d in XHZ_DECKS.decks:
        f = frames[scene.deck_frame(d.name)]
        assert f.parent_frame_id == "ship" and f.translation.y == d.y_offset
        assert (f.rotation.x, f.rotation.y, f.rotation.z, f.rotation.w) == (0, 0, 0, 1)
    ids = [e.id for e in sc.entities]
    assert len(ids) == len(set(ids))
    entities = {e.id: e for e in sc.entities}
    decks = sorted({e.id.split("/")[0] for e in sc.entities})
    assert decks == ["L1", "L2"]                  # the decks the map has references on
    for deck, refs in (("L1", [l1_xy(k) for k in range(L1_REFS)]),
                       ("L2", [truth_xy(i) for i in range(N)])):
        off = XHZ_DECKS.by_name(deck).y_offset
        plan = entities[f"{deck}/plan"]
        assert plan.frame_id == scene.deck_frame(deck)
        assert {m.key: m.value for m in plan.metadata}["what"] == "survey footprint"
        (line,) = plan.lines
        seg = np.array([(p.x, p.y) for p in line.points]).reshape(-1, 2, 2)
        assert line.type == line.LINE_LIST and len(seg) >= 4
        # the outline runs at the footprint radius around the references (deck-local)
        local = np.array(refs) - (0, off)
        dist = np.hypot(*(seg.reshape(-1, 1, 2) - local[None]).transpose(2, 0, 1)).min(axis=1)
        tol = 2 * scene.FOOTPRINT_CELL_M
        assert np.all(np.abs(dist - scene.FOOTPRINT_RADIUS_M) < tol), dist
        # each place once (the map holds six views of it), where the map has it
        spheres = np.array([(s.pose.position.x, s.pose.position.y)
                            for s in entities[f"{deck}/references"].spheres])
        assert spheres + (0, off) == pytest.approx(np.array(refs, np.float32), abs=1e-5)
        exits = [(c.pose.position.x, c.pose.position.y + off)
                 for c in entities[f"{deck}/exits"].cylinders]
        assert exits == [tuple(EXITS[deck][0])]
        assert [t.text for t in entities[f"{deck}/label"].texts] == [deck]


def test_estimate_and_truth_are_distinct_entities_coloured_by_status(run_log):
    msgs = _python_reader(run_log)
    status = [(lt, m) for t, lt, _, m in msgs if t == topics.EST_STATUS]
    est = {lt: m for t, lt, _, m in msgs if t == topics.EST_MARKER}
    truth = {lt: m for t, lt, _, m in msgs if t == topics.GROUND_TRUTH_MARKER}
    seen = set()
    for i, (lt, s) in enumerate(status):
        (e,), (g,) = est[lt].entities, truth[lt].entities
        assert (e.id, g.id, e.frame_id, g.frame_id) == ("estimate", "ground_truth", "ship", "ship")
        c = e.spheres[0].color
        assert (c.r, c.g, c.b, c.a) == pytest.approx(scene.STATUS_COLOURS[s["status"]])
        seen.add(s["status"])
        p = e.spheres[0].pose.position
        assert (p.x, p.y) == pytest.approx((s["x"], s["y"]))
        c, p = g.spheres[0].color, g.spheres[0].pose.position
        assert (c.r, c.g, c.b, c.a) == pytest.approx(scene.TRUTH_COLOUR)
        assert (p.x, p.y) == pytest.approx(truth_xy(i))
        assert len(g.arrows) == 1                 # the truth knows its heading (10° a frame)
        yaw = np.degrees(2 * np.arctan2(g.arrows[0].pose.orientation.z,
                                        g.arrows[0].pose.orientation.w))
        assert yaw == pytest.approx(10.0 * i)
    assert len(seen) >= 2, seen                   # the colours tell statuses apart


def test_the_layout_opens_what_the_log_holds(run_log):
    layout = json.loads(open(LAYOUT).read())
    configs = layout["configById"]

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    panels = leaves(layout["layout"])
    assert sorted(panels) == sorted(configs)
    kinds = {p.split("!")[0] for p in panels}
    assert kinds >= {"3D", "Image", "Plot", "StateTransitions"}
    msgs = _python_reader(run_log)
    logged = {t for t, *_ in msgs} | {topics.THUMBNAIL}     # thumbnails: with --thumbnails
    three_d = next(c for p, c in configs.items() if p.startswith("3D!"))
    assert set(three_d["topics"]) >= set(SCENE_TOPICS) - {topics.MAP_FRAMES}
    assert set(three_d["topics"]) <= logged
    assert three_d["followTf"] == "ship"
    image = next(c for p, c in configs.items() if p.startswith("Image!"))
    assert image["imageMode"]["imageTopic"] == topics.THUMBNAIL
    status = [m for t, _, _, m in msgs if t == topics.EST_STATUS]
    paths = [p["value"] for c in configs.values() for p in c.get("paths", [])]
    assert any("error_m" in p for p in paths) and any("confidence" in p for p in paths)
    assert any("latency_ms" in p for p in paths) and any(p.endswith(".status") for p in paths)
    for path in paths:                # every plotted field is in the status the log holds
        topic, *fields = path.split(".")
        assert topic == topics.EST_STATUS, path
        value = status[0]
        for f in fields:
            value = value[f]
        assert isinstance(value, (int, float, str)), path


def test_the_renderer_draws_the_logged_scene(run_log, tmp_path):
    png = tmp_path / "scene.png"
    result = subprocess.run([sys.executable, "-m", "proteus_edge.edge.scene_png", str(run_log),
                             str(png)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    image = cv2.imread(str(png))
    assert image is not None and image.shape[0] > 200 and image.shape[1] > 200
    # a log without the scene is refused in one line
    bare = tmp_path / "bare.mcap"
    write_recording(bare, n=2)
    result = subprocess.run([sys.executable, "-m", "proteus_edge.edge.scene_png", str(bare),
                             str(tmp_path / "no.png")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip() == f"scene_png: error: the log has no {topics.MAP_SCENE} " \
                                    "scene to draw"

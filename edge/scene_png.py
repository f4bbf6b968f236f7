"""Draw the ship as a log holds it: the map scene, the deck frames and the markers of the
estimate and the ground truth, decoded from the log's messages with the Foxglove schemas, in
plan view (matplotlib, from the `sim` extra).

    python -m proteus_edge.edge.scene_png run.mcap scene.png
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from proteus_edge.core import topics
from proteus_edge.core.errors import UserError
from proteus_edge.core.scene import ROOT_FRAME

SCHEMAS = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransforms": FrameTransforms}
SCENE_TOPICS = (topics.MAP_SCENE, topics.MAP_FRAMES, topics.EST_MARKER, topics.GROUND_TRUTH_MARKER)


@dataclass
class LogScene:
    """The scene messages of a log, decoded: the latest map entities by id, the frames'
    translations in `ship`, and every marker in log order as (t_ns, x, y, rgba)."""
    entities: dict = field(default_factory=dict)
    frames: dict = field(default_factory=dict)
    markers: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)


def read_scene(path: str | Path) -> LogScene:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path} does not exist")
    out = LogScene()
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise UserError(f"{path} is not an MCAP file (bad magic bytes)")
        fh.seek(0)
        for schema, channel, message in make_reader(fh).iter_messages(topics=SCENE_TOPICS):
            cls = SCHEMAS.get(schema.name if schema else "")
            if cls is None or channel.message_encoding != "protobuf":
                raise UserError(f"{path}: {channel.topic} is not a Foxglove protobuf topic")
            msg = cls.FromString(message.data)
            out.counts[channel.topic] = out.counts.get(channel.topic, 0) + 1
            if cls is FrameTransforms:
                for tf in msg.transforms:
                    if tf.parent_frame_id == ROOT_FRAME:
                        out.frames[tf.child_frame_id] = (tf.translation.x, tf.translation.y)
            elif channel.topic == topics.MAP_SCENE:
                out.entities.update({e.id: e for e in msg.entities})
            else:
                for e in msg.entities:
                    p, c = e.spheres[0].pose.position, e.spheres[0].color
                    out.markers.setdefault(e.id, []).append(
                        (message.log_time, p.x, p.y, (c.r, c.g, c.b, c.a)))
    return out


def render(scene: LogScene, out: str | Path, dpi: int = 80) -> Path:
    try:
        import matplotlib  # noqa: PLC0415
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
        from matplotlib.collections import LineCollection  # noqa: PLC0415
    except ImportError:
        raise UserError("drawing the scene needs matplotlib: pip install proteus-edge[sim]") \
            from None
    if not scene.entities:
        raise UserError(f"the log has no {topics.MAP_SCENE} scene to draw")

    # one panel per deck frame (top deck first), its entities in deck-local metres; the
    # markers (frame ship) go through /tf into the frame of the deck whose plan holds them
    decks: dict[str, list] = {}
    for e in scene.entities.values():
        if e.frame_id not in scene.frames:
            raise UserError(f"entity {e.id} is in frame {e.frame_id}, which {topics.MAP_FRAMES} "
                            "does not place")
        decks.setdefault(e.frame_id, []).append(e)
    order = sorted(decks, key=lambda f: -scene.frames[f][1])
    boxes = {}
    for f in order:
        pts = [(p.x, p.y) for e in decks[f] for line in e.lines for p in line.points] + \
              [(s.pose.position.x, s.pose.position.y) for e in decks[f] for s in e.spheres]
        pts = np.array(pts or [(0.0, 0.0)])
        boxes[f] = (pts.min(axis=0) - 2.0, pts.max(axis=0) + 2.0)
    x_lo = min(boxes[f][0][0] for f in order)
    x_hi = max(boxes[f][1][0] for f in order)
    heights = [boxes[f][1][1] - boxes[f][0][1] for f in order]
    fig, axes = plt.subplots(len(order), 1, squeeze=False, sharex=True, figsize=(
        7.0, 1.0 + 6.2 * sum(heights) / (x_hi - x_lo)), gridspec_kw={"height_ratios": heights})
    kinds = set()
    tracks = {k: scene.markers.get(k, []) for k in ("ground_truth", "estimate")}
    for ax, f in zip(axes[:, 0], order):
        lo, hi = boxes[f]
        off = np.asarray(scene.frames[f])
        for e in decks[f]:
            kinds |= {m.value for m in e.metadata if m.key == "what"}
            for line in e.lines:
                seg = np.array([(p.x, p.y) for p in line.points]).reshape(-1, 2, 2)
                c = line.color
                ax.add_collection(LineCollection(seg, colors=[(c.r, c.g, c.b, c.a)],
                                                 linewidths=0.8))
            if e.spheres:
                xy = np.array([(s.pose.position.x, s.pose.position.y) for s in e.spheres])
                c = e.spheres[0].color
                ax.scatter(xy[:, 0], xy[:, 1], s=1.5, color=(c.r, c.g, c.b, c.a), linewidths=0)
            if e.cylinders:
                xy = np.array([(s.pose.position.x, s.pose.position.y) for s in e.cylinders])
                c = e.cylinders[0].color
                ax.scatter(xy[:, 0], xy[:, 1], s=50, marker="^", color=(c.r, c.g, c.b, c.a),
                           label="deck exit", zorder=2)
            for t in e.texts:
                ax.set_ylabel(f"{t.text}  y (m)")
        for name, track in tracks.items():
            if not track:
                continue
            xy = np.array([(x, y) for _, x, y, _ in track]) - off
            here = np.all((xy >= lo) & (xy <= hi), axis=1)
            if name == "ground_truth":      # a line, broken where the walk is on another deck
                xy_line = np.where(here[:, None], xy, np.nan)
                ax.plot(xy_line[:, 0], xy_line[:, 1], "-", color=track[0][3], lw=1.2,
                        label="ground truth", zorder=3)
            else:
                rgba = np.array([c for *_, c in track])[here]
                ax.scatter(xy[here, 0], xy[here, 1], s=10, c=rgba, zorder=4,
                           label="estimate (colour = status)")
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.2)
    axes[-1, 0].set_xlabel("x (m), deck frames placed by /tf")
    handles = {}
    for ax in axes[:, 0]:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    if handles:
        fig.legend(handles.values(), handles.keys(), loc="upper right", fontsize=7, ncol=3)
    plan = " / ".join(sorted(k for k in kinds if k in ("walls", "survey footprint")))
    fig.suptitle(f"{topics.MAP_SCENE} as logged: plans ({plan}), references, exits",
                 fontsize=9, x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.96), h_pad=0.3)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m proteus_edge.edge.scene_png",
                                 description="Draw the scene a run log holds (plan view PNG).")
    ap.add_argument("log", help="an MCAP written by `run --log` or the simulator")
    ap.add_argument("out", help="the PNG to write")
    ap.add_argument("--dpi", type=int, default=80)
    args = ap.parse_args(argv)
    try:
        print(render(read_scene(args.log), args.out, args.dpi))
    except UserError as exc:
        print(f"scene_png: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

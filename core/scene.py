"""The ship as Foxglove draws it: the map scene (`foxglove.SceneUpdate`), the deck frames
(`foxglove.FrameTransforms`) and the per-frame markers of the estimate and the ground truth,
shared by the run log (edge/mcap_log.py) and the simulator's recordings (sim/writer.py).

Frames: `ship` is the root (the frame poses are logged in); every deck has a frame
`deck_<name>` translated by the deck's Y offset, so a deck's drawing is in deck-local metres.
Entities of the map scene, per deck: `<deck>/plan` (the floor plan as line segments: the vessel's
walls where the recording's maker knows them, otherwise the outline of the surveyed area, the
reference positions grown by `FOOTPRINT_RADIUS_M`; the entity's metadata says which),
`<deck>/references` (one sphere per distinct reference position), `<deck>/exits` (where the
survey changed deck) and `<deck>/label`. The scene is written once, at the start of a log.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from proteus_edge.core.ship import DeckTable

ROOT_FRAME = "ship"
FOOTPRINT_RADIUS_M = 1.0      # the surveyed area: reference positions grown by this much
FOOTPRINT_CELL_M = 0.25
REFERENCE_MERGE_M = 0.05      # the map's views of one place share a position: drawn once

# RGBA 0..1; the status colours are the ones the layout's state panel and the renderer use
STATUS_COLOURS = {"ok": (0.16, 0.68, 0.30, 1.0), "coarse": (0.95, 0.62, 0.10, 1.0),
                  "lost": (0.85, 0.15, 0.15, 1.0)}
TRUTH_COLOUR = (0.15, 0.40, 0.95, 1.0)
PLAN_COLOUR = {"walls": (0.25, 0.25, 0.25, 1.0), "survey footprint": (0.45, 0.45, 0.50, 1.0)}
REFERENCE_COLOUR = (0.55, 0.55, 0.60, 0.8)
EXIT_COLOUR = (0.60, 0.20, 0.75, 1.0)


def deck_frame(deck: str) -> str:
    return f"deck_{deck}"


@dataclass
class DeckPlan:
    """What the scene draws of one deck, deck-local metres."""
    deck: str
    plan: np.ndarray            # [n, 2, 2] line segments
    plan_kind: str              # "walls" | "survey footprint"
    references: np.ndarray      # [m, 2]
    exits: np.ndarray           # [e, 2]


def footprint_outline(xy: np.ndarray, radius: float = FOOTPRINT_RADIUS_M,
                      cell: float = FOOTPRINT_CELL_M) -> np.ndarray:
    """The outline of the area within `radius` of the points `xy` [n, 2] as line segments
    [k, 2, 2]: a raster of the points, grown by the radius, its contours simplified to ~cell."""
    import cv2  # noqa: PLC0415  (only the map scene needs it)

    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if not len(xy):
        return np.zeros((0, 2, 2))
    pad = radius + 2 * cell
    lo = xy.min(axis=0) - pad
    size = np.ceil((xy.max(axis=0) + pad - lo) / cell).astype(int) + 1
    grid = np.zeros((size[1], size[0]), np.uint8)
    ij = np.round((xy - lo) / cell).astype(int)
    grid[ij[:, 1], ij[:, 0]] = 255
    r = int(round(radius / cell))
    grid = cv2.dilate(grid, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    contours, _ = cv2.findContours(grid, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    segments = []
    for c in contours:
        c = cv2.approxPolyDP(c, 1.0, True).reshape(-1, 2).astype(np.float64) * cell + lo
        if len(c) >= 2:
            segments += [(c[i], c[(i + 1) % len(c)]) for i in range(len(c))]
    return np.array(segments, np.float64).reshape(-1, 2, 2)


def distinct_points(xy: np.ndarray, merge: float = REFERENCE_MERGE_M) -> np.ndarray:
    """`xy` [n, 2] with points that round to the same `merge` cell kept once, in first order."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    _, first = np.unique(np.round(xy / merge).astype(np.int64), axis=0, return_index=True)
    return xy[np.sort(first)]


def plans_from_map(decks: DeckTable, positions: np.ndarray, deck_index: np.ndarray,
                   exits: dict | None, walls: dict | None = None) -> list[DeckPlan]:
    """Each deck's plan from what a map carries: ship-frame reference positions with their deck
    index, the deck exits ({deck name: [[x, y], ...]}, ship frame), and, where known, the
    vessel's walls ({deck name: [n, 2, 2] deck-local segments}); without walls the plan is the
    outline of the surveyed area."""
    positions = np.asarray(positions, np.float64).reshape(-1, 2)
    deck_index = np.asarray(deck_index).reshape(-1)
    plans = []
    for d in decks.decks:
        refs = decks.to_local(d.name, distinct_points(positions[deck_index == d.index]))
        ex = decks.to_local(d.name, np.asarray((exits or {}).get(d.name, []), np.float64)
                            .reshape(-1, 2))
        if walls is not None and d.name in walls:
            plan, kind = np.asarray(walls[d.name], np.float64).reshape(-1, 2, 2), "walls"
        else:
            plan, kind = footprint_outline(refs), "survey footprint"
        if len(refs) or len(plan):
            plans.append(DeckPlan(d.name, plan, kind, refs, ex))
    return plans


def _colour(c, rgba) -> None:
    c.r, c.g, c.b, c.a = rgba


def _stamp(msg, t_ns: int) -> None:
    msg.timestamp.FromNanoseconds(int(t_ns))


def frame_transforms(decks: DeckTable, t_ns: int) -> FrameTransforms:
    msg = FrameTransforms()
    for d in decks.decks:
        tf = msg.transforms.add(parent_frame_id=ROOT_FRAME, child_frame_id=deck_frame(d.name))
        _stamp(tf, t_ns)
        tf.translation.y = d.y_offset
        tf.rotation.w = 1.0
    return msg


def map_scene(plans: list[DeckPlan], t_ns: int) -> SceneUpdate:
    msg = SceneUpdate()
    for p in plans:
        frame = deck_frame(p.deck)

        def entity(suffix: str, what: str):
            e = msg.entities.add(frame_id=frame, id=f"{p.deck}/{suffix}")
            _stamp(e, t_ns)
            e.metadata.add(key="deck", value=p.deck)
            e.metadata.add(key="what", value=what)
            return e

        e = entity("plan", p.plan_kind)
        line = e.lines.add(type=LinePrimitive.LINE_LIST, thickness=0.08, scale_invariant=False)
        line.pose.orientation.w = 1.0
        _colour(line.color, PLAN_COLOUR[p.plan_kind])
        for a, b in p.plan:
            line.points.add(x=a[0], y=a[1])
            line.points.add(x=b[0], y=b[1])
        e = entity("references", "reference positions")
        for x, y in p.references:
            s = e.spheres.add()
            s.pose.position.x, s.pose.position.y = x, y
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = 0.15
            _colour(s.color, REFERENCE_COLOUR)
        e = entity("exits", "deck exits")
        for x, y in p.exits:
            c = e.cylinders.add()
            c.pose.position.x, c.pose.position.y, c.pose.position.z = x, y, 0.5
            c.pose.orientation.w = 1.0
            c.size.x, c.size.y, c.size.z = 0.8, 0.8, 1.0
            c.bottom_scale = c.top_scale = 1.0
            _colour(c.color, EXIT_COLOUR)
        e = entity("label", "deck name")
        lo = p.plan.reshape(-1, 2).min(axis=0) if len(p.plan) else p.references.min(axis=0)
        t = e.texts.add(text=p.deck, font_size=2.0, billboard=True, scale_invariant=False)
        t.pose.position.x, t.pose.position.y = float(lo[0]) - 2.0, float(lo[1])
        t.pose.orientation.w = 1.0
        _colour(t.color, (0.1, 0.1, 0.1, 1.0))
    return msg


def marker(entity_id: str, t_ns: int, x: float, y: float, rgba, heading_deg: float | None = None
           ) -> SceneUpdate:
    """One entity in frame `ship` at (x, y): a sphere, and an arrow along the heading when known."""
    msg = SceneUpdate()
    e = msg.entities.add(frame_id=ROOT_FRAME, id=entity_id)
    _stamp(e, t_ns)
    s = e.spheres.add()
    s.pose.position.x, s.pose.position.y, s.pose.position.z = x, y, 0.3
    s.pose.orientation.w = 1.0
    s.size.x = s.size.y = s.size.z = 0.6
    _colour(s.color, rgba)
    if heading_deg is not None and math.isfinite(heading_deg):
        a = e.arrows.add(shaft_length=0.9, shaft_diameter=0.12, head_length=0.4,
                         head_diameter=0.3)
        a.pose.position.x, a.pose.position.y, a.pose.position.z = x, y, 0.3
        half = math.radians(heading_deg) / 2.0
        a.pose.orientation.z, a.pose.orientation.w = math.sin(half), math.cos(half)
        _colour(a.color, rgba)
    return msg

"""Floor plan per deck (PNG) with the walked routes drawn: rooms from the lighting room grid,
walls where neighbouring cells belong to different rooms, one colour per run."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from proteus_edge.core.ship import XHZ_DECKS
from proteus_edge.sim.vessel import HULL_HALF

COLOURS = [(200, 60, 20), (20, 140, 230), (40, 170, 60), (160, 40, 180)]   # BGR per run


def draw_deck(vessel, runs, level: str) -> np.ndarray:
    g = vessel.grid
    li = g.levels.index(level)
    rooms = g.grid[li]
    img = np.full(rooms.shape + (3,), 255, np.uint8)
    img[rooms > 0] = (235, 235, 235)
    wall = np.zeros_like(rooms, bool)
    wall[:, 1:] |= rooms[:, 1:] != rooms[:, :-1]
    wall[1:, :] |= rooms[1:, :] != rooms[:-1, :]
    img[wall] = (60, 60, 60)
    img = img[::-1].copy()                               # image up = ship +Y (port is down)
    scale = 1.0 / g.RES

    def px(x, y):
        return int(round((x - g.x0) * scale)), int(round(rooms.shape[0] - 1 - (y - g.y0) * scale))

    # hull outline on every deck; the open-deck areas of L2 (front deck) and L3 (bridge wing)
    open_x = {"L2": -vessel.Lo, "L3": -2.5}.get(level)
    if open_x is not None:
        cv2.rectangle(img, px(open_x, HULL_HALF), px(0.0, -HULL_HALF), (225, 240, 215), -1)
        cv2.putText(img, "open deck", px(open_x + 0.3, HULL_HALF - 1.0), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, (60, 120, 60), 1, cv2.LINE_AA)
    cv2.rectangle(img, px(-vessel.Lo, HULL_HALF), px(vessel.X1 + 0.5, -HULL_HALF), (90, 60, 30), 2)
    for i, run in enumerate(runs):
        pts = [px(p.x, p.y) for p in run.poses if p.deck == level]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, COLOURS[i % len(COLOURS)], 2, cv2.LINE_AA)
            cv2.circle(img, pts[0], 5, COLOURS[i % len(COLOURS)], -1)
    pad = np.full((60, img.shape[1], 3), 255, np.uint8)
    img = np.concatenate([pad, img])
    scenes = "/".join(XHZ_DECKS.by_name(level).scenes)
    cv2.putText(img, f"{level} (scene {scenes})  1 m = {int(scale)} px, +x right, +y up",
                (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    x = 10
    for i, run in enumerate(runs):
        cv2.putText(img, run.name, (x, 48), cv2.FONT_HERSHEY_SIMPLEX, 0.55, COLOURS[i % len(COLOURS)], 2)
        x += 140
    return img


def draw_all(vessel, runs, out_dir: Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for level in ("L0", "L1", "L2", "L3"):
        p = out_dir / f"{level}.png"
        cv2.imwrite(str(p), draw_deck(vessel, runs, level))
        paths.append(p)
    return paths


def wall_segments(vessel, level: str) -> np.ndarray:
    """The deck's walls as line segments [n, 2, 2], deck-local metres: the edges between cells
    of the room grid that belong to different rooms (the edge of the house included), merged
    along each grid line, and the hull outline the PNG draws too."""
    g = vessel.grid
    rooms = g.grid[g.levels.index(level)]
    res, segs = g.RES, []
    for axis in (0, 1):    # 0: walls across x (edges between columns), 1: across y (rows)
        r = rooms if axis == 0 else rooms.T
        pad = np.zeros((r.shape[0], 1), r.dtype)
        diff = np.diff(np.concatenate([pad, r, pad], axis=1), axis=1) != 0   # [rows, cols + 1]
        for k in np.flatnonzero(diff.any(axis=0)):
            run = np.diff(np.concatenate([[0], diff[:, k].astype(np.int8), [0]]))
            for a, b in zip(np.flatnonzero(run == 1), np.flatnonzero(run == -1)):
                if b - a < 2:       # a single cell: raster noise, not a wall
                    continue
                if axis == 0:
                    x = g.x0 + k * res
                    segs.append(((x, g.y0 + a * res), (x, g.y0 + b * res)))
                else:
                    y = g.y0 + k * res
                    segs.append(((g.x0 + a * res, y), (g.x0 + b * res, y)))
    x0, x1 = -vessel.Lo, vessel.X1 + 0.5
    hull = [(x0, -HULL_HALF), (x1, -HULL_HALF), (x1, HULL_HALF), (x0, HULL_HALF)]
    segs += [(hull[i], hull[(i + 1) % 4]) for i in range(4)]
    return np.array(segs, np.float64).reshape(-1, 2, 2)

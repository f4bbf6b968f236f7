"""Accumulates boxes, cylinders and decal quads into one triangle soup with per-face attributes
(material id, decal id, lamp id) — the renderer's lookup tables are indexed by triangle."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_BOX_FACES = np.array([
    [0, 2, 1], [0, 3, 2],      # z-
    [4, 5, 6], [4, 6, 7],      # z+
    [0, 1, 5], [0, 5, 4],      # y-
    [2, 3, 7], [2, 7, 6],      # y+
    [1, 2, 6], [1, 6, 5],      # x+
    [3, 0, 4], [3, 4, 7],      # x-
], np.int32)


@dataclass
class Geometry:
    vertices: np.ndarray        # [V, 3] float64
    faces: np.ndarray           # [F, 3] int32
    material: np.ndarray        # [F] int16
    decal: np.ndarray           # [F] int32, -1 = none
    lamp: np.ndarray            # [F] int32, -1 = none (emissive fixture of that lamp)
    decal_frames: np.ndarray    # [D, 10] origin(3), eu(3), ev(3), image id

    @staticmethod
    def concat(parts: list["Geometry"]) -> "Geometry":
        parts = [p for p in parts if len(p.faces)]
        offs = np.cumsum([0] + [len(p.vertices) for p in parts])[:-1]
        doffs = np.cumsum([0] + [len(p.decal_frames) for p in parts])[:-1]
        return Geometry(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.faces + o for p, o in zip(parts, offs)]).astype(np.int32),
            np.concatenate([p.material for p in parts]),
            np.concatenate([np.where(p.decal >= 0, p.decal + d, -1) for p, d in zip(parts, doffs)]),
            np.concatenate([p.lamp for p in parts]),
            np.concatenate([p.decal_frames.reshape(-1, 10) for p in parts]),
        )


class MeshBuilder:
    def __init__(self):
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._m: list[np.ndarray] = []
        self._d: list[np.ndarray] = []
        self._l: list[np.ndarray] = []
        self._frames: list[np.ndarray] = []
        self._nv = 0

    def add(self, vertices, faces, material: int, decal: int = -1, lamp: int = -1) -> None:
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int32)
        self._v.append(vertices)
        self._f.append(faces + self._nv)
        self._nv += len(vertices)
        n = len(faces)
        self._m.append(np.full(n, material, np.int16))
        self._d.append(np.full(n, decal, np.int32))
        self._l.append(np.full(n, lamp, np.int32))

    def box(self, lo, hi, material: int, lamp: int = -1) -> None:
        """Axis-aligned box from corner lo to corner hi."""
        (x0, y0, z0), (x1, y1, z1) = np.minimum(lo, hi), np.maximum(lo, hi)
        v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                      [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
        self.add(v, _BOX_FACES, material, lamp=lamp)

    def box_yaw(self, center, size, yaw_rad: float, material: int) -> None:
        """Box of `size` rotated by yaw about its vertical centre axis."""
        sx, sy, sz = np.asarray(size) / 2.0
        v = np.array([[-sx, -sy, -sz], [sx, -sy, -sz], [sx, sy, -sz], [-sx, sy, -sz],
                      [-sx, -sy, sz], [sx, -sy, sz], [sx, sy, sz], [-sx, sy, sz]])
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + np.asarray(center)
        self.add(v, _BOX_FACES, material)

    def cylinder(self, p0, p1, radius: float, material: int, sections: int = 16,
                 caps: bool = True) -> None:
        """Closed cylinder between the centres of its two end caps."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        axis = p1 - p0
        length = np.linalg.norm(axis)
        a = axis / length
        ref = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        e1 = np.cross(a, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        t = np.linspace(0, 2 * np.pi, sections, endpoint=False)
        ring = radius * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
        v = np.concatenate([p0 + ring, p1 + ring, [p0, p1]])
        i = np.arange(sections)
        j = (i + 1) % sections
        side = np.concatenate([np.stack([i, j, j + sections], 1), np.stack([i, j + sections, i + sections], 1)])
        faces = [side]
        if caps:
            c0, c1 = 2 * sections, 2 * sections + 1
            faces += [np.stack([np.full(sections, c0), j, i], 1),
                      np.stack([np.full(sections, c1), i + sections, j + sections], 1)]
        self.add(v, np.concatenate(faces), material)

    def quad(self, origin, eu, ev, material: int, decal_image: int = -1) -> None:
        """Parallelogram origin + s*eu + t*ev (s, t in [0, 1]); with a decal image mapped on it
        (image u along eu, image up along ev)."""
        o, eu, ev = (np.asarray(x, float) for x in (origin, eu, ev))
        v = np.array([o, o + eu, o + eu + ev, o + ev])
        decal = -1
        if decal_image >= 0:
            decal = len(self._frames)
            self._frames.append(np.concatenate([o, eu, ev, [decal_image]]))
        self.add(v, [[0, 1, 2], [0, 2, 3]], material, decal=decal)

    def decal(self, center, normal, width: float, height: float, image: int, material: int,
              lift: float = 0.004) -> None:
        """Upright decal on a vertical surface whose outward normal is `normal` (horizontal)."""
        n = np.asarray(normal, float)
        n /= np.linalg.norm(n)
        right = np.cross(-n, [0.0, 0.0, 1.0])          # the viewer's right, facing the decal
        up = np.array([0.0, 0.0, 1.0])
        c = np.asarray(center, float) + n * lift
        self.quad(c - right * width / 2 - up * height / 2, right * width, up * height,
                  material, image)

    def build(self) -> Geometry:
        if not self._v:
            return Geometry(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int16),
                            np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 10)))
        return Geometry(np.concatenate(self._v), np.concatenate(self._f),
                        np.concatenate(self._m), np.concatenate(self._d), np.concatenate(self._l),
                        np.array(self._frames).reshape(-1, 10))

"""The procedural vessel: geometry, materials, lamps, rooms and the anchor points routes walk.

Ship frame (deck-local, metres): x along the ship (the accommodation corridor runs from x = 0,
its forward end with the door to the open deck, to x = Lc, the stairwell), y across (port
negative), z up. Deck floors: L0 z = 0 (engine room, 4.6 m high), L1 z = 5, L2 z = 8, L3 z = 11.
The XHZ labels add the deck's Y offset (calib.ship.XHZ_DECKS) to y.

Layout:
- L1–L3 share one floor plan: a corridor of `modules` identical 3 m door modules (cabin door,
  frame, handle, room-number plate 1xx/2xx/3xx, ceiling lamp, a colour stripe that differs per
  deck), furnished cabins on both sides (bunk, desk, chair, locker, porthole), a switchback
  stairwell at the aft end (deck signs on every landing) that goes down to the engine room.
- The open deck: L2's corridor ends in a weathertight door to a front deck (railings, bollards,
  winch, hatch, vents, life raft; sea and sky beyond); L3's to a narrow bridge-wing walkway
  above it. L1's front door is the same door, closed. Open-deck frames are filed under the scene
  of the deck they are attached to (L2 -> 008, L3 -> 018).
- L0: an engine hall around a main engine with generators, pumps, boiler, switchboards, pipes on
  walls and ceiling, grating walkways and clutter; the walkway loop around the engine is split
  into three segments (scenes 012, 013, 014) that close the loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from proteus_edge.sim import textures as tx
from proteus_edge.sim.meshbuild import Geometry, MeshBuilder

LEVEL_Z = {"L0": 0.0, "L1": 5.0, "L2": 8.0, "L3": 11.0}
CEILING = {"L0": 4.6, "L1": 2.4, "L2": 2.4, "L3": 2.4}
LIVING = ("L1", "L2", "L3")
MODULE = 3.0           # corridor module length
CORRIDOR_HALF = 0.8
CABIN_OUTER = 4.4
SHAFT_HALF = 2.2
SHAFT_OUT = SHAFT_HALF + 0.1   # outer face of the shaft walls: slabs stop there (no coplanar faces)
HOUSE_HALF = 4.5
HULL_HALF = 7.5
TREAD = 0.26
STRIPE = {"L1": (0.16, 0.36, 0.78), "L2": (0.22, 0.56, 0.30), "L3": (0.80, 0.38, 0.16)}
SEA_Z = 1.0


@dataclass(frozen=True)
class VesselParams:
    modules: int = 10             # corridor door modules per side on L1–L3
    engine_length: float = 30.0   # engine hall length (x)
    open_deck_length: float = 9.0  # L2 front deck depth (x)


@dataclass
class Lamp:
    pos: tuple[float, float, float]
    color: tuple[float, float, float]   # linear RGB, already scaled by power
    room: int
    group: str                          # e.g. "L2.corridor", "L0.engine", "L2.flood"


@dataclass
class Room:
    name: str
    level: str
    outdoor: bool = False
    ambient: float = 0.05               # bounce light relative to its lamps


class RoomGrid:
    """Which room a point lies in: a 5 cm raster of the floor plan per level. Lighting uses it
    so a lamp lights only its own room (walls would otherwise leak light without shadow rays)."""

    RES = 0.05

    def __init__(self, x0: float, x1: float, y0: float, y1: float):
        self.x0, self.y0 = x0, y0
        self.nx = int(math.ceil((x1 - x0) / self.RES))
        self.ny = int(math.ceil((y1 - y0) / self.RES))
        self.levels = sorted(LEVEL_Z, key=LEVEL_Z.get)
        self.grid = np.zeros((len(self.levels), self.ny, self.nx), np.int16)   # 0 = outdoor

    def fill(self, level: str, x0, x1, y0, y1, room: int) -> None:
        li = self.levels.index(level)
        i0 = max(0, int(round((x0 - self.x0) / self.RES)))
        i1 = min(self.nx, int(round((x1 - self.x0) / self.RES)))
        j0 = max(0, int(round((y0 - self.y0) / self.RES)))
        j1 = min(self.ny, int(round((y1 - self.y0) / self.RES)))
        self.grid[li, j0:j1, i0:i1] = room

    def level_of(self, z: np.ndarray) -> np.ndarray:
        bounds = np.array([LEVEL_Z[l] for l in self.levels[1:]]) - 0.3
        return np.searchsorted(bounds, z)

    def lookup(self, p: np.ndarray) -> np.ndarray:
        x, y = p[:, 0], p[:, 1]
        # cells as (x - x0) / RES truncated and clipped; one flat index into the raster
        i = np.clip(((x - self.x0) / self.RES).astype(np.int64), 0, self.nx - 1)
        j = np.clip(((y - self.y0) / self.RES).astype(np.int64), 0, self.ny - 1)
        flat = self.level_of(p[:, 2])
        flat *= self.ny
        flat += j
        flat *= self.nx
        flat += i
        room = self.grid.reshape(-1)[flat]
        inside = ((x >= self.x0) & (x < self.x0 + self.nx * self.RES)
                  & (y >= self.y0) & (y < self.y0 + self.ny * self.RES))
        room[~inside] = 0
        return room


def _material_table() -> tx.MaterialTable:
    M = tx.Material
    t = tx.MaterialTable()
    for m in [
        M("decal", tx.DECAL, (1, 1, 1)),
        M("lamp", tx.EMISSIVE, (0.95, 0.95, 0.92)),
        M("corr_wall", tx.WALLPANEL, (0.84, 0.82, 0.74), (0.55, 0.55, 0.5), 1.0, 0.06),
        M("corr_floor", tx.TILES, (0.50, 0.48, 0.45), (0.30, 0.29, 0.27), 0.5, 0.2),
        M("ceiling", tx.PANELS, (0.88, 0.88, 0.86), (0.5, 0.5, 0.5), 0.6, 0.05),
        M("cabin_wall", tx.WALLPANEL, (0.76, 0.64, 0.48), (0.42, 0.33, 0.23), 0.8, 0.08),
        M("carpet", tx.FABRIC, (0.33, 0.36, 0.48), contrast=0.25),
        M("door", tx.PAINT, (0.70, 0.70, 0.66), contrast=0.04),
        M("door_frame", tx.METAL, (0.46, 0.47, 0.50), contrast=0.1),
        M("chrome", tx.METAL, (0.82, 0.82, 0.85), contrast=0.1),
        M("handrail", tx.WOOD, (0.50, 0.32, 0.18), (0.33, 0.20, 0.10), 0.05),
        M("bunk", tx.WOOD, (0.62, 0.44, 0.26), (0.45, 0.30, 0.16), 0.04),
        M("mattress", tx.FABRIC, (0.82, 0.82, 0.80), contrast=0.1),
        M("blanket", tx.FABRIC, (0.22, 0.28, 0.55), contrast=0.3),
        M("locker", tx.METAL, (0.60, 0.62, 0.60)),
        M("chair", tx.FABRIC, (0.18, 0.18, 0.20)),
        M("glass_dark", tx.PAINT, (0.05, 0.07, 0.10), contrast=0.02),
        M("extinguisher", tx.PAINT, (0.80, 0.08, 0.06), contrast=0.03),
        M("bin", tx.METAL, (0.30, 0.32, 0.30)),
        M("cart", tx.METAL, (0.70, 0.72, 0.75)),
        M("laundry", tx.FABRIC, (0.9, 0.9, 0.85), contrast=0.3),
        M("stair_steel", tx.CHECKER, (0.52, 0.53, 0.55), contrast=0.1),
        M("shaft_wall", tx.PAINT, (0.80, 0.80, 0.78), contrast=0.05),
        M("yellow_rail", tx.PAINT, (0.88, 0.72, 0.10), contrast=0.06),
        M("er_floor", tx.CHECKER, (0.40, 0.41, 0.43), contrast=0.15),
        M("grating", tx.GRATING, (0.50, 0.50, 0.47), (0.03, 0.03, 0.03), 1.0, 0.15),
        M("er_wall", tx.RUSTY, (0.72, 0.74, 0.70), (0.50, 0.36, 0.24), 0.35, 0.08),
        M("er_ceiling", tx.RUSTY, (0.62, 0.63, 0.61), (0.45, 0.36, 0.28), 0.4, 0.1),
        M("engine_green", tx.RUSTY, (0.33, 0.48, 0.40), (0.30, 0.25, 0.18), 0.4, 0.1),
        M("engine_grey", tx.METAL, (0.48, 0.50, 0.53)),
        M("machine_blue", tx.RUSTY, (0.22, 0.36, 0.58), (0.35, 0.25, 0.18), 0.35, 0.1),
        M("pipe_red", tx.PAINT, (0.72, 0.10, 0.08)),
        M("pipe_yellow", tx.PAINT, (0.85, 0.70, 0.12)),
        M("pipe_blue", tx.PAINT, (0.15, 0.32, 0.65)),
        M("pipe_green", tx.PAINT, (0.20, 0.50, 0.25)),
        M("pipe_black", tx.PAINT, (0.10, 0.10, 0.10)),
        M("insulation", tx.FABRIC, (0.84, 0.84, 0.80), contrast=0.15),
        M("cabinet", tx.PAINT, (0.76, 0.77, 0.73), contrast=0.05),
        M("barrel_blue", tx.RUSTY, (0.12, 0.28, 0.62), (0.3, 0.2, 0.15), 0.3),
        M("barrel_red", tx.RUSTY, (0.65, 0.12, 0.08), (0.3, 0.2, 0.15), 0.3),
        M("pallet", tx.WOOD, (0.62, 0.50, 0.32), (0.5, 0.38, 0.22), 0.03),
        M("deck_paint", tx.RUSTY, (0.33, 0.43, 0.36), (0.45, 0.30, 0.18), 0.45, 0.12),
        M("house_white", tx.PAINT, (0.90, 0.90, 0.88), contrast=0.04),
        M("rail_white", tx.PAINT, (0.92, 0.92, 0.90), contrast=0.03),
        M("bollard", tx.PAINT, (0.10, 0.10, 0.11), contrast=0.1),
        M("winch", tx.RUSTY, (0.20, 0.34, 0.58), (0.40, 0.26, 0.16), 0.4),
        M("hull", tx.RUSTY, (0.20, 0.22, 0.26), (0.40, 0.25, 0.15), 0.6),
        M("hatch", tx.RUSTY, (0.55, 0.22, 0.16), (0.35, 0.22, 0.15), 0.4),
        M("liferaft", tx.PAINT, (0.94, 0.94, 0.94), contrast=0.03),
        M("rope", tx.FABRIC, (0.60, 0.50, 0.30), contrast=0.3),
        M("orange", tx.PAINT, (0.95, 0.45, 0.08)),
    ] + [M(f"stripe_{d}", tx.PAINT, STRIPE[d], contrast=0.03) for d in LIVING]:
        t.add(m)
    return t


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """Approximate linear RGB of a black-body light, normalized to unit luminance."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.7 * (t - 60) ** -0.1332
    g = 99.47 * math.log(t) - 161.1 if t <= 66 else 288.1 * (t - 60) ** -0.0755
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5 * math.log(t - 10) - 305.0)
    c = tx.srgb_to_linear(np.clip([r, g, b], 0, 255) / 255.0)
    return c / (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2])


class Vessel:
    """Built once from (seed, params); `geometry(states)` adds the run-dependent objects."""

    def __init__(self, seed: int, params: VesselParams = VesselParams()):
        self.seed = seed
        self.params = params
        self.rng = np.random.default_rng([seed, 1001])
        self.materials = _material_table()
        self.atlas = tx.DecalAtlas()
        self.lamps: list[Lamp] = []
        self.rooms: list[Room] = [Room("outdoor", "", outdoor=True, ambient=0.0)]
        n = params.modules
        self.Lc = n * MODULE
        self.flights = {}           # level -> (risers, riser height)
        for lvl, nxt in (("L0", "L1"), ("L1", "L2"), ("L2", "L3")):
            half = (LEVEL_Z[nxt] - LEVEL_Z[lvl]) / 2
            risers = int(math.ceil(half / 0.19))
            self.flights[lvl] = (risers, half / risers)
        max_run = max((r - 1) * TREAD for r, _ in self.flights.values())
        self.Ls = 1.4 + max_run + 1.3
        self.X1 = self.Lc + self.Ls                  # aft end of house / engine hall
        self.Xh0 = self.X1 - params.engine_length
        self.Lo = params.open_deck_length
        self.grid = RoomGrid(min(self.Xh0, -self.Lo) - 1, self.X1 + 1, -HULL_HALF - 1, HULL_HALF + 1)
        self.doors: dict[str, dict] = {}             # door id -> geometry info for states
        self.cabins: dict[str, dict] = {}            # cabin id -> anchor info
        self.anchors: dict[str, object] = {}
        self.static = self._build_static()
        self._variable_cache: dict[tuple, Geometry] = {}

    # ------------------------------------------------------------------ helpers
    def m(self, name: str) -> int:
        return self.materials[name]

    def add_room(self, name: str, level: str, rects, outdoor: bool = False,
                 ambient: float = 0.06) -> int:
        rid = len(self.rooms)
        self.rooms.append(Room(name, level, outdoor, ambient))
        for r in rects:
            self.grid.fill(level, *r, rid)
        return rid

    def add_lamp(self, b: MeshBuilder, pos, kelvin: float, power: float, room: int, group: str,
                 fixture=(0.9, 0.16), fixture_drop: float = 0.04) -> int:
        lid = len(self.lamps)
        self.lamps.append(Lamp(tuple(pos), tuple(kelvin_rgb(kelvin) * power), room, group))
        x, y, z = pos
        fx, fy = fixture
        b.box((x - fx / 2, y - fy / 2, z), (x + fx / 2, y + fy / 2, z + fixture_drop),
              self.m("lamp"), lamp=lid)
        return lid

    def sign(self, b: MeshBuilder, key: str, make, center, normal, w: float, h: float) -> None:
        b.decal(center, normal, w, h, self.atlas.add(key, make), self.m("decal"))

    # ------------------------------------------------------------------ static geometry
    def _build_static(self) -> Geometry:
        b = MeshBuilder()
        self._hull_and_slabs(b)
        for lvl in LIVING:
            self._living_deck(b, lvl)
        self._stairwell(b)
        self._engine_room(b)
        self._open_decks(b)
        return b.build()

    def _hull_and_slabs(self, b: MeshBuilder) -> None:
        X1, Lc, Lo = self.X1, self.Lc, self.Lo
        hull = self.m("hull")
        # the hull: a bottom under everything and plating up to the weather deck. No solid
        # blocks: their faces would cut through the engine hall and the stair shaft.
        b.box((-Lo, -HULL_HALF, -3.0), (X1 + 0.5, HULL_HALF, -0.2), hull)
        for s in (-1, 1):
            b.box((-Lo, s * (HULL_HALF - 0.1), -0.2), (X1 + 0.5, s * HULL_HALF, 7.75), hull)
        b.box((-Lo, -HULL_HALF, -0.2), (-Lo + 0.1, HULL_HALF, 7.75), hull)
        b.box((X1 + 0.4, -HULL_HALF, -0.2), (X1 + 0.5, HULL_HALF, 7.75), hull)
        # L2 level: the weather deck over the hull, with a hole for the stairwell shaft
        z0, z1 = 7.75, 8.0
        deck = self.m("deck_paint")
        b.box((-Lo, -HULL_HALF, z0), (Lc - 0.1, HULL_HALF, z1), deck)
        b.box((Lc - 0.1, -HULL_HALF, z0), (X1 + 0.5, -SHAFT_OUT, z1), deck)
        b.box((Lc - 0.1, SHAFT_OUT, z0), (X1 + 0.5, HULL_HALF, z1), deck)
        b.box((X1, -SHAFT_OUT, z0), (X1 + 0.5, SHAFT_OUT, z1), deck)
        # L3 level floor (house + bridge wings) and the roof
        for zz0, zz1, x_front, half, mat in ((10.75, 11.0, -2.5, HULL_HALF, deck),
                                             (13.6, 14.0, -0.3, HOUSE_HALF + 0.3, self.m("house_white"))):
            b.box((x_front, -half, zz0), (Lc - 0.1, half, zz1), mat)
            if zz0 < 13:
                b.box((Lc - 0.1, -HOUSE_HALF, zz0), (X1, -SHAFT_OUT, zz1), mat)
                b.box((Lc - 0.1, SHAFT_OUT, zz0), (X1, HOUSE_HALF, zz1), mat)
            else:
                b.box((Lc - 0.1, -half, zz0), (X1 + 0.3, half, zz1), mat)
        # the house exterior: front and side walls above the weather deck, aft wall
        white = self.m("house_white")
        b.box((X1, -HOUSE_HALF, 8.0), (X1 + 0.1, HOUSE_HALF, 13.6), white)

    def _living_deck(self, b: MeshBuilder, lvl: str) -> None:
        zb = LEVEL_Z[lvl]
        deck_no = int(lvl[1])
        n, Lc = self.params.modules, self.Lc
        zc = zb + CEILING[lvl]
        cw = CORRIDOR_HALF
        # floor (L1's floor slab sits over the engine hall ceiling; L2/L3 floors are the slabs)
        if lvl == "L1":
            b.box((-0.1, -HOUSE_HALF, zb - 0.2), (Lc - 0.1, HOUSE_HALF, zb), self.m("corr_floor"))
            b.box((Lc - 0.1, -HOUSE_HALF, zb - 0.2), (self.X1, -SHAFT_OUT, zb), self.m("corr_floor"))
            b.box((Lc - 0.1, SHAFT_OUT, zb - 0.2), (self.X1, HOUSE_HALF, zb), self.m("corr_floor"))
        else:
            b.box((0, -cw, zb), (Lc, cw, zb + 0.005), self.m("corr_floor"))
        # ceilings
        b.box((0, -HOUSE_HALF, zc), (Lc, HOUSE_HALF, zc + 0.05), self.m("ceiling"))
        # outer walls (cabin side wood, outside white) and the front wall with the deck door
        for s in (-1, 1):
            b.box((0, s * CABIN_OUTER, zb), (self.X1, s * (CABIN_OUTER + 0.05), zc + 0.4), self.m("cabin_wall"))
            b.box((0, s * (CABIN_OUTER + 0.05), zb), (self.X1, s * HOUSE_HALF, zb + 3.0 - 0.25), self.m("house_white"))
        front = self.m("house_white")
        for y0, y1 in ((-HOUSE_HALF, -0.45), (0.45, HOUSE_HALF)):
            b.box((-0.1, y0, zb), (0.0, y1, zb + 2.75), front)
            b.box((0.0, y0, zb), (0.05, y1, zc), self.m("corr_wall") if abs(y0) < 1 or abs(y1) < 1 else self.m("cabin_wall"))
        b.box((-0.1, -0.45, zb + 2.05), (0.05, 0.45, zb + 2.75), front)
        self.doors[f"{lvl}.front"] = {"kind": "front", "x": 0.0, "z": zb, "level": lvl}
        # corridor room and lamps
        # room rectangles meet at wall centre lines, so a point on a door reveal is in a room
        corridor = self.add_room(f"{lvl}.corridor", lvl, [(0.0, Lc, -cw, cw)], ambient=0.08)
        for k in range(n):
            x0 = k * MODULE
            self.add_lamp(b, (x0 + 1.5, 0.0, zc - 0.04), 4300, 1.6, corridor, f"{lvl}.corridor")
        # stripe + handrail + walls per module and side
        for k in range(n):
            x0 = k * MODULE
            for s in (-1, 1):
                self._door_module(b, lvl, k, s, x0, zb, zc)
        # the same props on every deck (aliasing), and a few deck-specific ones
        self._corridor_props(b, lvl, zb)
        # front wall sign and (closed) front door frame
        label = "OPEN DECK" if lvl != "L1" else "NO EXIT"
        self.sign(b, f"front_{label}", lambda: tx.label_sign(label, (240, 240, 240), (180, 20, 20)),
                  (0.06, 0.0, zb + 2.22), (1, 0, 0), 0.5, 0.15)

    def _door_module(self, b: MeshBuilder, lvl, k, s, x0, zb, zc) -> None:
        cw = CORRIDOR_HALF
        d0, d1 = x0 + 1.1, x0 + 1.9
        wall, cab = self.m("corr_wall"), self.m("cabin_wall")
        yi, ym, yo = s * (cw - 0.05), s * cw, s * (cw + 0.05)      # inner face, middle, cabin face
        for xa, xb in ((x0, d0), (d1, x0 + MODULE)):
            b.box((xa, yi, zb), (xb, ym, zc), wall)
            b.box((xa, ym, zb), (xb, yo, zc), cab)
            # colour stripe and handrail along the corridor wall
            b.box((xa, yi - s * 0.004, zb + 0.95), (xb, yi, zb + 1.07), self.m(f"stripe_{lvl}"))
            b.box((xa + 0.05, yi - s * 0.07, zb + 0.86), (xb - 0.05, yi - s * 0.02, zb + 0.91), self.m("handrail"))
        b.box((d0, yi, zb + 2.05), (d1, yo, zc), wall)
        # door frame (trim protruding into the corridor)
        fr = self.m("door_frame")
        b.box((d0 - 0.06, yi - s * 0.03, zb), (d0, yi, zb + 2.11), fr)
        b.box((d1, yi - s * 0.03, zb), (d1 + 0.06, yi, zb + 2.11), fr)
        b.box((d0 - 0.06, yi - s * 0.03, zb + 2.05), (d1 + 0.06, yi, zb + 2.11), fr)
        # cabin behind the door: room, partition walls, furniture, lamp
        deck_no = int(lvl[1])
        number = deck_no * 100 + 2 * k + (1 if s < 0 else 2)
        cid = f"{lvl}.{number}"
        x1 = x0 + MODULE
        ylo, yhi = sorted((s * cw, s * CABIN_OUTER))
        room = self.add_room(f"{cid}", lvl, [(x0, x1, ylo, yhi)], ambient=0.07)
        self.add_lamp(b, (x0 + 1.5, s * 2.6, zc - 0.04), 3400, 1.1, room, f"{lvl}.cabin.{number}",
                      fixture=(0.4, 0.4))
        if k > 0:    # the front wall closes the first cabin; the last one gets its own end wall
            b.box((x0 - 0.05, ylo, zb), (x0 + 0.05, yhi, zc), self.m("cabin_wall"))
        if k == self.params.modules - 1:
            b.box((x1 - 0.15, ylo, zb), (x1 - 0.1, yhi, zc), self.m("cabin_wall"))
        b.box((x0, ylo, zb), (x1, yhi, zb + 0.01), self.m("carpet"))
        self._furniture(b, x0, s, zb, k)
        self.doors[cid] = {"kind": "cabin", "d0": d0, "d1": d1, "s": s, "z": zb, "number": number,
                           "level": lvl}
        self.cabins[cid] = {"level": lvl, "k": k, "s": s, "x0": x0, "number": number, "room": room}

    def _furniture(self, b: MeshBuilder, x0, s, zb, k) -> None:
        def box(xa, ya, za, xb, yb, zb_, mat):
            y0, y1 = sorted((s * ya, s * yb))
            b.box((x0 + xa, y0, zb + za), (x0 + xb, y1, zb + zb_), self.m(mat))
        box(0.05, 2.2, 0.0, 0.95, 4.35, 0.45, "bunk")
        box(0.08, 2.25, 0.45, 0.92, 4.3, 0.62, "mattress")
        box(0.08, 2.9, 0.62, 0.93, 4.3, 0.66, "blanket")
        box(0.05, 2.2, 0.45, 0.95, 2.25, 1.0, "bunk")          # bunk foot board
        box(1.3, 3.75, 0.72, 2.9, 4.35, 0.76, "bunk")          # desk top
        box(2.4, 3.8, 0.0, 2.9, 4.35, 0.72, "bunk")            # drawers
        box(1.8, 3.2, 0.42, 2.25, 3.6, 0.47, "chair")
        box(1.8, 3.55, 0.47, 2.25, 3.6, 0.9, "chair")
        box(2.35, 0.9, 0.0, 2.95, 1.5, 2.0, "locker")
        img = self.atlas.add("porthole", lambda: tx.porthole(True))
        y_wall = s * (CABIN_OUTER - 0.001)
        b.decal((x0 + 2.1, y_wall, zb + 1.45), (0, -s, 0), 0.45, 0.45, img, self.m("decal"))

    def _corridor_props(self, b: MeshBuilder, lvl, zb) -> None:
        n = self.params.modules
        yi = CORRIDOR_HALF - 0.05
        deck_no = int(lvl[1])
        # the same on every deck
        for k in range(1, n, 4):
            x = k * MODULE + 0.5
            b.cylinder((x, -yi + 0.1, zb + 0.6), (x, -yi + 0.1, zb + 1.1), 0.08, self.m("extinguisher"), 10)
        for k in range(2, n, 5):
            x = k * MODULE + 2.45
            self.sign(b, f"safety_plan_{deck_no}", lambda: tx.safety_plan(deck_no, self.seed),
                      (x, yi, zb + 1.5), (0, -1, 0), 0.42, 0.56)
        # deck-specific clutter (weak cues): a bin, a bench or a fire-hose box
        rng = np.random.default_rng([self.seed, 77, deck_no])
        for _ in range(max(1, n // 4)):
            k = int(rng.integers(0, n))
            s = int(rng.choice([-1, 1]))
            x = k * MODULE + float(rng.choice([0.45, 2.5]))
            kind = int(rng.integers(0, 3))
            if kind == 0:
                b.cylinder((x, s * (yi - 0.2), zb), (x, s * (yi - 0.2), zb + 0.6), 0.17, self.m("bin"), 12)
            elif kind == 1:
                y0, y1 = sorted((s * yi, s * (yi - 0.35)))
                b.box((x - 0.35, y0, zb + 0.4), (x + 0.35, y1, zb + 0.46), self.m("bunk"))
                b.box((x - 0.3, y0, zb), (x + 0.3, y1, zb + 0.4), self.m("bin"))
            else:
                y0, y1 = sorted((s * yi, s * (yi - 0.2)))
                b.box((x - 0.3, y0, zb + 0.9), (x + 0.3, y1, zb + 1.6), self.m("extinguisher"))
                self.sign(b, "fire_hose", lambda: tx.label_sign("FIRE HOSE", (200, 30, 30), (250, 250, 250)),
                          (x, s * (yi - 0.2), zb + 1.25), (0, -s, 0), 0.5, 0.15)

    def _stairwell(self, b: MeshBuilder) -> None:
        Lc, X1 = self.Lc, self.X1
        sw = self.m("shaft_wall")
        top = 13.6
        # side and aft walls full height
        for s in (-1, 1):
            b.box((Lc, s * SHAFT_HALF, 0.0), (X1, s * (SHAFT_HALF + 0.1), top), sw)
        b.box((X1 - 0.1, -SHAFT_HALF, 0.0), (X1, SHAFT_HALF, top), sw)
        # front wall (toward the corridors) with an opening at every level
        zs = [LEVEL_Z[l] for l in ("L0", "L1", "L2", "L3")]
        for lvl in ("L0", "L1", "L2", "L3"):
            zb = LEVEL_Z[lvl]
            zt = zb + (CEILING[lvl] if lvl != "L0" else 2.4)
            half = 1.0 if lvl == "L0" else CORRIDOR_HALF
            nxt = zs[zs.index(zb) + 1] if zb < zs[-1] else top
            for y0, y1 in ((-SHAFT_HALF, -half), (half, SHAFT_HALF)):
                b.box((Lc - 0.1, y0, zb), (Lc, y1, nxt), sw)
            b.box((Lc - 0.1, -half, zt), (Lc, half, nxt), sw)
        room = self.add_room("stairwell", "L0", [(Lc, X1 - 0.1, -SHAFT_HALF, SHAFT_HALF)], ambient=0.08)
        for lvl in ("L1", "L2", "L3"):
            self.grid.fill(lvl, Lc, X1 - 0.1, -SHAFT_HALF, SHAFT_HALF, room)
        self.anchors["stair_room"] = room
        steel, rail = self.m("stair_steel"), self.m("yellow_rail")
        for lvl in ("L0", "L1", "L2", "L3"):
            zb = LEVEL_Z[lvl]
            b.box((Lc - 0.1, -SHAFT_HALF + 0.01, zb - 0.15), (Lc + 1.4, SHAFT_HALF - 0.01, zb), steel)
            self.add_lamp(b, (Lc + 0.7, -SHAFT_HALF + 0.35, zb + 2.45), 5000, 1.3, room,
                          "stairwell", fixture=(0.5, 0.14))
            deck_no = int(lvl[1])
            self.sign(b, f"deck_sign_{deck_no}", lambda d=deck_no: tx.deck_sign(d),
                      (Lc + 0.75, SHAFT_HALF, zb + 1.65), (0, -1, 0), 0.8, 0.4)
            self.sign(b, f"deck_sign_{deck_no}", lambda d=deck_no: tx.deck_sign(d),
                      (Lc, 1.5, zb + 1.6), (1, 0, 0), 0.7, 0.35)
            if lvl not in self.flights:
                continue
            risers, r = self.flights[lvl]
            run = (risers - 1) * TREAD
            xs = Lc + 1.4
            zmid = zb + risers * r
            for i in range(1, risers):
                b.box((xs + (i - 1) * TREAD, 0.1, zb + i * r - 0.05), (xs + i * TREAD, SHAFT_HALF - 0.01, zb + i * r), steel)
                b.box((xs + run - i * TREAD, -SHAFT_HALF + 0.01, zmid + i * r - 0.05),
                      (xs + run - (i - 1) * TREAD, -0.1, zmid + i * r), steel)
            b.box((xs + run, -SHAFT_HALF + 0.01, zmid - 0.15), (X1 - 0.11, SHAFT_HALF - 0.01, zmid), steel)
            self.add_lamp(b, (X1 - 0.45, 0.0, zmid + 2.3), 5000, 1.0, room, "stairwell", fixture=(0.14, 0.5))
            # inner handrails and the post between the flights
            b.cylinder((xs, 0.14, zb + 0.95), (xs + run, 0.14, zmid + 0.95), 0.025, rail, 8)
            b.cylinder((xs, -0.14, zmid + r * risers + 0.95), (xs + run, -0.14, zmid + 0.95), 0.025, rail, 8)
            b.cylinder((xs, 0.0, zb - 0.1), (xs, 0.0, zmid + r * risers + 1.0), 0.035, rail, 10)
            self.anchors[f"stairs.{lvl}"] = {"xs": xs, "run": run, "zb": zb, "zmid": zmid,
                                            "ztop": zb + 2 * risers * r}

    # ------------------------------------------------------------------ engine room
    def _engine_room(self, b: MeshBuilder) -> None:
        X1, Xh0, Lc = self.X1, self.Xh0, self.Lc
        H = CEILING["L0"]
        half = 7.0
        rng = np.random.default_rng([self.seed, 500])
        b.box((Xh0, -half, -0.2), (X1, half, 0.0), self.m("er_floor"))
        b.box((Xh0, -half, H), (Lc - 0.1, half, H + 0.2), self.m("er_ceiling"))
        b.box((Lc - 0.1, -half, H), (X1, -SHAFT_OUT, H + 0.2), self.m("er_ceiling"))
        b.box((Lc - 0.1, SHAFT_OUT, H), (X1, half, H + 0.2), self.m("er_ceiling"))
        wall = self.m("er_wall")
        for s in (-1, 1):
            b.box((Xh0, s * half, 0), (X1, s * (half + 0.1), H), wall)
        b.box((Xh0 - 0.1, -half, 0), (Xh0, half, H), wall)
        for s in (-1, 1):      # aft wall beside the stairwell shaft (the shaft has its own)
            b.box((X1 - 0.1, s * (SHAFT_HALF + 0.1), 0), (X1, s * half, H), wall)
        xa, xb, yl = Xh0 + 2.6, Lc - 1.3, 3.9
        self.anchors["engine_loop"] = {"xa": xa, "xb": xb, "y": yl}
        engine = self.add_room("L0.engine", "L0", [(Xh0, Lc, -half, half), (Lc, X1, -half, -SHAFT_HALF - 0.1),
                                                   (Lc, X1, SHAFT_HALF + 0.1, half)], ambient=0.1)
        # grating walkways on the loop
        g = self.m("grating")
        b.box((xa - 0.7, -yl - 0.7, 0.0), (xb + 0.7, -yl + 0.7, 0.03), g)
        b.box((xa - 0.7, yl - 0.7, 0.0), (xb + 0.7, yl + 0.7, 0.03), g)
        b.box((xa - 0.7, -yl + 0.7, 0.0), (xa + 0.7, yl - 0.7, 0.03), g)
        b.box((xb - 0.7, -yl + 0.7, 0.0), (xb + 0.7, yl - 0.7, 0.03), g)
        # main engine: block, cylinder heads, turbocharger, exhaust to the ceiling
        e0, e1 = xa + 2.2, xb - 2.2
        b.box((e0, -2.3, 0.0), (e1, 2.3, 1.6), self.m("engine_green"))
        b.box((e0 + 0.3, -1.6, 1.6), (e1 - 0.3, 1.6, 2.6), self.m("engine_green"))
        ncyl = max(3, int((e1 - e0 - 1) / 1.3))
        for i in range(ncyl):
            x = e0 + 0.8 + i * (e1 - e0 - 1.6) / max(1, ncyl - 1)
            b.cylinder((x, 0.0, 2.6), (x, 0.0, 3.05), 0.32, self.m("engine_grey"), 12)
            b.cylinder((x, 0.0, 3.05), (x, -1.2, 3.3), 0.07, self.m("insulation"), 8)
        b.cylinder((e0 - 0.2, -1.2, 2.3), (e0 + 1.3, -1.2, 2.3), 0.55, self.m("insulation"), 16)
        b.cylinder((e0 + 0.6, -1.2, 2.8), (e0 + 0.6, -1.2, H), 0.35, self.m("insulation"), 16)
        b.cylinder((e0 + 0.3, -1.2, 3.05), (e1 - 0.3, -1.2, 3.3), 0.18, self.m("insulation"), 12)
        self.sign(b, "main_engine", lambda: tx.label_sign("MAIN ENGINE", (250, 250, 250), (20, 20, 20), 192),
                  ((e0 + e1) / 2, -2.3, 1.1), (0, -1, 0), 0.9, 0.22)
        # yellow handrails around the engine (posts + two rails), clear of the walkway
        rail = self.m("yellow_rail")
        for s in (-1, 1):
            y = s * 2.75
            b.cylinder((e0 - 0.4, y, 1.0), (e1 + 0.4, y, 1.0), 0.025, rail, 6)
            b.cylinder((e0 - 0.4, y, 0.5), (e1 + 0.4, y, 0.5), 0.025, rail, 6)
            for x in np.arange(e0 - 0.4, e1 + 0.41, 1.5):
                b.cylinder((x, y, 0.0), (x, y, 1.0), 0.025, rail, 6)
        # generators (starboard) and pumps / tanks (port) between loop and hull wall
        gx = xa + 0.9
        gi = 1
        while gx + 3.2 < xb - 0.5:
            b.box((gx, 5.0, 0.0), (gx + 2.6, 6.6, 1.5), self.m("machine_blue"))
            b.cylinder((gx + 0.2, 5.8, 0.8), (gx + 2.4, 5.8, 0.8), 0.55, self.m("machine_blue"), 14)
            b.box((gx + 2.6, 5.1, 0.0), (gx + 3.1, 6.5, 1.8), self.m("cabinet"))
            self.sign(b, f"gen_{gi}", lambda i=gi: tx.label_sign(f"No.{i} D/G", (250, 250, 250), (20, 20, 20), 128),
                      (gx + 1.3, 5.0, 1.2), (0, -1, 0), 0.55, 0.2)
            gx += 4.4
            gi += 1
        px = xa + 0.6
        pi = 1
        while px + 1.6 < xb - 0.5:
            kind = rng.integers(0, 3)
            if kind == 0:   # pump: motor + pump body on a base
                b.box((px, -6.6, 0.0), (px + 1.4, -5.0, 0.25), self.m("engine_grey"))
                b.cylinder((px + 0.1, -5.8, 0.65), (px + 0.8, -5.8, 0.65), 0.35, self.m("pipe_blue"), 12)
                b.cylinder((px + 0.8, -5.8, 0.65), (px + 1.3, -5.8, 0.65), 0.25, self.m("engine_grey"), 12)
                self.sign(b, f"pump_{pi}", lambda i=pi: tx.label_sign(f"PUMP {i}", (250, 210, 40), (20, 20, 20), 112),
                          (px + 0.7, -5.0, 0.8), (0, 1, 0), 0.45, 0.18)
                pi += 1
            elif kind == 1:  # tank
                b.cylinder((px + 0.75, -5.9, 0.0), (px + 0.75, -5.9, 2.4), 0.75, self.m("engine_grey"), 18)
            else:            # purifier / cabinet
                b.box((px, -6.7, 0.0), (px + 1.4, -5.2, 1.9), self.m("cabinet"))
                self.sign(b, "fo_purifier", lambda: tx.label_sign("FO PURIFIER", (250, 250, 250), (20, 20, 20), 160),
                          (px + 0.7, -5.2, 1.5), (0, 1, 0), 0.6, 0.18)
            px += float(rng.uniform(2.0, 2.8))
        # boiler and tanks forward of the loop
        b.cylinder((Xh0 + 1.1, 4.9, 0.0), (Xh0 + 1.1, 4.9, 3.9), 1.0, self.m("insulation"), 20)
        b.cylinder((Xh0 + 1.0, -5.0, 0.0), (Xh0 + 1.0, -5.0, 2.6), 0.8, self.m("engine_grey"), 18)
        b.box((Xh0 + 0.05, -1.5, 0.0), (Xh0 + 0.75, 1.5, 0.9), self.m("pallet"))          # workbench
        self.sign(b, "boiler", lambda: tx.label_sign("AUX BOILER", (250, 250, 250), (20, 20, 20), 160),
                  (Xh0 + 2.1, 4.9, 1.7), (1, 0, 0), 0.6, 0.18)
        # switchboards aft, beside the stairwell
        for s in (-1, 1):
            for i in range(int((half - SHAFT_HALF - 0.6) / 0.8)):
                y0 = s * (SHAFT_HALF + 0.5 + i * 0.8)
                y1 = s * (SHAFT_HALF + 0.5 + (i + 1) * 0.8 - 0.05)
                b.box((Lc + 0.4, min(y0, y1), 0.0), (Lc + 1.0, max(y0, y1), 2.1), self.m("cabinet"))
            self.sign(b, "msb", lambda: tx.label_sign("MAIN SWITCHBOARD", (250, 250, 250), (20, 20, 20), 224),
                      (Lc + 0.4, s * 4.4, 1.9), (-1, 0, 0), 1.0, 0.2)
        self.sign(b, "danger_hv", lambda: tx.label_sign("DANGER 440V", (250, 210, 40), (200, 20, 20), 144),
                  (Lc + 0.4, 3.4, 1.5), (-1, 0, 0), 0.5, 0.17)
        # pipes: along both hull walls at several heights, under the ceiling, some cross pipes
        colours = ["pipe_red", "pipe_yellow", "pipe_blue", "pipe_green", "insulation", "pipe_black"]
        for s in (-1, 1):
            for j, z in enumerate((0.6, 1.3, 2.7, 3.4)):
                r = float(rng.uniform(0.05, 0.12))
                mat = self.m(colours[int(rng.integers(0, len(colours)))])
                y = s * (half - 0.15 - 0.12 * (j % 2))
                b.cylinder((Xh0, y, z), (X1, y, z), r, mat, 10)
                for x in np.arange(Xh0 + 1.5, X1, float(rng.uniform(2.5, 4.0))):
                    b.cylinder((x - 0.04, y, z), (x + 0.04, y, z), r + 0.04, mat, 10)
        for y in np.arange(-5.8, 5.9, 1.45):
            if rng.random() < 0.75:
                r = float(rng.uniform(0.04, 0.15))
                mat = self.m(colours[int(rng.integers(0, len(colours)))])
                z = H - 0.2 - r - float(rng.uniform(0.0, 0.5))
                b.cylinder((Xh0, y, z), (Lc, y, z), r, mat, 10)
        for x in np.arange(Xh0 + 3.0, Lc, float(rng.uniform(3.5, 5.0))):
            r = float(rng.uniform(0.05, 0.1))
            z = H - 0.15 - r
            b.cylinder((x, -half, z), (x, half, z), r, self.m(colours[int(rng.integers(0, 4))]), 10)
            if rng.random() < 0.5:
                yd = float(rng.choice([-5.5, 5.5]))
                b.cylinder((x, yd, 0.0), (x, yd, z), r, self.m(colours[int(rng.integers(0, 4))]), 10)
        # clutter: barrels, buckets, toolboxes off the walkway
        for _ in range(int(self.params.engine_length // 3)):
            x = float(rng.uniform(xa, xb))
            s = float(rng.choice([-1, 1]))
            y = s * float(rng.uniform(4.75, 4.95))
            kind = int(rng.integers(0, 3))
            if kind == 0:
                b.cylinder((x, y, 0.0), (x, y, 0.85), 0.28, self.m(str(rng.choice(["barrel_blue", "barrel_red"]))), 14)
            elif kind == 1:
                b.cylinder((x, y, 0.0), (x, y, 0.3), 0.14, self.m("orange"), 10)
            else:
                b.box_yaw((x, y, 0.12), (0.5, 0.22, 0.24), float(rng.uniform(0, np.pi)), self.m("pipe_red"))
        # lamps: warm and dim, over both long walkways and the short ones
        for s in (-1, 1):
            for x in np.arange(xa, xb + 0.1, 4.5):
                kelvin = float(rng.choice([2900, 3300, 4200]))
                self.add_lamp(b, (x, s * yl, H - 0.05), kelvin, 2.4, engine, "L0.engine", fixture=(1.2, 0.15))
        for x in (xa, xb):
            self.add_lamp(b, (x, 0.0, H - 0.05), 3300, 2.0, engine, "L0.engine", fixture=(0.15, 1.2))

    # ------------------------------------------------------------------ open decks
    def _open_decks(self, b: MeshBuilder) -> None:
        Lo, X1 = self.Lo, self.X1
        white, rail = self.m("house_white"), self.m("rail_white")
        outdoor = 0
        self.rooms[0].ambient = 0.0

        def railing(p0, p1, z0):
            p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
            for h in (0.35, 0.7, 1.05):
                b.cylinder((*p0, z0 + h), (*p1, z0 + h), 0.022, rail, 6)
            n = max(1, int(np.linalg.norm(p1 - p0) / 1.5))
            for i in range(n + 1):
                p = p0 + (p1 - p0) * i / n
                b.cylinder((*p, z0), (*p, z0 + 1.06), 0.025, rail, 6)

        z2 = LEVEL_Z["L2"]
        railing((-Lo, -HULL_HALF + 0.05), (-Lo, HULL_HALF - 0.05), z2)
        for s in (-1, 1):
            railing((-Lo, s * (HULL_HALF - 0.05)), (X1, s * (HULL_HALF - 0.05)), z2)
        # the house front above the weather deck (L2 and L3 levels), portholes and windows
        for lvl in ("L2", "L3"):
            zb = LEVEL_Z[lvl]
            porth = self.atlas.add("porthole_out", lambda: tx.porthole(False))
            for y in (-3.4, -2.2, 2.2, 3.4) if lvl == "L2" else ():
                b.decal((-0.1, y, zb + 1.5), (-1, 0, 0), 0.45, 0.45, porth, self.m("decal"))
            if lvl == "L3":
                for y in np.arange(-3.6, 3.7, 1.2):
                    if abs(y) > 0.7:
                        b.box((-0.102, y - 0.5, zb + 1.1), (-0.1, y + 0.5, zb + 2.1), self.m("glass_dark"))
            self.sign(b, f"muster_{lvl}",
                      lambda l=lvl: tx.label_sign("MUSTER STATION" if l == "L2" else "BRIDGE WING",
                                                  (30, 140, 60), (250, 250, 250), 224),
                      (-0.1, -1.1, zb + 1.8), (-1, 0, 0), 0.9, 0.2)
            self.add_lamp(b, (-0.25, 1.2, zb + 2.5), 4000, 2.0, outdoor, f"{lvl}.flood", fixture=(0.2, 0.3))
        for s in (-1, 1):
            for x in np.arange(1.5, X1 - 1, 3.0):
                b.decal((x, s * HOUSE_HALF, z2 + 1.5), (0, s, 0), 0.45, 0.45,
                        self.atlas.add("porthole_out", lambda: tx.porthole(False)), self.m("decal"))
        # L2 front deck props: hatch, winch, bollards, vents, life raft, rope coil
        hx = -Lo / 2
        b.box((hx - 1.2, -1.6, z2), (hx + 1.2, 1.6, z2 + 0.55), self.m("hatch"))
        b.box((-Lo + 1.0, 2.6, z2), (-Lo + 2.4, 4.4, z2 + 0.5), self.m("winch"))
        b.cylinder((-Lo + 1.7, 2.7, z2 + 0.85), (-Lo + 1.7, 4.3, z2 + 0.85), 0.38, self.m("winch"), 16)
        b.cylinder((-Lo + 1.7, 3.1, z2 + 0.85), (-Lo + 1.7, 3.9, z2 + 0.85), 0.42, self.m("rope"), 16)
        b.box((-Lo + 1.0, 4.4, z2), (-Lo + 2.4, 5.0, z2 + 0.9), self.m("engine_grey"))
        for y in (-5.6, -2.4, 5.9):
            for dx in (0.0, 0.5):
                b.cylinder((-Lo + 0.6 + dx, y, z2), (-Lo + 0.6 + dx, y, z2 + 0.45), 0.14, self.m("bollard"), 12)
        for s in (-1, 1):
            b.cylinder((hx, s * 6.6, z2), (hx, s * 6.6, z2 + 0.9), 0.14, self.m("house_white"), 12)
            b.cylinder((hx, s * 6.6, z2 + 0.9), (hx, s * 6.6, z2 + 1.0), 0.3, self.m("house_white"), 14)
        b.cylinder((-2.5, 6.75, z2 + 0.7), (-0.8, 6.75, z2 + 0.7), 0.4, self.m("liferaft"), 16)
        b.box((-2.4, 6.45, z2), (-0.9, 7.05, z2 + 0.35), self.m("engine_grey"))
        b.cylinder((-Lo + 3.2, -4.6, z2), (-Lo + 3.2, -4.6, z2 + 0.25), 0.45, self.m("rope"), 16)
        self.sign(b, "lifebuoy", lambda: tx.label_sign("LIFEBUOY", (240, 120, 20), (250, 250, 250), 128),
                  (-Lo + 0.02, 1.0, z2 + 1.25), (1, 0, 0), 0.45, 0.17)
        # deck light poles at the forward railing (lit at night)
        for s in (-1, 1):
            px_, py_ = -Lo + 0.35, s * (HULL_HALF - 0.5)
            b.cylinder((px_, py_, z2), (px_, py_, z2 + 2.6), 0.05, self.m("rail_white"), 8)
            self.add_lamp(b, (px_, py_ - s * 0.15, z2 + 2.55), 3800, 2.2, outdoor, "L2.flood", fixture=(0.25, 0.25))
        self.anchors["open_L2"] = {"hatch_x": hx, "x_front": -Lo}
        # L3 bridge-wing walkway
        z3 = LEVEL_Z["L3"]
        railing((-2.5, -HULL_HALF + 0.05), (-2.5, HULL_HALF - 0.05), z3)
        for s in (-1, 1):
            railing((-2.5, s * (HULL_HALF - 0.05)), (0.0, s * (HULL_HALF - 0.05)), z3)
            b.box((0.0, s * HOUSE_HALF, z3), (2.0, s * HULL_HALF, z3 + 1.1), white)       # wing bulwark
        self.anchors["open_L3"] = {"x": -1.25}

    # ------------------------------------------------------------------ run-dependent objects
    def door_states_default(self) -> dict[str, str]:
        states = {d: "closed" for d in self.doors}
        states["L2.front"] = states["L3.front"] = "open"
        return states

    def _door_geometry(self, did: str, state: str) -> Geometry:
        d = self.doors[did]
        b = MeshBuilder()
        zb = d["z"]
        door = self.m("door")
        if d["kind"] == "front":
            if state == "closed":
                b.box((-0.09, -0.45, zb + 0.01), (-0.02, 0.45, zb + 2.06), self.m("house_white"))
            else:
                b.box((-0.95, 0.45, zb + 0.01), (-0.1, 0.52, zb + 2.06), self.m("house_white"))
            return b.build()
        s, d0, d1 = d["s"], d["d0"], d["d1"]
        cw = CORRIDOR_HALF
        plate = self.atlas.add(f"plate_{d['number']}", lambda: tx.room_plate(str(d["number"])))
        if state == "closed":
            y0, y1 = sorted((s * (cw - 0.03), s * (cw + 0.02)))
            b.box((d0, y0, zb + 0.005), (d1, y1, zb + 2.06), door)
            yh = s * (cw - 0.03) - s * 0.05
            b.box((d1 - 0.2, min(yh, yh + s * 0.03), zb + 0.99), (d1 - 0.06, max(yh, yh + s * 0.03), zb + 1.03),
                  self.m("chrome"))
            b.decal(((d0 + d1) / 2, s * (cw - 0.03), zb + 1.6), (0, -s, 0), 0.2, 0.1, plate, self.m("decal"))
        else:   # swung into the cabin, hinged at d0
            ys, ye = s * cw, s * (cw + 0.8)
            b.box((d0, min(ys, ye), zb + 0.01), (d0 + 0.05, max(ys, ye), zb + 2.06), door)
            b.decal((d0 + 0.05, s * (cw + 0.4), zb + 1.6), (1, 0, 0), 0.2, 0.1, plate, self.m("decal"))
        return b.build()

    def _cart_geometry(self, spec: dict) -> Geometry:
        """A service cart or a laundry trolley parked at spec['x'], side spec['s'] of a corridor."""
        b = MeshBuilder()
        zb = LEVEL_Z[spec["level"]]
        x, s = spec["x"], spec["s"]
        y0, y1 = sorted((s * 0.72, s * 0.22))
        if spec.get("kind") == "laundry":
            b.box((x - 0.35, y0, zb + 0.15), (x + 0.35, y1, zb + 0.85), self.m("laundry"))
            b.box((x - 0.37, y0, zb + 0.1), (x + 0.37, y1, zb + 0.15), self.m("cart"))
        else:
            b.box((x - 0.45, y0, zb + 0.1), (x + 0.45, y1, zb + 0.14), self.m("cart"))
            b.box((x - 0.45, y0, zb + 0.55), (x + 0.45, y1, zb + 0.59), self.m("cart"))
            b.box((x - 0.45, y0, zb + 0.9), (x + 0.45, y1, zb + 0.94), self.m("cart"))
            for dx in (-0.43, 0.43):
                b.box((x + dx - 0.02, y0, zb), (x + dx + 0.02, y0 + 0.04, zb + 0.94), self.m("cart"))
                b.box((x + dx - 0.02, y1 - 0.04, zb), (x + dx + 0.02, y1, zb + 0.94), self.m("cart"))
        return b.build()

    def geometry(self, doors: dict[str, str] | None = None, carts: list[dict] = ()) -> Geometry:
        doors = {**self.door_states_default(), **(doors or {})}
        parts = [self.static]
        for did in sorted(self.doors):
            key = ("door", did, doors[did])
            if key not in self._variable_cache:
                self._variable_cache[key] = self._door_geometry(did, doors[did])
            parts.append(self._variable_cache[key])
        parts += [self._cart_geometry(c) for c in carts]
        return Geometry.concat(parts)

    # ------------------------------------------------------------------ lookups
    def cabin(self, level: str, k: int, s: int) -> dict:
        for c in self.cabins.values():
            if c["level"] == level and c["k"] == k and c["s"] == s:
                return c
        raise KeyError((level, k, s))

    def deck_of_height(self, z_foot: float) -> str:
        """The deck a walker is on: the nearest deck floor (on the stairs: the nearer landing)."""
        return min(LEVEL_Z, key=lambda lvl: abs(LEVEL_Z[lvl] - z_foot))

    def summary(self) -> dict:
        g = self.static
        return {"triangles_static": int(len(g.faces)), "lamps": len(self.lamps),
                "rooms": len(self.rooms), "cabins_per_deck": 2 * self.params.modules,
                "corridor_length_m": self.Lc, "engine_hall_m": [self.Xh0, self.X1],
                "open_deck": {"L2": f"front deck x in [{-self.Lo}, 0]", "L3": "bridge wing x in [-2.5, 0]"}}

"""Walked routes: waypoints through the vessel, then a person walking them, sampled at 5 Hz.

A route is a list of steps ("engine_loop", "stairs", "deck_walk", …) that `plan` turns into
waypoints (foot positions with a lateral-freedom weight, a speed factor and optional stops).
`walk` smooths the polyline, lets a walker follow it at 0.8–1.4 m/s (slowing for doors, turns
and stairs, stopping where asked and looking around), adds a lateral offset that wanders,
head bob and sway, a camera height of 1.6–1.8 m and a slow yaw drift of the camera against the
walking direction, and samples the pose every 0.2 s.

Heading convention (labels.csv `heading_deg`, MCAP pose): the direction the panorama's forward
axis (its centre column, azimuth 0) points to, in degrees counter-clockwise from ship +X about
+Z (ship +Y = 90°).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from proteus_edge.core.ship import XHZ_DECKS
from proteus_edge.sim.vessel import CORRIDOR_HALF, LEVEL_Z, MODULE, Vessel

FRAME_DT = 0.2          # 5 Hz


@dataclass
class Waypoint:
    x: float
    y: float
    z: float                 # foot height (ship frame)
    lat: float = 1.0         # how much lateral offset is allowed here (0 in doorways, stairs)
    speed: float = 1.0       # speed factor (doors, cabins, stairs are slower)
    stop: float = 0.0        # seconds to stand here looking around
    tag: str | None = None   # L0 scene of the segment that starts here
    deck: str | None = None  # deck to file frames under (stairs: the deck being walked to)


@dataclass
class Pose:
    frame: int
    t_s: float
    x: float                 # deck-local ship frame (no deck offset)
    y: float
    z_cam: float
    z_foot: float
    heading_deg: float
    speed: float
    yaw_rate_dps: float
    deck: str
    scene: str


# ---------------------------------------------------------------------- planning
class Planner:
    def __init__(self, vessel: Vessel):
        self.v = vessel
        self.wps: list[Waypoint] = []

    def add(self, x, y, z, **kw) -> None:
        self.wps.append(Waypoint(float(x), float(y), float(z), **kw))

    @property
    def here(self) -> Waypoint:
        return self.wps[-1]

    def stairs(self, lower: str, up: bool) -> None:
        """Switchback flights between `lower` and the deck above it."""
        a = self.v.anchors[f"stairs.{lower}"]
        xs, run, zb, zm, zt = a["xs"], a["run"], a["zb"], a["zmid"], a["ztop"]
        X1 = self.v.X1
        turn = min(xs + run + 0.75, X1 - 0.7)
        pts = [(self.v.Lc + 0.7, 0.0, zb), (xs - 0.1, 1.1, zb), (xs + run, 1.1, zm),
               (turn, 0.9, zm), (turn, -0.9, zm), (xs + run, -1.1, zm), (xs - 0.1, -1.1, zt),
               (self.v.Lc + 0.7, 0.0, zt)]
        if not up:
            pts = pts[::-1]
        # frames on the flights are filed under the deck the walker is heading to, so each
        # deck's chronological sequence ends on that deck (its test split is a revisit)
        dest = self.v.deck_of_height(pts[-1][2])
        for i, p in enumerate(pts):
            self.add(*p, lat=0.0, speed=0.7, deck=dest if i > 0 else None)

    def landing_to_corridor(self, lvl: str) -> None:
        self.add(self.v.Lc - 0.4, 0.0, LEVEL_Z[lvl], lat=0.2, speed=0.8)

    def corridor_to(self, lvl: str, x: float, side: float = 0.0) -> None:
        z = LEVEL_Z[lvl]
        x0 = self.here.x
        n = max(1, int(abs(x - x0) / MODULE))
        for i in range(1, n + 1):
            self.add(x0 + (x - x0) * i / n, side, z)

    def cabin(self, lvl: str, k: int, s: int, stop: float = 2.5) -> None:
        """Walk into cabin (k, side s) through its door, loop inside, come back out."""
        z = LEVEL_Z[lvl]
        x0 = k * MODULE
        xd = x0 + 1.5
        cw = CORRIDOR_HALF
        self.corridor_to(lvl, xd + (0.6 if self.here.x > xd else -0.6))
        self.add(xd, s * 0.35, z, lat=0.3, speed=0.7)
        self.add(xd, s * cw, z, lat=0.0, speed=0.6)
        self.add(xd, s * 1.6, z, lat=0.0, speed=0.6)
        self.add(x0 + 1.85, s * 2.45, z, lat=0.0, speed=0.6, stop=stop)
        self.add(x0 + 1.45, s * 2.8, z, lat=0.0, speed=0.6)
        self.add(x0 + 1.3, s * 2.0, z, lat=0.0, speed=0.6)
        self.add(xd, s * 1.3, z, lat=0.0, speed=0.6)
        self.add(xd, s * cw, z, lat=0.0, speed=0.6)
        self.add(xd, s * 0.35, z, lat=0.3, speed=0.7)

    def open_deck(self, lvl: str, reverse: bool = False, stop: float = 3.0, short: bool = False) -> None:
        """From the corridor's front end through the door, around the open deck, back in."""
        z = LEVEL_Z[lvl]
        self.corridor_to(lvl, 1.2)
        self.add(0.5, 0.0, z, lat=0.0, speed=0.7)
        self.add(-0.6, 0.0, z, lat=0.0, speed=0.7)
        if lvl == "L2":
            hx, xf = self.v.anchors["open_L2"]["hatch_x"], self.v.anchors["open_L2"]["x_front"]
            loop = [(-1.6, 2.6), (hx, 2.6), (xf + 1.4, 1.8), (xf + 1.4, -1.4),
                    (xf + 2.2, -3.2), (hx, -3.0), (-1.6, -2.4)]
            stops = {2: stop}
            if short:                    # only round the aft end of the hatch
                loop = [(-1.6, 2.5), (hx + 0.2, 2.6), (hx + 0.2, -2.6), (-1.6, -2.4)]
                stops = {1: stop}
        else:
            x = self.v.anchors["open_L3"]["x"]
            loop = [(x, 1.5), (x, 5.2), (x, 1.0), (x, -1.5), (x, -5.2), (x, -1.0)]
            stops = {1: stop, 4: stop * 0.7}
        if reverse:
            loop = [(px, -py) for px, py in loop]
        for i, (px, py) in enumerate(loop):
            self.add(px, py, z, lat=1.5, speed=1.0, stop=stops.get(i, 0.0))
        self.add(-0.6, 0.0, z, lat=0.0, speed=0.7)
        self.add(0.5, 0.0, z, lat=0.0, speed=0.7)
        self.add(1.3, 0.0, z, lat=0.5, speed=0.9)

    def engine_loop(self, reverse: bool = False, fraction: float = 1.0) -> None:
        """The walkway ring around the main engine, starting and ending at the stairwell; its
        arc length splits into thirds: scenes 012, 013, 014 (canonical direction)."""
        a = self.v.anchors["engine_loop"]
        xa, xb, yl = a["xa"], a["xb"], a["y"]
        ring = [(xb, 0.0), (xb, yl), (xa, yl), (xa, -yl), (xb, -yl), (xb, 0.0)]
        seg = [math.dist(ring[i], ring[i + 1]) for i in range(len(ring) - 1)]
        perim = sum(seg)
        # dense points along the ring with their arc length
        pts, arcs = [], []
        acc = 0.0
        for i, L in enumerate(seg):
            n = max(1, int(L / 1.0))
            for j in range(n):
                f = j / n
                pts.append((ring[i][0] + (ring[i + 1][0] - ring[i][0]) * f,
                            ring[i][1] + (ring[i + 1][1] - ring[i][1]) * f))
                arcs.append(acc + L * f)
            acc += L
        pts.append(ring[-1])
        arcs.append(perim)
        if reverse:                      # arcs stay canonical, so tags stay geometric
            pts, arcs = pts[::-1], arcs[::-1]
        keep = max(2, int(round(len(pts) * fraction)))
        tag = [self._loop_tag((arcs[i] + arcs[min(i + 1, len(arcs) - 1)]) / 2, perim)
               for i in range(len(pts))]
        self.add(self.v.Lc - 0.3, 0.0, 0.0, lat=0.2, speed=0.8, tag=tag[0])
        for i in range(keep):
            self.add(pts[i][0], pts[i][1], 0.0, lat=1.0, tag=tag[i])
        if fraction >= 1.0:
            self.add(self.v.Lc - 0.3, 0.0, 0.0, lat=0.2, speed=0.8, tag=tag[keep - 1])

    @staticmethod
    def _loop_tag(arc: float, perim: float) -> str:
        return ("012", "013", "014")[min(2, max(0, int(3 * arc / perim)))]


def _stair_foot(p: Planner, lvl: str) -> None:
    p.add(p.v.Lc + 0.7, 0.0, LEVEL_Z[lvl], lat=0.0, speed=0.6)


def plan(vessel: Vessel, steps: list[tuple]) -> list[Waypoint]:
    """Route steps -> waypoints. Steps:
    ("start", level) — at the stair landing of `level`; ("at", level, x[, y]) — on a corridor;
    ("stairs", lower, up);
    ("engine_loop", {"reverse": bool, "fraction": f});
    ("corridor", level, x, side) — walk the corridor to x (lateral side offset);
    ("cabin", level, k, side);
    ("open_deck", level, {"reverse": bool});
    ("landing", level) — back to the stair landing."""
    p = Planner(vessel)
    for step in steps:
        kind = step[0]
        if kind == "start":
            _stair_foot(p, step[1])
        elif kind == "at":                       # start anywhere on a corridor centre line
            p.add(step[2], step[3] if len(step) > 3 else 0.0, LEVEL_Z[step[1]])
        elif kind == "stairs":
            p.stairs(step[1], step[2])
        elif kind == "engine_loop":
            p.engine_loop(**(step[1] if len(step) > 1 else {}))
        elif kind == "corridor":
            if p.here.x > vessel.Lc - 0.5:
                p.landing_to_corridor(step[1])
            p.corridor_to(step[1], step[2], step[3] if len(step) > 3 else 0.0)
        elif kind == "cabin":
            if p.here.x > vessel.Lc - 0.5:
                p.landing_to_corridor(step[1])
            p.cabin(step[1], step[2], step[3])
        elif kind == "open_deck":
            if p.here.x > vessel.Lc - 0.5:
                p.landing_to_corridor(step[1])
            p.open_deck(step[1], **(step[2] if len(step) > 2 else {}))
        elif kind == "landing":
            p.corridor_to(step[1], vessel.Lc - 0.4)
            _stair_foot(p, step[1])
        else:
            raise ValueError(f"unknown route step {kind!r}")
    return p.wps


# ---------------------------------------------------------------------- walking
def _smooth(a: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(a) < 3:
        return a
    pad = window // 2
    ext = np.concatenate([np.repeat(a[:1], pad, 0), a, np.repeat(a[-1:], pad, 0)])
    kernel = np.ones(window) / window
    return np.stack([np.convolve(ext[:, i], kernel, mode="valid") for i in range(a.shape[1])], 1)[:len(a)]


@dataclass(frozen=True)
class WalkStyle:
    cam_height: float = 1.7       # metres above the feet
    offset: float = 0.0           # lateral offset of this run from the centre lines (m)
    speed: float = 1.1            # mean walking speed
    drift_deg: float = 14.0       # amplitude of the camera's slow yaw drift
    bob: float = 0.025            # head bob amplitude (m)


def walk(vessel: Vessel, wps: list[Waypoint], style: WalkStyle, rng: np.random.Generator,
         t0_s: float = 0.0) -> list[Pose]:
    step = 0.05
    # densify the polyline (5 cm) carrying the per-waypoint attributes
    P = np.array([[w.x, w.y, w.z] for w in wps])
    attrs = np.array([[w.lat, w.speed] for w in wps])
    dense, dattr, stop_at, tags, dhint = [P[0]], [attrs[0]], {}, [wps[0].tag], [wps[0].deck]
    for i in range(len(wps) - 1):
        L = float(np.linalg.norm(P[i + 1] - P[i]))
        n = max(1, int(math.ceil(L / step)))
        for j in range(1, n + 1):
            f = j / n
            dense.append(P[i] + (P[i + 1] - P[i]) * f)
            dattr.append(attrs[i] + (attrs[i + 1] - attrs[i]) * f)
            tags.append(wps[i + 1].tag if j == n else wps[i].tag if wps[i].tag else wps[i + 1].tag)
            dhint.append(wps[i + 1].deck)
        if wps[i + 1].stop > 0:
            stop_at[len(dense) - 1] = wps[i + 1].stop
    dense, dattr = np.array(dense), np.array(dattr)
    # smooth corners (~0.8 m window) — xy and z — then re-measure arc length
    dense = _smooth(dense, 17)
    dattr = _smooth(dattr, 31)
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    tangent = np.gradient(dense[:, :2], axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    walk_dir = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    # curvature slows the walker down
    curv = np.abs(np.gradient(walk_dir)) / np.maximum(np.gradient(arc), 1e-6)
    curv = _smooth(curv[:, None], 21)[:, 0]
    ph = rng.uniform(0, 2 * np.pi, 8)
    stops = sorted((arc[i], d) for i, d in stop_at.items())

    dt = 0.05
    t, s, v = 0.0, 0.0, 0.0
    heading = float(walk_dir[0])
    stop_idx, stop_until, stop_start = 0, -1.0, 0.0
    frames: list[Pose] = []
    next_frame_t = 0.0
    prev_heading = None
    frame = 0
    while True:
        i = min(int(np.searchsorted(arc, s)), len(arc) - 1)
        lat_w, spd_f = dattr[i]
        base = style.speed + 0.22 * math.sin(2 * math.pi * t / 13.0 + ph[0]) \
            + 0.06 * math.sin(2 * math.pi * t / 4.3 + ph[1])
        base = min(1.4, max(0.8, base))
        target = base * spd_f / (1.0 + 0.6 * curv[i])
        standing = stop_until > t
        if not standing and stop_idx < len(stops):
            d_stop = stops[stop_idx][0] - s
            if d_stop <= 0.02:
                stop_start, stop_until = t, t + stops[stop_idx][1]
                stop_idx += 1
                standing = True
            else:
                target = min(target, math.sqrt(2 * 0.8 * d_stop) + 0.05)
        d_end = total - s
        target = min(target, math.sqrt(2 * 0.8 * max(d_end, 0.0)) + 0.05)
        if standing:
            target = 0.0
        v += (target - v) * min(1.0, dt / 0.6)
        if standing:
            v = min(v, 0.3) * 0.5
        s = min(total, s + v * dt)
        # camera heading: low-passed walking direction + slow drift (+ looking around at stops)
        heading += (walk_dir[i] - heading) * min(1.0, dt / (0.5 if v > 0.3 else 1.2))
        drift = math.radians(style.drift_deg) * (0.7 * math.sin(2 * math.pi * t / 41.0 + ph[2])
                                                 + 0.3 * math.sin(2 * math.pi * t / 17.0 + ph[3]))
        look = 0.0
        if standing:
            dur = stop_until - stop_start
            look = math.radians(40.0) * math.sin(2 * math.pi * (t - stop_start) / max(dur, 0.5))
        t += dt
        if t + 1e-9 >= next_frame_t:
            off = lat_w * (style.offset + 0.08 * math.sin(2 * math.pi * s / 7.0 + ph[4])
                           + 0.05 * math.sin(2 * math.pi * s / 3.1 + ph[5]))
            sway = 0.012 * math.sin(math.pi * s / 0.7 + ph[6])
            xy = dense[i, :2] + normal[i] * (off + sway)
            z_foot = float(dense[i, 2])
            bob = style.bob * min(1.0, v / 1.1) * math.sin(2 * math.pi * s / 0.7 + ph[7])
            h = math.degrees(heading + drift + look)
            yaw_rate = 0.0 if prev_heading is None else (h - prev_heading) / FRAME_DT
            prev_heading = h
            deck = dhint[i] or vessel.deck_of_height(z_foot)
            frames.append(Pose(frame, t0_s + next_frame_t, float(xy[0]), float(xy[1]),
                               z_foot + style.cam_height + bob, z_foot, (h + 180.0) % 360.0 - 180.0,
                               v, yaw_rate, deck, tags[i] or ""))
            frame += 1
            next_frame_t += FRAME_DT
        if s >= total - 1e-6 and v < 0.06 and not standing:
            break
        if t > 36000:
            raise RuntimeError("route walk did not terminate")
    _assign_scenes(frames)
    return frames


def _assign_scenes(frames: list[Pose]) -> None:
    """Living decks file under their deck's scene; L0 frames under the loop segment they are
    on (frames on the stairs take the nearest L0 segment in time)."""
    l0 = [i for i, f in enumerate(frames) if f.deck == "L0" and f.scene]
    for i, f in enumerate(frames):
        if f.deck != "L0":
            f.scene = XHZ_DECKS.by_name(f.deck).scenes[0]
        elif not f.scene:
            if l0:
                j = min(l0, key=lambda k: abs(k - i))
                f.scene = frames[j].scene
            else:
                f.scene = "012"

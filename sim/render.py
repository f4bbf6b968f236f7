"""Ray-cast renderer for equirectangular panoramas of the vessel (embreex BVH, numpy shading).

One primary ray per pixel through `calib.equirect.pano_rays` rotated by the camera heading
(near the zenith and nadir, where equirectangular pixels crowd, one per 2 or 4 columns,
interpolated: pano_bands); shading per hit: procedural albedo of the face's material (textures.py) times the light of the
lamps in the hit point's room (Lambert, range-limited inverse-square, downward-biased ceiling
fixtures; computed once per 2x2 pixel block that lies on one plane) plus room ambient, the sun (with one shadow-ray batch) and sky ambient for outdoor
points, plus emission of lamp fixtures. Rays that miss see a sky (gradient, sun with halo,
clouds) or the sea (waves, sky reflection, sun glitter, haze at the horizon). Output is linear
HDR radiance; camera.py turns it into a camera image.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from proteus_edge.calib.equirect import pano_rays
from proteus_edge.sim import textures as tx
from proteus_edge.sim.meshbuild import Geometry
from proteus_edge.sim.vessel import SEA_Z, Vessel


@dataclass
class Lighting:
    """Everything about light that changes between runs."""

    lamp_on: np.ndarray                    # [n_lamps] bool
    lamp_gain: float = 1.0                 # global lamp intensity factor
    lamp_tint: tuple = (1.0, 1.0, 1.0)     # colour temperature shift of all lamps
    daylight: bool = True
    sun_dir: tuple = (0.5, 0.3, 0.6)       # unit vector toward the sun (ship frame)
    sun_power: float = 6.0                 # irradiance of the sun on a normal surface
    sky_power: float = 1.0                 # sky radiance scale
    cloudiness: float = 0.4
    shadows: bool = True
    seed: int = 0                          # texture seed (the vessel's)


@functools.lru_cache(maxsize=8)
def _body_rays(width: int, height: int) -> np.ndarray:
    return pano_rays(width, height).reshape(-1, 3).astype(np.float32)


class RenderScene:
    """The BVH and per-face lookup tables for one geometry variant of the vessel."""

    def __init__(self, vessel: Vessel, geometry: Geometry):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.vessel = vessel
        self.geometry = geometry
        v = geometry.vertices
        self.origin = v.min(axis=0)            # shift so float32 keeps millimetres
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._embree, vertices=(v - self.origin).astype(np.float32),
                     indices=geometry.faces.astype(np.int32))
        tri = v[geometry.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.face_normal = n.astype(np.float32)
        self.face_axis = np.argmax(np.abs(n), axis=1).astype(np.int8)
        # faces on one plane (normal to 1e-4, offset to 1 mm) share a plane id: a 2x2 pixel
        # block on one plane and in one room gets its lamp light computed once (_shared_points)
        plane = np.concatenate([np.round(n * 1e4), np.round(np.einsum("ij,ij->i", n, tri[:, 0])
                                                            * 1e3)[:, None]], axis=1)
        self.face_plane = np.unique(plane, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int32)
        assert (int(self.face_plane.max()) + 1) * len(vessel.rooms) < 2**31
        self.mats = vessel.materials.packed()
        self.face_material = geometry.material
        self.face_kind = self.mats["kind"][geometry.material]
        self.face_decal = geometry.decal
        self.face_lamp = geometry.lamp
        self.decal_frames = geometry.decal_frames.astype(np.float32)
        self.atlas = vessel.atlas.packed()
        lamps = vessel.lamps
        self.lamp_pos = np.array([l.pos for l in lamps], np.float32)
        self.lamp_col = np.array([l.color for l in lamps], np.float32)
        self.lamp_room = np.array([l.room for l in lamps], np.int32)
        self.room_ambient = np.array([r.ambient for r in vessel.rooms], np.float32)

    # ------------------------------------------------------------------ rays
    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit per ray: (distance, triangle id or -1)."""
        o = np.empty(dirs.shape, np.float32)
        o[...] = origins - self.origin.astype(np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        res = self._embree.run(o, d, output=1)
        return res["tfar"], res["primID"]

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        _, prim = self.cast(origins, dirs)
        return prim >= 0

    # ------------------------------------------------------------------ shading
    def albedo(self, P: np.ndarray, prim: np.ndarray, fp: np.ndarray, seed: int) -> np.ndarray:
        out = np.empty((len(prim), 3), np.float32)
        axis = self.face_axis[prim]
        x, y, z = P[:, 0], P[:, 1], P[:, 2]
        u = np.where(axis == 0, y, x)
        v = np.where(axis == 2, y, z)
        w = np.where(axis == 0, x, np.where(axis == 1, y, z))
        kind = self.face_kind[prim]
        order = np.argsort(kind, kind="stable")
        ks = kind[order]
        bounds = np.searchsorted(ks, np.arange(13))
        for k in range(12):
            sel = order[bounds[k]:bounds[k + 1]]
            if len(sel) == 0:
                continue
            if k == tx.DECAL:
                out[sel] = self._decal_colour(P[sel], prim[sel])
            else:
                out[sel] = tx.albedo(k, self.mats, self.face_material[prim[sel]], u[sel], v[sel],
                                     w[sel], fp[sel], seed)
        return out

    def _decal_colour(self, P: np.ndarray, prim: np.ndarray) -> np.ndarray:
        fr = self.decal_frames[self.face_decal[prim]]
        rel = P - fr[:, 0:3]
        eu, ev = fr[:, 3:6], fr[:, 6:9]
        s = np.einsum("ij,ij->i", rel, eu) / np.einsum("ij,ij->i", eu, eu)
        t = np.einsum("ij,ij->i", rel, ev) / np.einsum("ij,ij->i", ev, ev)
        img = fr[:, 9].astype(np.int64)
        size = self.atlas["size"][img]
        px = np.clip((s * size[:, 0]).astype(np.int64), 0, size[:, 0] - 1)
        py = np.clip(((1.0 - t) * size[:, 1]).astype(np.int64), 0, size[:, 1] - 1) + self.atlas["offset"][img]
        return self.atlas["atlas"][py, px]

    def shade(self, cam: np.ndarray, dirs: np.ndarray, light: Lighting,
              pixel_angle: float = 2 * math.pi / 1024, grid: tuple[int, int] | None = None
              ) -> np.ndarray:
        """Linear HDR radiance [N, 3] of rays from `cam` along unit `dirs` [N, 3];
        `pixel_angle` (radians) sets how fine a texture pattern a pixel can resolve. `grid`
        (height, width): the rays are an image's pixels in row order, which lets neighbouring
        pixels share their lamp light."""
        t, prim = self.cast(np.broadcast_to(cam, dirs.shape), dirs)
        hit = prim >= 0
        if hit.all():                      # indoors: skip the gathers and scatters
            return self._shade_hits(cam, dirs, t, prim, light, pixel_angle, grid, None)
        rad = np.empty((len(dirs), 3), np.float32)
        hi = np.nonzero(hit)[0]
        if len(hi):
            rad[hi] = self._shade_hits(cam, dirs[hi], t[hi], prim[hi], light, pixel_angle, grid, hi)
        mi = np.nonzero(~hit)[0]
        if len(mi):
            rad[mi] = environment(cam, dirs[mi], light)
        return rad

    def _shade_hits(self, cam, d, t, prim, light: Lighting, pixel_angle: float,
                    grid: tuple[int, int] | None = None, pix: np.ndarray | None = None) -> np.ndarray:
        """Radiance of hit rays; `pix`: their pixel indices in `grid` (None: all pixels hit)."""
        P = cam[None, :].astype(np.float32) + d * t[:, None]
        N = self.face_normal[prim]
        cos_in = np.einsum("ij,ij->i", N, d)
        N *= np.where(cos_in > 0, np.float32(-1), np.float32(1))[:, None]   # face the camera
        fp = t * pixel_angle / np.maximum(np.abs(cos_in), 0.15)
        alb = self.albedo(P, prim, fp, light.seed)
        room = self.vessel.grid.lookup(P + N * 0.06)
        if grid is None:
            irr = self._lamp_light(P, N, room, cam, light)
        else:
            irr = self._lamp_light_shared(P, N, room, prim, grid, pix, cam, light)
        outdoor = np.nonzero(room == 0)[0]
        if len(outdoor):
            irr[outdoor] += self._sky_light(P[outdoor], N[outdoor], light)
        rad = alb * irr
        lamp = self.face_lamp[prim]
        em = np.nonzero(lamp >= 0)[0]
        if len(em):
            on = light.lamp_on[lamp[em]]
            col = self.lamp_col[lamp[em]] / np.maximum(self.lamp_col[lamp[em]].max(1, keepdims=True), 1e-6)
            tint = np.asarray(light.lamp_tint, np.float32) * np.float32(6.0 * light.lamp_gain)
            rad[em] += col * tint * on[:, None]          # an off lamp is a lit diffuser
        return rad

    def _lamp_light_shared(self, P, N, room, prim, grid, pix, cam, light: Lighting) -> np.ndarray:
        """_lamp_light of an image's hits, lit once per 2x2 pixel block where the block's four
        pixels hit one plane in one room: lamp light varies slowly across a plane and a block is
        a few millimetres across at these resolutions, so the block is lit at its mean hit point.
        Pixels of other blocks (edges, decals, next to the sky) are lit alone. `pix`: the hits'
        pixel indices in the (height, width) `grid`, None when every pixel hit."""
        h, w = grid
        if h % 2 or w % 2:
            return self._lamp_light(P, N, room, cam, light)
        n, h2, w2 = h * w, h // 2, w // 2
        key = self.face_plane[prim] * np.int32(len(self.room_ambient)) + room
        if pix is not None:                # scatter the hits into the image
            def full(a, fill):
                out = np.full((n,) + a.shape[1:], fill, a.dtype)
                out[pix] = a
                return out
            key, P, N, room = full(key, -1), full(P, 0), full(N, 0), full(room, 0)
        b = key.reshape(h2, 2, w2, 2)
        first = b[:, 0, :, 0]
        same = ((first >= 0) & (b[:, 0, :, 1] == first) & (b[:, 1, :, 0] == first)
                & (b[:, 1, :, 1] == first))
        P4 = P.reshape(h2, 2, w2, 2, 3)
        block_P = ((P4[:, 0, :, 0] + P4[:, 0, :, 1]) + (P4[:, 1, :, 0] + P4[:, 1, :, 1]))[same] * np.float32(0.25)
        block_N = N.reshape(h2, 2, w2, 2, 3)[:, 0, :, 0][same]
        block_room = room.reshape(h2, 2, w2, 2)[:, 0, :, 0][same]
        alone = np.flatnonzero(np.broadcast_to(~same[:, None, :, None], b.shape).reshape(n) & (key >= 0))
        nb = len(block_P)
        irr = self._lamp_light(np.concatenate([block_P, P[alone]]), np.concatenate([block_N, N[alone]]),
                               np.concatenate([block_room, room[alone]]), cam, light)
        per_block = np.zeros((h2, w2, 3), np.float32)
        per_block[same] = irr[:nb]
        out = np.empty((h2, 2, w2, 2, 3), np.float32)
        out[...] = per_block[:, None, :, None, :]
        out = out.reshape(n, 3)
        out[alone] = irr[nb:]
        return out if pix is None else out[pix]

    LAMP_RANGE = 7.0      # metres; lamps are faded out to zero at this distance

    def _lamp_light(self, P, N, room, cam, light: Lighting) -> np.ndarray:
        """Irradiance from the lamps of each point's own room. Points are sorted by (room, x) so
        each lamp only touches the contiguous slice of points within LAMP_RANGE in x."""
        if len(P) == 0:
            return np.zeros((0, 3), np.float32)
        # sort by (room, x): one float64 key is exact (room * 4096 + x needs < 40 bits) and
        # sorts faster than lexsort; the result does not depend on the order of equal keys
        if np.abs(P[:, 0]).max() < 2048.0:
            sort_key = room.astype(np.float64)
            sort_key *= 4096.0
            sort_key += P[:, 0]
            order = np.argsort(sort_key)
        else:
            order = np.lexsort((P[:, 0], room))
        rs = room[order]
        px, py, pz = (np.ascontiguousarray(P[order, i]) for i in range(3))
        nx, ny, nz = (np.ascontiguousarray(N[order, i]) for i in range(3))
        acc = np.zeros((3, len(order)), np.float32)
        starts = np.concatenate([[0], np.flatnonzero(rs[1:] != rs[:-1]) + 1])   # rs is sorted
        uniq = rs[starts]
        ends = np.append(starts[1:], len(rs))
        R2 = np.float32(self.LAMP_RANGE ** 2)
        for r, a, b in zip(uniq, starts, ends):
            in_room = np.nonzero(self.lamp_room == r)[0]
            if len(in_room) == 0:
                continue
            on = in_room[light.lamp_on[in_room]]
            xs = px[a:b]
            for li in on:
                lx, ly, lz = self.lamp_pos[li]
                lo = a + np.searchsorted(xs, lx - self.LAMP_RANGE)
                hi = a + np.searchsorted(xs, lx + self.LAMP_RANGE)
                if hi <= lo:
                    continue
                # in place, in the order of: d2 = |L|^2 + 0.05, inv = 1 / sqrt(d2),
                # f = max(N.L inv, 0) * (0.15 + 0.85 max(Lz inv, 0)) * win^2 * inv^2
                # with win = max(1 - d2 / R^2, 0) (fixtures shine mostly down)
                Lx, Ly, Lz = lx - px[lo:hi], ly - py[lo:hi], lz - pz[lo:hi]
                tmp = np.empty_like(Lx)
                d2 = Lx * Lx
                d2 += np.multiply(Ly, Ly, out=tmp)
                d2 += np.multiply(Lz, Lz, out=tmp)
                d2 += np.float32(0.05)
                inv = np.sqrt(d2)
                np.divide(1.0, inv, out=inv)
                f = Lx * nx[lo:hi]
                f += np.multiply(Ly, ny[lo:hi], out=tmp)
                f += np.multiply(Lz, nz[lo:hi], out=tmp)
                f *= inv
                np.maximum(f, 0.0, out=f)
                down = np.multiply(Lz, inv, out=Lz)
                np.maximum(down, 0.0, out=down)
                down *= 0.85
                down += 0.15
                f *= down
                win = np.multiply(d2, 1.0 / R2, out=d2)
                np.subtract(1.0, win, out=win)
                np.maximum(win, 0.0, out=win)
                f *= win
                f *= win
                f *= np.multiply(inv, inv, out=inv)
                col = self.lamp_col[li]
                for c in range(3):
                    acc[c, lo:hi] += np.multiply(f, col[c], out=tmp)
            # bounce light: a share of the room's lamps that are on
            amb = self.room_ambient[r] * self.lamp_col[on].sum(0) / max(1, len(in_room))
            acc[:, a:b] += amb[:, None]
        irr = np.empty_like(P)
        tint = np.asarray(light.lamp_tint, np.float32) * np.float32(light.lamp_gain)
        irr[order] = np.ascontiguousarray(acc.T) * tint
        return irr

    def _sky_light(self, P, N, light: Lighting) -> np.ndarray:
        sky = np.asarray(sky_ambient(light), np.float32)
        irr = sky[None, :] * (0.55 + 0.45 * N[:, 2:3])
        if light.daylight and light.sun_power > 0:
            s = np.asarray(light.sun_dir, np.float32)
            cos = _dot3(N, s)
            lit = np.nonzero(cos > 0)[0]
            if len(lit):
                vis = np.ones(len(lit), np.float32)
                if light.shadows:
                    o = P[lit] + N[lit] * 0.01
                    vis = (~self.occluded(o, np.broadcast_to(s, o.shape))).astype(np.float32)
                irr[lit] += (cos[lit] * vis * light.sun_power)[:, None] * sun_colour(light)
        return irr


# ---------------------------------------------------------------------- sky and sea
def _dot3(v: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rows of `v` [N, 3] dotted with one 3-vector, without BLAS (whose threads would compete
    with the other render worker)."""
    out = v[:, 0] * s[0]
    out += v[:, 1] * s[1]
    out += v[:, 2] * s[2]
    return out


def sun_colour(light: Lighting) -> np.ndarray:
    elev = max(0.02, light.sun_dir[2])
    warm = np.clip(1.0 - elev * 2.0, 0.0, 1.0)        # low sun is warmer
    return np.array([1.0, 0.93 - 0.15 * warm, 0.85 - 0.35 * warm], np.float32)


def sky_ambient(light: Lighting) -> np.ndarray:
    if light.daylight:
        return np.array([0.55, 0.62, 0.75], np.float32) * light.sky_power
    return np.array([0.012, 0.014, 0.022], np.float32) * light.sky_power      # moonlit


def _sky(d: np.ndarray, light: Lighting) -> np.ndarray:
    dz = np.clip(d[:, 2], 0.0, 1.0)
    if light.daylight:
        zen = np.array([0.16, 0.33, 0.80], np.float32)
        hor = np.array([0.72, 0.80, 0.90], np.float32)
    else:
        zen = np.array([0.002, 0.0028, 0.007], np.float32)
        hor = np.array([0.009, 0.010, 0.016], np.float32)
    tt = np.sqrt(dz)[:, None]
    col = (hor * (1 - tt) + zen * tt) * light.sky_power
    up = dz > 0.03
    if light.cloudiness > 0 and up.any():
        k = 1.0 / np.maximum(dz[up], 0.03)
        cu, cv = d[up, 0] * k * 1.5, d[up, 1] * k * 1.5
        c = tx.fbm(cu, cv, light.seed + 991, 4)
        cover = np.clip((c - (1.0 - light.cloudiness)) * 4.0, 0.0, 1.0)[:, None]
        cloud = (np.array([0.85, 0.86, 0.9], np.float32) if light.daylight
                 else np.array([0.003, 0.003, 0.004], np.float32)) * light.sky_power
        col[up] = col[up] * (1 - cover) + cloud * cover
    if light.daylight:
        s = np.asarray(light.sun_dir, np.float32)
        cosang = _dot3(d, s)
        halo = 0.6 * np.exp((cosang - 1.0) * 40.0) + 6.0 * np.exp((cosang - 1.0) * 900.0)
        disk = (cosang > math.cos(math.radians(0.6))) * 300.0
        col += (halo + disk)[:, None] * sun_colour(light) * light.sky_power
    return col


def environment(cam: np.ndarray, d: np.ndarray, light: Lighting) -> np.ndarray:
    """Radiance of rays that leave the ship: sky above the horizon, sea below."""
    out = np.empty((len(d), 3), np.float32)
    down = d[:, 2] < -1e-4
    out[~down] = _sky(d[~down], light)
    if down.any():
        dd = d[down]
        tsea = (SEA_Z - cam[2]) / dd[:, 2]
        x = cam[0] + dd[:, 0] * tsea
        y = cam[1] + dd[:, 1] * tsea
        wave = tx.fbm(x / 3.0, y / 1.2, light.seed + 7, 3) - 0.5
        refl = dd * np.array([1, 1, -1], np.float32)
        refl[:, 0] += wave * 0.08
        refl[:, 2] = np.abs(refl[:, 2]) + 0.02
        refl /= np.linalg.norm(refl, axis=1, keepdims=True)
        fres = (0.02 + 0.98 * (1.0 - np.clip(-dd[:, 2], 0, 1)) ** 5)[:, None]
        body = (np.array([0.012, 0.035, 0.05], np.float32) if light.daylight
                else np.array([0.0004, 0.0008, 0.0012], np.float32)) * light.sky_power
        light_nc = Lighting(light.lamp_on, daylight=light.daylight, sun_dir=light.sun_dir,
                            sky_power=light.sky_power, cloudiness=0.0, seed=light.seed)
        sky = _sky(refl, light_nc)
        col = body * (1 + wave[:, None]) + fres * np.minimum(sky, 30.0)
        haze = (1.0 - np.exp(-np.abs(tsea) / 2500.0))[:, None]
        hor = _sky(np.array([[1.0, 0.0, 0.0]], np.float32), light_nc)[0]
        out[down] = col * (1 - haze) + hor * haze
    return out


def _rotate(body: np.ndarray, heading_deg: float) -> np.ndarray:
    h = math.radians(heading_deg)
    c, s = np.float32(math.cos(h)), np.float32(math.sin(h))
    out = np.empty_like(body)
    out[:, 0] = c * body[:, 0] - s * body[:, 1]
    out[:, 1] = s * body[:, 0] + c * body[:, 1]
    out[:, 2] = body[:, 2]
    return out


def world_dirs(width: int, height: int, heading_deg: float) -> np.ndarray:
    """Ship-frame unit rays of every pano pixel for a camera whose forward axis points at
    `heading_deg` (CCW from ship +X, about +Z); the body frame is calib.equirect's."""
    return _rotate(_body_rays(width, height), heading_deg)


@functools.lru_cache(maxsize=8)
def pano_bands(width: int, height: int) -> tuple[tuple[int, int, int], ...]:
    """Row bands (first row, end row, column step) in which a panorama is ray cast.

    An equirectangular row at latitude e spans 360° * cos(e): towards the zenith and nadir its
    pixels crowd far closer than the angular resolution of the image at the horizon (the one a
    360° camera's lenses have everywhere; its equirectangular output is interpolated there).
    Rows where cos(e) <= 1/2 are cast at every 2nd column, rows where cos(e) <= 1/4 at every
    4th, and interpolated around the row: a sample still spans no wider an angle than a pixel
    at the horizon, and about a fifth of the rays and shading is saved."""
    if width % 16 or height % 4:
        return ((0, height, 1),)
    lat = np.radians(90.0 - (np.arange(height // 2) + 0.5) / height * 180.0)
    q = int(np.count_nonzero(np.cos(lat) <= 0.25)) // 2 * 2     # even: rows pair into blocks
    h = int(np.count_nonzero(np.cos(lat) <= 0.5)) // 2 * 2
    bands = [(0, q, 4), (q, h, 2), (h, height - h, 1), (height - h, height - q, 2),
             (height - q, height, 4)]
    return tuple(b for b in bands if b[1] > b[0])


def render_pano(scene: RenderScene, cam_pos, heading_deg: float, width: int, height: int,
                light: Lighting) -> np.ndarray:
    """Linear HDR panorama [H, W, 3] (RGB) seen from `cam_pos` (ship frame, deck-local);
    rows near the zenith and nadir are cast at fewer columns (pano_bands)."""
    cam = np.asarray(cam_pos, np.float32)
    body = _body_rays(width, height).reshape(height, width, 3)
    out = np.empty((height, width, 3), np.float32)
    for r0, r1, step in pano_bands(width, height):
        cols = width // step
        d = _rotate(np.ascontiguousarray(body[r0:r1, ::step]).reshape(-1, 3), heading_deg)
        rad = scene.shade(cam, d, light, 2 * math.pi / width, (r1 - r0, cols))
        rad = rad.reshape(r1 - r0, cols, 3)
        out[r0:r1, ::step] = rad
        if step > 1:                          # linear in azimuth, around the 360° seam
            nxt = np.roll(rad, -1, axis=1)
            for k in range(1, step):
                f = np.float32(k / step)
                out[r0:r1, k::step] = rad * (1 - f) + nxt * f
    return out

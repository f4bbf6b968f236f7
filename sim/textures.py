"""Materials and procedural textures of the synthetic vessel, evaluated at ray hit points.

Every face of the vessel mesh carries a material id. A material has a texture *kind* (paint,
tiles, wood, grating, …), two colours (sRGB, converted to linear here) and a pattern scale.
Textures are functions of the hit position (planar UVs taken from the two axes perpendicular to
the face's dominant normal axis), so nothing has to be unwrapped. Text cues (room-number plates,
deck signs, safety plans, machinery labels) are small images drawn with cv2.putText and mapped
onto their quads as decals.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Texture kinds (a material's pattern).
PAINT, TILES, WOOD, METAL, GRATING, CHECKER, PANELS, RUSTY, DECAL, EMISSIVE, FABRIC, WALLPANEL = range(12)


def srgb_to_linear(c) -> np.ndarray:
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


@dataclass(frozen=True)
class Material:
    name: str
    kind: int
    color: tuple[float, float, float]            # sRGB 0..1
    color2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0                           # pattern size in metres
    contrast: float = 0.12                       # strength of the noise modulation


class MaterialTable:
    """Name -> id registry; the renderer reads the packed arrays."""

    def __init__(self):
        self.materials: list[Material] = []
        self.ids: dict[str, int] = {}

    def add(self, m: Material) -> int:
        if m.name in self.ids:
            return self.ids[m.name]
        self.ids[m.name] = len(self.materials)
        self.materials.append(m)
        return self.ids[m.name]

    def __getitem__(self, name: str) -> int:
        return self.ids[name]

    def packed(self) -> dict[str, np.ndarray]:
        ms = self.materials
        return {
            "kind": np.array([m.kind for m in ms], np.int16),
            "color": srgb_to_linear([m.color for m in ms]),
            "color2": srgb_to_linear([m.color2 for m in ms]),
            "scale": np.array([m.scale for m in ms], np.float32),
            "contrast": np.array([m.contrast for m in ms], np.float32),
        }


# --------------------------------------------------------------------------- noise
_HASH_X, _HASH_Y, _HASH_MIX = np.uint32(374761393), np.uint32(668265263), np.uint32(1274126177)


def _lattice_key(i: np.ndarray) -> np.ndarray:
    """uint32 of integer-valued lattice coordinates, wrapping as int64 -> uint32 does."""
    return np.ascontiguousarray(i.astype(np.int64).view(np.uint32)[..., ::2])   # low words


def _mix(h: np.ndarray) -> np.ndarray:
    """Finalize uint32 hashes (in place) -> float in [0, 1)."""
    h ^= h >> np.uint32(13)
    h *= _HASH_MIX
    h ^= h >> np.uint32(16)
    h &= np.uint32(0xFFFFFF)
    out = h.astype(np.float32)
    out *= np.float32(1.0 / 0x1000000)          # exact: a power of two
    return out


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice hash -> float in [0, 1) (wrapping uint32 arithmetic, vectorized)."""
    return _mix(ix.astype(np.uint32) * _HASH_X + iy.astype(np.uint32) * _HASH_Y
                + np.uint32(seed * 2246822519 % 2**32))


def value_noise(u: np.ndarray, v: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing."""
    fu, fv = np.floor(u), np.floor(v)
    tu = np.subtract(u, fu).astype(np.float32, copy=False)
    tv = np.subtract(v, fv).astype(np.float32, copy=False)
    # smoothstep t * t * (3 - 2 t), in place
    su = np.multiply(tu, 2)
    np.subtract(3, su, out=su)
    tu *= tu
    tu *= su
    np.multiply(tv, 2, out=su)
    np.subtract(3, su, out=su)
    tv *= tv
    tv *= su
    # the hash is linear in the lattice coordinates before its finalizer, so the four corners
    # are the first one plus constants (same values as _hash of each corner)
    a = _lattice_key(fu) * _HASH_X
    a += _lattice_key(fv) * _HASH_Y
    a += np.uint32(seed * 2246822519 % 2**32)
    b = a + _HASH_X
    c = a + _HASH_Y
    d = b + _HASH_Y
    a, b, c, d = _mix(a), _mix(b), _mix(c), _mix(d)
    # (a + (b - a) tu) (1 - tv) + (c + (d - c) tu) tv, in place
    b -= a
    b *= tu
    b += a
    d -= c
    d *= tu
    d += c
    b *= np.subtract(1, tv, out=su)
    d *= tv
    b += d
    return b


def fbm(u: np.ndarray, v: np.ndarray, seed: int = 0, octaves: int = 2) -> np.ndarray:
    out = value_noise(u, v, seed)
    amp, total = 0.5, 1.0
    for o in range(1, octaves):
        out += amp * value_noise(u * (2 ** o), v * (2 ** o), seed + 17 * o)
        total += amp
        amp *= 0.5
    return out / total


def cell_random(u: np.ndarray, v: np.ndarray, size: float, seed: int = 0) -> np.ndarray:
    """One random value per size x size cell (per-tile / per-panel brightness)."""
    return _hash(np.floor(u / size).astype(np.int64), np.floor(v / size).astype(np.int64), seed)


def _frac(x):
    return (x - np.floor(x)).astype(np.float32)


# --------------------------------------------------------------------------- albedo
def albedo(kind: int, mats: dict[str, np.ndarray], mat_ids: np.ndarray, u: np.ndarray,
           v: np.ndarray, w: np.ndarray, fp: np.ndarray, seed: int) -> np.ndarray:
    """Linear RGB albedo [n, 3] for hit points of one texture kind.

    u, v: planar coordinates on the surface (metres), w: the coordinate along the dominant normal
    axis (lets the same wall pattern differ per deck); fp: the pixel footprint on the surface in
    metres — patterns finer than a pixel fade to their mean instead of aliasing into moiré.
    """
    n = len(mat_ids)
    if n and mat_ids.min() == mat_ids.max():     # one material: its constants broadcast
        mat_ids = mat_ids[:1]
    c1 = mats["color"][mat_ids]
    c2 = mats["color2"][mat_ids]
    s = mats["scale"][mat_ids]
    k = mats["contrast"][mat_ids]

    def aa(period):                      # 1 while the pattern is resolved, 0 once sub-pixel
        return np.clip(1.5 - 2.0 * fp / period, 0.0, 1.0).astype(np.float32)

    if kind == PAINT:
        g = fbm(u / 0.6 + w * 0.37, v / 0.6, seed, 2)
        m = 1.0 + k * (g - 0.5) * 2.0
        return c1 * m[:, None]
    if kind == RUSTY:
        # scale = how rusty (0..1): blotches from low-frequency noise, streaks running down
        g = fbm(u / 0.45 + w * 0.37, v / 0.45, seed + 5, 3)
        a05 = aa(0.05)
        streak = _fine_noise(u, v, 0.05, 1.5, seed + 9, a05)
        thr = 0.78 - 0.18 * s
        rust = np.clip((g - thr) * 7.0 + (streak - 0.5) * 0.4 * a05, 0.0, 1.0)
        base = c1 * (1.0 + k * (value_noise(u / 0.3, v / 0.3, seed) - 0.5) * 2)[:, None]
        return base * (1 - rust[:, None]) + c2 * rust[:, None]
    if kind == TILES:
        fu, fv = _frac(u / s), _frac(v / s)
        grout = ((np.minimum(fu, 1 - fu) < 0.03) | (np.minimum(fv, 1 - fv) < 0.03)).astype(np.float32)
        tile = 0.9 + 0.2 * _hash(np.floor(u / s).astype(np.int64), np.floor(v / s).astype(np.int64), seed)
        a02 = aa(0.02)
        speck = _fine_noise(u, v, 0.02, 0.02, seed + 3, a02)
        col = c1 * (tile * (1 + k * a02 * (speck - 0.5)))[:, None]
        return _blend(col, c2, grout, aa(0.06 * s), 0.12)
    if kind == WOOD:
        warp = value_noise(u * 0.5, v * 4.0, seed + 11)
        grain = 0.5 + 0.5 * np.sin((v / s + 3.0 * warp) * 2 * np.pi)
        grain = 0.5 + (grain - 0.5) * aa(s)
        plank = _hash(np.floor(u / 0.18).astype(np.int64), np.zeros(n, np.int64), seed + 2)
        t = (grain * 0.7 + plank * 0.3)[:, None]
        return c1 * (1 - t) + c2 * t
    if kind == METAL:
        a01 = aa(0.01)
        b = _fine_noise(u, v, 0.01, 0.4, seed + 21, a01)
        g = fbm(u / 0.5, v / 0.5, seed + 4, 2)
        return c1 * (1 + k * a01 * (b - 0.5) + k * (g - 0.5))[:, None]
    if kind == GRATING:
        fu, fv = _frac(u / 0.035), _frac(v / 0.1)
        bar = ((fu < 0.3) | (fv < 0.12)).astype(np.float32)
        g = 1 + k * (fbm(u / 0.7, v / 0.7, seed + 8, 2) - 0.5) * 2
        col = _blend(c2, c1 * g[:, None], bar, aa(0.035), 0.38)
        seam = (np.minimum(_frac(u / 1.0), 1 - _frac(u / 1.0)) < 0.01).astype(np.float32)
        return _blend(col, c2, seam, aa(0.02), 0.02)
    if kind == CHECKER:
        a, b = _frac((u + v) / 0.06), _frac((u - v) / 0.06)
        half = _frac(u / 0.12) < 0.5
        ridge = ((np.abs(a - 0.5) < 0.12) & half | (np.abs(b - 0.5) < 0.12) & ~half).astype(np.float32)
        ridge = 0.24 + (ridge - 0.24) * aa(0.06)
        g = fbm(u / 0.9, v / 0.9, seed + 6, 2)
        return c1 * (1.0 + 0.25 * ridge + k * (g - 0.5) * 2)[:, None]
    if kind == PANELS:
        fu, fv = _frac(u / s), _frac(v / s)
        seam = ((np.minimum(fu, 1 - fu) < 0.012) | (np.minimum(fv, 1 - fv) < 0.012)).astype(np.float32)
        p = 0.94 + 0.1 * _hash(np.floor(u / s).astype(np.int64), np.floor(v / s).astype(np.int64), seed)
        a04 = aa(0.04)
        col = c1 * (p * (1 + k * a04 * (_fine_noise(u, v, 0.04, 0.04, seed, a04) - 0.5)))[:, None]
        return _blend(col, c2, seam, aa(0.024 * s), 0.048)
    if kind == WALLPANEL:
        fu = _frac(u / s)
        seam = (np.minimum(fu, 1 - fu) < 0.006).astype(np.float32)
        g = fbm(u / 0.5 + w * 0.37, v / 0.5, seed + 12, 2)
        col = c1 * (1 + k * (g - 0.5) * 2)[:, None]
        return _blend(col, c2, seam, aa(0.012 * s), 0.012)
    if kind == FABRIC:
        a008 = aa(0.008)
        f = _fine_noise(u, v, 0.008, 0.008, seed + 30, a008)
        g = value_noise(u / 0.3, v / 0.3, seed + 31)
        return c1 * (1 + k * a008 * (f - 0.5) + 0.5 * k * (g - 0.5))[:, None]
    return np.broadcast_to(c1, (n, 3))


def _fine_noise(u, v, su: float, sv: float, seed: int, resolved: np.ndarray) -> np.ndarray:
    """value_noise(u / su, v / sv) where a fine pattern is resolved (resolved > 0); elsewhere it
    is multiplied by resolved = 0 and not worth computing, so it is the mean 0.5 there (same
    result, bit for bit)."""
    idx = np.flatnonzero(resolved > 0)
    if len(idx) == len(u):
        return value_noise(u / su, v / sv, seed)
    out = np.full(len(u), 0.5, np.float32)
    if len(idx):
        out[idx] = value_noise(u[idx] / su, v[idx] / sv, seed)
    return out


def _blend(base: np.ndarray, other: np.ndarray, mask: np.ndarray, resolved: np.ndarray,
           coverage: float) -> np.ndarray:
    """`other` where mask is set, `base` elsewhere — or, where the pattern is below a pixel
    (resolved -> 0), the area-weighted mean of the two."""
    sharp = base * (1 - mask[:, None]) + other * mask[:, None]
    mean = base * (1 - coverage) + other * coverage
    r = resolved[:, None]
    return sharp * r + mean * (1 - r)


# --------------------------------------------------------------------------- decal images
def _canvas(w: int, h: int, bg) -> np.ndarray:
    img = np.empty((h, w, 3), np.uint8)
    img[:] = np.array(bg, np.uint8)[::-1]        # cv2 images are BGR
    return img


def _text(img, text, org, scale, color, thick=2, font=None):
    cv2.putText(img, text, org, font if font is not None else cv2.FONT_HERSHEY_SIMPLEX, scale,
                tuple(int(c) for c in color[::-1]), thick, cv2.LINE_AA)


def _centered(img, text, cy, scale, color, thick=2):
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    _text(img, text, ((img.shape[1] - tw) // 2, cy + th // 2), scale, color, thick)


def room_plate(number: str) -> np.ndarray:
    """Engraved door plate with the room number (the number encodes the deck: 1xx, 2xx, 3xx)."""
    img = _canvas(96, 48, (214, 196, 140))
    cv2.rectangle(img, (2, 2), (93, 45), (60, 60, 60), 2)
    _centered(img, number, 24, 1.05, (25, 25, 25), 2)
    return img


def deck_sign(deck_number: int) -> np.ndarray:
    img = _canvas(192, 96, (20, 60, 140))
    cv2.rectangle(img, (4, 4), (187, 91), (240, 240, 240), 3)
    _centered(img, f"DECK {deck_number}", 34, 1.25, (250, 250, 250), 3)
    _centered(img, "^ UP   v DOWN", 72, 0.6, (250, 220, 60), 2)
    return img


def safety_plan(deck_number: int, seed: int) -> np.ndarray:
    """A fire & safety plan poster: red frame, a tiny floor plan, symbols, the deck in small print."""
    rng = np.random.default_rng(seed)
    img = _canvas(120, 160, (245, 245, 238))
    cv2.rectangle(img, (2, 2), (117, 157), (30, 30, 200), 4)
    _text(img, "FIRE PLAN", (10, 22), 0.5, (200, 30, 30), 2)
    cv2.rectangle(img, (12, 34), (108, 118), (40, 40, 40), 1)
    for x in range(12, 108, 16):
        cv2.line(img, (x, 34), (x, 60), (40, 40, 40), 1)
        cv2.line(img, (x, 92), (x, 118), (40, 40, 40), 1)
    for _ in range(7):
        p = (int(rng.integers(16, 104)), int(rng.integers(38, 114)))
        cv2.circle(img, p, 3, [(30, 30, 220), (30, 160, 30), (220, 120, 20)][_ % 3], -1)
    _text(img, f"DECK {deck_number}", (26, 142), 0.5, (30, 30, 30), 1)
    return img


def label_sign(text: str, bg=(250, 210, 40), fg=(20, 20, 20), w: int = 160, h: int = 48) -> np.ndarray:
    img = _canvas(w, h, bg)
    cv2.rectangle(img, (2, 2), (w - 3, h - 3), fg, 2)
    scale = 0.9
    while scale > 0.3 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 2)[0][0] > w - 12:
        scale -= 0.05
    _centered(img, text, h // 2, scale, fg, 2)
    return img


def porthole(daylight: bool = True) -> np.ndarray:
    img = _canvas(64, 64, (150, 150, 150))
    cv2.circle(img, (32, 32), 30, (90, 90, 95), -1)
    glass = (200, 225, 245) if daylight else (20, 25, 40)
    cv2.circle(img, (32, 32), 24, glass, -1)
    cv2.circle(img, (32, 32), 24, (60, 60, 60), 2)
    return img


def hazard_stripes(w: int = 128, h: int = 32) -> np.ndarray:
    img = _canvas(w, h, (250, 200, 20))
    for x in range(-h, w, 24):
        pts = np.array([[x, h], [x + 12, h], [x + 12 + h, 0], [x + h, 0]], np.int32)
        cv2.fillPoly(img, [pts], (20, 20, 20))
    return img


class DecalAtlas:
    """Decal images stacked into one array so the renderer samples them with one gather."""

    def __init__(self):
        self.images: list[np.ndarray] = []
        self.keys: dict[str, int] = {}

    def add(self, key: str, make) -> int:
        if key not in self.keys:
            self.keys[key] = len(self.images)
            self.images.append(make())
        return self.keys[key]

    def packed(self) -> dict[str, np.ndarray]:
        width = max(im.shape[1] for im in self.images) if self.images else 1
        rows, offsets, sizes = [], [], []
        y = 0
        for im in self.images:
            h, w = im.shape[:2]
            pad = np.zeros((h, width, 3), np.uint8)
            pad[:, :w] = im[:, :, ::-1]                       # BGR -> RGB
            rows.append(pad)
            offsets.append(y)
            sizes.append((w, h))
            y += h
        atlas = np.concatenate(rows) if rows else np.zeros((1, 1, 3), np.uint8)
        return {"atlas": srgb_to_linear(atlas / 255.0),
                "offset": np.array(offsets, np.int32), "size": np.array(sizes, np.int32)}

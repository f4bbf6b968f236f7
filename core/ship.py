"""The ship frame: decks, their Y offsets, CAD scale and the paper's coordinate normalization.

Positions are metres in the ship frame with the deck's Y offset already applied, as in the XHZ
dataset (L0 -75, L1 -25, L2 +25, L3 +75), so decks that overlap in plan view stay apart.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Deck:
    name: str            # "L0" … "L3"
    index: int           # numeric id sent over the wire
    y_offset: float      # metres added to the local Y of this deck
    scenes: tuple[str, ...]


@dataclass(frozen=True)
class DeckTable:
    decks: tuple[Deck, ...]

    def by_name(self, name: str) -> Deck:
        for deck in self.decks:
            if deck.name == name:
                return deck
        raise KeyError(f"unknown deck {name!r}; known: {', '.join(self.names)}")

    def by_index(self, index: int) -> Deck:
        for deck in self.decks:
            if deck.index == index:
                return deck
        raise KeyError(f"unknown deck index {index}")

    def for_scene(self, scene_id: str) -> Deck:
        for deck in self.decks:
            if scene_id in deck.scenes:
                return deck
        raise KeyError(f"scene {scene_id!r} is on no deck of the deck table")

    @property
    def names(self) -> list[str]:
        return [d.name for d in self.decks]

    def to_ship(self, deck: str, local_xy) -> np.ndarray:
        """Deck-local position(s) [..., 2] (one (x, y) or an array of them) -> ship frame: the
        deck's Y offset added, x as it is."""
        xy = np.array(local_xy, np.float64)
        xy[..., 1] += self.by_name(deck).y_offset
        return xy

    def to_local(self, deck: str, ship_xy) -> np.ndarray:
        """Ship-frame position(s) [..., 2] (offset applied) -> deck-local."""
        xy = np.array(ship_xy, np.float64)
        xy[..., 1] -= self.by_name(deck).y_offset
        return xy

    def to_dict(self) -> list[dict]:
        return [{"name": d.name, "index": d.index, "y_offset": d.y_offset, "scenes": list(d.scenes)}
                for d in self.decks]

    @classmethod
    def from_dict(cls, rows: list[dict]) -> "DeckTable":
        return cls(tuple(Deck(r["name"], int(r["index"]), float(r["y_offset"]), tuple(r["scenes"]))
                         for r in rows))


# The XHZ vessel's table (paper, "Coordinate Post-Processing" and "Storage Architecture").
XHZ_DECKS = DeckTable((
    Deck("L0", 0, -75.0, ("012", "013", "014")),
    Deck("L1", 1, -25.0, ("011",)),
    Deck("L2", 2, 25.0, ("008",)),
    Deck("L3", 3, 75.0, ("018",)),
))


@dataclass(frozen=True)
class CoordNorm:
    """The paper's normalization: subtract the per-axis minimum, divide by the larger range s,
    map to [-1, 1]; the inverse is p = min + s * (p_norm + 1) / 2."""

    min_xy: tuple[float, float]
    scale: float

    @classmethod
    def fit(cls, xy: np.ndarray) -> "CoordNorm":
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        scale = float(max(hi - lo))
        return cls((float(lo[0]), float(lo[1])), scale if scale > 0 else 1.0)

    def normalize(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return (xy - np.asarray(self.min_xy)) / self.scale * 2.0 - 1.0

    def denormalize(self, xy_norm: np.ndarray) -> np.ndarray:
        xy_norm = np.asarray(xy_norm, dtype=np.float64)
        return np.asarray(self.min_xy) + self.scale * (xy_norm + 1.0) / 2.0

    def to_dict(self) -> dict:
        return {"min": list(self.min_xy), "scale": self.scale}

    @classmethod
    def from_dict(cls, d: dict) -> "CoordNorm":
        return cls((float(d["min"][0]), float(d["min"][1])), float(d["scale"]))


def deck_exits(xy: np.ndarray, deck: np.ndarray, time_ms: np.ndarray,
               scene: np.ndarray | None = None, merge_m: float = 2.0, max_gap_s: float = 10.0
               ) -> dict:
    """Where a walk in time order (the survey) changes deck, on both decks: for every change
    between consecutive frames, the last position on the old deck and the first on the new one
    (the stairs or the ladder). Points of one deck closer than `merge_m` are kept once.
    A change only counts where the walk is one walk: at most `max_gap_s` between the two frames
    and, with `scene`, from the last frame of one scene to the first of the next (scenes recorded
    apart, whose clocks overlap, give no exits).
    Returns {deck: float64 [n, 2]}; a deck the walk never leaves or enters is absent.
    The tracker refuses a deck change far from these points: a robot changes deck on stairs."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    deck, time_ms = np.asarray(deck), np.asarray(time_ms, np.int64)
    order = np.argsort(time_ms, kind="stable")
    xy, deck, time_ms = xy[order], deck[order], time_ms[order]
    change = deck[1:] != deck[:-1]
    change &= np.diff(time_ms) <= max_gap_s * 1000.0
    if scene is not None:
        scene = np.asarray(scene)[order]
        first = {s: time_ms[scene == s].min() for s in np.unique(scene)}
        last = {s: time_ms[scene == s].max() for s in np.unique(scene)}
        change &= np.array([time_ms[i] == last[scene[i]] and time_ms[i + 1] == first[scene[i + 1]]
                            for i in range(len(scene) - 1)], bool)
    points: dict = {}
    for i in np.flatnonzero(change):
        for d, p in ((deck[i].item(), xy[i]), (deck[i + 1].item(), xy[i + 1])):
            kept = points.setdefault(d, [])
            if all(np.hypot(*(p - q)) >= merge_m for q in kept):
                kept.append(p)
    return {d: np.array(v, np.float64) for d, v in points.items()}

"""The ship frame as one object: CAD drawing scale, the deck table and the coordinate normalization.

A `ShipFrame` is what a bundle carries to say how its positions relate to the vessel: it goes into
`calib.yaml` and the bundle manifest as a plain dict (`to_dict` / `from_dict`).

- CAD -> metres: the paper's labels were clicked on the ship's CAD drawings and converted at a
  ratio of 80 drawing units to 1 metre. Here metres = (cad - cad_origin) / cad_units_per_metre,
  per deck drawing (deck-local metres); the deck's Y offset then gives ship-frame metres.
- Ship frame <-> (deck, local x, y): ship = local + (0, deck.y_offset) (`DeckTable.to_ship` and
  `to_local` in core/ship.py).
- Normalization: the paper's [-1, 1] scaling (`CoordNorm`), fitted on the map's positions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from proteus_edge.core.ship import XHZ_DECKS, CoordNorm, DeckTable
from proteus_edge.core.errors import UserError

PAPER_CAD_UNITS_PER_METRE = 80.0


@dataclass(frozen=True)
class ShipFrame:
    decks: DeckTable = XHZ_DECKS
    cad_units_per_metre: float = PAPER_CAD_UNITS_PER_METRE
    cad_origin: tuple[float, float] = (0.0, 0.0)    # CAD coordinates of the deck-local origin
    norm: CoordNorm | None = None                   # fitted on the map's ship-frame positions

    def __post_init__(self):
        if not (math.isfinite(self.cad_units_per_metre) and self.cad_units_per_metre > 0):
            raise UserError(f"ship frame: cad_units_per_metre must be a positive number, "
                            f"got {self.cad_units_per_metre!r}")

    # -- CAD drawing units <-> deck-local metres -------------------------------------------
    def cad_to_metres(self, cad_xy) -> np.ndarray:
        cad_xy = np.asarray(cad_xy, dtype=np.float64)
        return (cad_xy - np.asarray(self.cad_origin)) / self.cad_units_per_metre

    def metres_to_cad(self, local_xy) -> np.ndarray:
        local_xy = np.asarray(local_xy, dtype=np.float64)
        return local_xy * self.cad_units_per_metre + np.asarray(self.cad_origin)

    # -- CAD drawing units <-> ship frame (deck-local metres <-> ship: DeckTable) ----------
    def cad_to_ship(self, deck: str, cad_xy) -> np.ndarray:
        return self.decks.to_ship(deck, self.cad_to_metres(cad_xy))

    def ship_to_cad(self, deck: str, ship_xy) -> np.ndarray:
        return self.metres_to_cad(self.decks.to_local(deck, ship_xy))

    def locate(self, ship_xy) -> tuple[str, np.ndarray]:
        """Ship-frame position -> (deck, local xy): the deck whose Y offset is nearest. The
        offsets exist to keep decks apart in plan view, so this holds while every deck's local
        |y| stays under half the spacing of the offsets (25 m for the XHZ table)."""
        ship_xy = np.asarray(ship_xy, dtype=np.float64)
        deck = min(self.decks.decks, key=lambda d: abs(float(ship_xy[1]) - d.y_offset))
        return deck.name, self.decks.to_local(deck.name, ship_xy)

    # -- the paper's [-1, 1] normalization -------------------------------------------------
    def fit_norm(self, ship_xy) -> "ShipFrame":
        """A copy whose normalization is fitted on these ship-frame positions [N, 2]."""
        xy = np.asarray(ship_xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0 or not np.isfinite(xy).all():
            raise UserError("ship frame: cannot fit the normalization on no positions or on "
                            "non-finite ones")
        return replace(self, norm=CoordNorm.fit(xy))

    def _need_norm(self) -> CoordNorm:
        if self.norm is None:
            raise UserError("ship frame has no normalization: fit it on the map's positions "
                            "first (ShipFrame.fit_norm)")
        return self.norm

    def normalize(self, ship_xy) -> np.ndarray:
        return self._need_norm().normalize(ship_xy)

    def denormalize(self, xy_norm) -> np.ndarray:
        return self._need_norm().denormalize(xy_norm)

    # -- serialization (calib.yaml, bundle manifest) ---------------------------------------
    def to_dict(self) -> dict:
        return {"cad": {"units_per_metre": float(self.cad_units_per_metre),
                        "origin": [float(self.cad_origin[0]), float(self.cad_origin[1])]},
                "decks": self.decks.to_dict(),
                "norm": self.norm.to_dict() if self.norm is not None else None}

    @classmethod
    def from_dict(cls, d) -> "ShipFrame":
        """Inverse of to_dict; a malformed dict is a UserError naming the bad field."""
        if not isinstance(d, dict):
            raise UserError(f"ship frame: expected a mapping, got {type(d).__name__}")
        field = "cad"
        try:
            cad = d.get("cad") or {}
            scale = _finite(cad.get("units_per_metre", PAPER_CAD_UNITS_PER_METRE))
            origin = cad.get("origin", [0.0, 0.0])
            if len(origin) != 2:
                raise ValueError("origin needs two numbers")
            origin = (_finite(origin[0]), _finite(origin[1]))
            field = "decks"
            decks = DeckTable.from_dict(d["decks"]) if "decks" in d else XHZ_DECKS
            if not decks.decks or len(set(decks.names)) != len(decks.names):
                raise ValueError("needs at least one deck and unique deck names")
            for deck in decks.decks:
                _finite(deck.y_offset)
            field = "norm"
            norm = None
            if d.get("norm") is not None:
                norm = CoordNorm.from_dict(d["norm"])
                if not (all(map(math.isfinite, norm.min_xy)) and math.isfinite(norm.scale)
                        and norm.scale > 0):
                    raise ValueError("needs finite min and a positive scale")
        except UserError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            raise UserError(f"ship frame: malformed '{field}' entry ({exc!r})") from None
        return cls(decks, scale, origin, norm)


def _finite(value) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{value!r} is not finite")
    return value

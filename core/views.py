"""Place descriptors: retrieval over several views of one panorama (beyond the paper).

The paper retrieves with one perspective crop. On a 360° camera the same frame also holds the
view behind, and the corridors of a ship repeat every few metres in one direction but not in
both at once (the front wall is k modules ahead while the stairwell is n - k behind). So a
place is described by the crop descriptors at azimuth offsets `offsets` from the query's
boresight, each L2-normalized, concatenated and L2-normalized again: the cosine of two place
descriptors is the mean of the per-view cosines. A map crop's place descriptor starts at its own
yaw, so a query matches a map frame seen with any of the survey's yaws ahead (the map's yaw
steps). Offsets (0,) is the paper's single-crop retrieval.

Shared by training and evaluation (model/), the map build (export/) and the edge runtime, so
it is numpy only.
"""
from __future__ import annotations

import numpy as np

# Front and back: the view behind tells repeating corridor modules apart (measured in
# docs/experiments.md, "Retrieval: which views of a panorama?").
DEFAULT_OFFSETS = (0, 180)
SINGLE = (0,)


def check_offsets(values) -> tuple[int, ...]:
    """Offsets in degrees (mod 360); the first must be 0 (the query's own crop), none twice."""
    try:
        offsets = tuple(int(v) % 360 for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"view offsets {values!r}: give whole degrees, e.g. 0,180") from None
    if not offsets or offsets[0] != 0 or len(set(offsets)) != len(offsets):
        raise ValueError(f"view offsets {values!r}: start with 0 (the query crop) and repeat none")
    return offsets


def parse_offsets(text: str) -> tuple[int, ...]:
    """'0,180' -> (0, 180), checked by check_offsets."""
    return check_offsets([v for v in str(text).split(",") if v.strip() != ""])


def partner_rows(frame_key: np.ndarray, yaw: np.ndarray, offsets) -> np.ndarray:
    """[M, V] int64: for every crop row, the row of the same frame's crop at yaw + offset
    (-1 where the frame has no such crop). Column 0 is the row itself."""
    lut = {(k, int(y) % 360): r for r, (k, y) in enumerate(zip(frame_key.tolist(), yaw.tolist()))}
    out = np.full((len(yaw), len(offsets)), -1, np.int64)
    for r, (k, y) in enumerate(zip(frame_key.tolist(), yaw.tolist())):
        for j, off in enumerate(offsets):
            out[r, j] = lut.get((k, (int(y) + int(off)) % 360), -1)
    return out


def place_descriptors(desc: np.ndarray, partners: np.ndarray,
                      available: np.ndarray | None = None) -> np.ndarray:
    """[R, V*D] float32 place descriptors of the rows whose partner rows are `partners` [R, V]
    (rows of `desc` [M, D]). A missing partner (-1), or one whose row is not `available`
    ([M] bool: e.g. a crop that is not in the database of an evaluation protocol), contributes
    zeros, so its view neither helps nor hurts."""
    desc = np.asarray(desc, np.float32)
    unit = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    partners = np.asarray(partners, np.int64)
    ok = partners >= 0
    if available is not None:
        ok &= np.asarray(available, bool)[np.maximum(partners, 0)]
    out = np.where(ok[:, :, None], unit[np.maximum(partners, 0)], 0.0).reshape(len(partners), -1)
    return (out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def query_place(view_desc: np.ndarray) -> np.ndarray:
    """[V*D] place descriptor of one query from its V view descriptors [V, D] (the edge)."""
    return place_descriptors(view_desc, np.arange(len(view_desc))[None, :])[0]

"""Datasets over the XHZ reader for training and evaluation.

`--data DIR` is either a sim output (DIR/survey/<scene>/…, DIR/runs/<run>/<scene>/…) or a plain
XHZ root (DIR/<scene>/labels.csv, e.g. the real XHZ dataset), which is then the survey.

A `CropTable` lists perspective views (frame, yaw) with their metadata as numpy arrays, in a
fixed order: scene, chronological frame index, yaw. Everything downstream (feature caches,
retrieval, tuples) indexes rows of a table.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from proteus_edge.calib.equirect import CropSpec, crop
from proteus_edge.core.errors import UserError
from proteus_edge.core.views import partner_rows
from proteus_edge.core.xhz import YAWS, View, XHZDataset, read_image


def survey_root(data: str | Path) -> Path:
    data = Path(data)
    if (data / "survey").is_dir():
        return data / "survey"
    if data.is_dir() and any((p / "labels.csv").is_file() for p in data.iterdir()):
        return data
    raise UserError(f"{data} is neither a sim output (with survey/) nor an XHZ dataset root "
                    f"(with <scene>/labels.csv)")


def run_roots(data: str | Path) -> dict[str, Path]:
    runs = Path(data) / "runs"
    if not runs.is_dir():
        return {}
    return {p.name: p for p in sorted(runs.iterdir())
            if p.is_dir() and any((s / "labels.csv").is_file() for s in p.iterdir())}


def load_survey(data) -> XHZDataset:
    return XHZDataset.load(survey_root(data))


@dataclass
class CropTable:
    views: list[View]
    xy: np.ndarray          # [M, 2] metres
    deck: np.ndarray        # [M] str
    yaw: np.ndarray         # [M] int degrees
    scene: np.ndarray       # [M] str
    index: np.ndarray       # [M] chronological index of the frame within its scene
    split: np.ndarray       # [M] str
    time_ms: np.ndarray | None = None   # [M] the frame's timestamp

    def __len__(self) -> int:
        return len(self.views)

    def rows(self, mask: np.ndarray) -> np.ndarray:
        return np.flatnonzero(mask)

    def subset(self, mask: np.ndarray) -> "CropTable":
        rows = np.flatnonzero(mask)
        return CropTable([self.views[r] for r in rows], self.xy[rows], self.deck[rows],
                         self.yaw[rows], self.scene[rows], self.index[rows], self.split[rows],
                         None if self.time_ms is None else self.time_ms[rows])

    def frame_ids(self) -> np.ndarray:
        """[M] str: one id per panorama ("scene/index"), shared by its crops."""
        return np.char.add(np.char.add(self.scene.astype(str), "/"), self.index.astype(str))

    def partners(self, offsets) -> np.ndarray:
        """[M, V]: each row's crops of the same frame at yaw + offsets (proteus_edge.core.views)."""
        return partner_rows(self.frame_ids(), self.yaw, offsets)

    def lookup(self) -> dict[tuple[str, int, int], int]:
        """(scene, frame index, yaw) -> row."""
        return {(s, int(i), int(y)): r for r, (s, i, y) in
                enumerate(zip(self.scene, self.index, self.yaw))}


def crop_table(ds: XHZDataset, yaws=YAWS, splits=None) -> CropTable:
    views, idx = [], []
    for scene in ds.scenes.values():
        for i, f in enumerate(scene.frames):
            if splits is not None and f.split not in splits:
                continue
            for yaw in yaws:
                views.append(View(f, int(yaw)))
                idx.append(i)
    if not views:
        raise UserError(f"{ds.root}: no frames to use (splits {splits})")
    return CropTable(
        views=views,
        xy=np.array([[v.frame.x, v.frame.y] for v in views], np.float64),
        deck=np.array([v.frame.deck for v in views]),
        yaw=np.array([v.yaw for v in views], np.int64),
        scene=np.array([v.frame.scene for v in views]),
        index=np.array(idx, np.int64),
        split=np.array([v.frame.split for v in views]),
        time_ms=np.array([v.frame.timestamp_ms for v in views], np.int64),
    )


def load_view(ds: XHZDataset, view: View, size: int, hfov: float = 120.0) -> np.ndarray:
    """RGB uint8 [size, size, 3]: the dataset's crop file, else cut from the panorama with the
    calib/ geometry. Resized with INTER_AREA when the stored crop has another size."""
    path = ds.view_path(view)
    if path.is_file():
        img = read_image(path)
        if img.shape[:2] != (size, size):
            img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    else:
        pano = read_image(ds.pano_path(view.frame))
        img = crop(pano, CropSpec(float(view.yaw), 0.0, hfov, size, size))
    return np.ascontiguousarray(img[:, :, ::-1])


def load_pano(ds: XHZDataset, view: View) -> np.ndarray | None:
    path = ds.pano_path(view.frame)
    return np.ascontiguousarray(read_image(path)[:, :, ::-1]) if path.is_file() else None


def history_rows(table: CropTable) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every row: rows of the same scene and yaw at t-1, t-2, t-3 (-1 where missing)."""
    lut = table.lookup()
    prev = np.full((len(table), 3), -1, np.int64)
    for r, (s, i, y) in enumerate(zip(table.scene, table.index, table.yaw)):
        for k in range(3):
            prev[r, k] = lut.get((s, int(i) - k - 1, int(y)), -1)
    return prev[:, 0], prev[:, 1], prev[:, 2]


def positives_mask(xy_a, deck_a, yaw_a, xy_b, deck_b, yaw_b, radius: float = 0.5,
                   max_yaw_diff: float = 60.0) -> np.ndarray:
    """Training positives: within `radius` metres, same deck, overlapping field of view
    (circular yaw difference <= 60 deg: >= 50 % overlap at 120 deg hfov)."""
    d = np.linalg.norm(xy_a[:, None] - xy_b[None], axis=-1)
    dy = np.abs((yaw_a[:, None] - yaw_b[None] + 180) % 360 - 180)
    return (d <= radius) & (deck_a[:, None] == deck_b[None]) & (dy <= max_yaw_diff)

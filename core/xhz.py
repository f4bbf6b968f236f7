"""The XHZ dataset layout (paper, section "Dataset"): reader, writer, splits and the
query/database protocol. The real XHZ dataset and the synthetic vessel load with this one reader.

    ROOT/<scene>/labels.csv              image, frame, x, y, timestamp_ms [, extra columns]
    ROOT/<scene>/pano/<scene>_<frame>.jpg
    ROOT/<scene>/yaw_0/ … yaw_300/<scene>_<frame>.jpg

Coordinates are metres in the ship frame with the deck Y offsets applied. Splits are
chronological per scene: first 2/3 train, next 1/6 val, last 1/6 test.
"""
from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from proteus_edge.core.ship import XHZ_DECKS, DeckTable
from proteus_edge.core.errors import UserError

YAWS = (0, 60, 120, 180, 240, 300)
SPLITS = ("train", "val", "test")
# Accepted header names for the five required columns (first is what the writer uses).
COLUMNS = {
    "image": ("image", "filename", "file", "name", "image_name"),
    "frame": ("frame", "frame_id", "frame_number", "frame_no"),
    "x": ("x",),
    "y": ("y",),
    "timestamp_ms": ("timestamp_ms", "timestamp", "time_ms", "t_ms"),
}


@dataclass(frozen=True)
class Frame:
    """One labelled panorama frame of a scene."""

    scene: str
    frame: int
    image: str                 # file name, e.g. "008_000123.jpg"
    x: float
    y: float
    timestamp_ms: int
    deck: str
    split: str = ""
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def key(self) -> str:
        return f"{self.scene}_{self.frame}"


@dataclass(frozen=True)
class View:
    """One perspective crop: a frame seen at a field-of-view centre azimuth (yaw, degrees)."""

    frame: Frame
    yaw: int


def frame_filename(scene: str, frame: int) -> str:
    return f"{scene}_{frame:06d}.jpg"


def split_bounds(n: int) -> tuple[int, int]:
    """Indices where val and test start for a scene of n chronologically ordered frames."""
    return (2 * n) // 3, (5 * n) // 6


class Scene:
    def __init__(self, root: Path, scene_id: str, deck: str, frames: list[Frame]):
        self.root = root
        self.scene_id = scene_id
        self.deck = deck
        self.frames = frames

    def pano_path(self, frame: Frame) -> Path:
        return self.root / "pano" / frame.image

    def view_path(self, frame: Frame, yaw: int) -> Path:
        return self.root / f"yaw_{yaw}" / frame.image

    def split(self, name: str) -> list[Frame]:
        return [f for f in self.frames if f.split == name]

    def __repr__(self) -> str:
        return f"Scene({self.scene_id}, deck={self.deck}, frames={len(self.frames)})"


class XHZDataset:
    """A dataset root with one folder per scene. Loads everything or fails with a clear error."""

    def __init__(self, root: Path, scenes: dict[str, Scene], decks: DeckTable):
        self.root = root
        self.scenes = scenes
        self.decks = decks

    # ---------------------------------------------------------------- loading
    @classmethod
    def load(cls, root: str | os.PathLike, decks: DeckTable = XHZ_DECKS,
             scenes: Iterable[str] | None = None, check_images: bool = True) -> "XHZDataset":
        root = Path(root)
        if not root.is_dir():
            raise UserError(f"dataset folder {root} does not exist")
        wanted = list(scenes) if scenes is not None else sorted(
            p.name for p in root.iterdir() if (p / "labels.csv").is_file())
        if not wanted:
            raise UserError(f"{root} holds no scene folder with a labels.csv "
                            f"(expected e.g. {root}/008/labels.csv)")
        loaded = {}
        for scene_id in wanted:
            scene_root = root / scene_id
            if not scene_root.is_dir():
                raise UserError(f"scene folder {scene_root} is missing")
            try:
                deck = decks.for_scene(scene_id).name
            except KeyError as exc:
                raise UserError(f"{scene_root}: {exc.args[0]}") from None
            frames = read_labels(scene_root / "labels.csv", scene_id, deck)
            scene = Scene(scene_root, scene_id, deck, frames)
            if check_images:
                _check_images(scene)
            loaded[scene_id] = scene
        return cls(root, loaded, decks)

    # ---------------------------------------------------------------- access
    def frames(self, split: str | None = None, deck: str | None = None) -> list[Frame]:
        out = []
        for scene in self.scenes.values():
            if deck is not None and scene.deck != deck:
                continue
            out.extend(f for f in scene.frames if split is None or f.split == split)
        return out

    def scene_of(self, frame: Frame) -> Scene:
        return self.scenes[frame.scene]

    def pano_path(self, frame: Frame) -> Path:
        return self.scenes[frame.scene].pano_path(frame)

    def view_path(self, view: View) -> Path:
        return self.scenes[view.frame.scene].view_path(view.frame, view.yaw)

    def query_database(self, split: str) -> tuple[list[View], list[View]]:
        """The paper's protocol. val: queries yaw 0 of val, database the other yaws of val.
        test: queries yaw 0 of test, database the other yaws of test plus all of train and val."""
        if split not in ("val", "test"):
            raise ValueError(f"query/database protocol is defined for val and test, not {split!r}")
        queries = [View(f, 0) for f in self.frames(split)]
        database = [View(f, yaw) for f in self.frames(split) for yaw in YAWS if yaw != 0]
        if split == "test":
            database += [View(f, yaw) for s in ("train", "val") for f in self.frames(s)
                         for yaw in YAWS]
        return queries, database


def _col(header: list[str], name: str, path: Path) -> int:
    lowered = [h.strip().lower() for h in header]
    for alias in COLUMNS[name]:
        if alias in lowered:
            return lowered.index(alias)
    raise UserError(f"{path}:1: header has no {name!r} column "
                    f"(accepted names: {', '.join(COLUMNS[name])}; found: {', '.join(header)})")


# A labels.csv field longer than this is not a label (csv's own limit is 128 KiB).
MAX_FIELD_CHARS = 4096


def _plain_file_name(name: str) -> bool:
    """A bare file name inside the scene folder: no folder part, no '..', nothing absolute."""
    return (name not in (".", "..") and "/" not in name and "\\" not in name
            and "\0" not in name and not name.startswith("~"))


def _decode_lines(path: Path) -> str:
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise UserError(f"{path}:{line}: not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None


def _finite(text: str, what: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {text.strip()!r}")
    return value


def read_labels(path: Path, scene_id: str, deck: str) -> list[Frame]:
    """Parse one labels.csv; every malformed line is an error naming file and line."""
    if not path.is_file():
        raise UserError(f"{path} is missing")
    reader = csv.reader(io.StringIO(_decode_lines(path), newline=""))
    rows = []
    try:
        for row in reader:
            if any(len(c) > MAX_FIELD_CHARS for c in row):
                raise UserError(f"{path}:{reader.line_num}: a field is longer than "
                                f"{MAX_FIELD_CHARS} characters (not a label)")
            rows.append((reader.line_num, row))
    except csv.Error as exc:
        raise UserError(f"{path}:{reader.line_num}: {exc}") from None
    if not rows:
        raise UserError(f"{path}:1: file is empty (expected a header line)")
    header = rows[0][1]
    idx = {name: _col(header, name, path) for name in COLUMNS}
    extra_cols = [i for i in range(len(header)) if i not in idx.values()]
    frames: list[Frame] = []
    seen: dict[int, int] = {}
    for lineno, row in rows[1:]:
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise UserError(f"{path}:{lineno}: expected {len(header)} fields, got {len(row)} "
                            f"(truncated or malformed line)")
        try:
            frame = int(row[idx["frame"]])
            x, y = _finite(row[idx["x"]], "x"), _finite(row[idx["y"]], "y")
            ts = int(_finite(row[idx["timestamp_ms"]], "timestamp_ms"))
        except ValueError as exc:
            raise UserError(f"{path}:{lineno}: {exc}") from None
        if frame in seen:
            raise UserError(f"{path}:{lineno}: duplicated frame id {frame} "
                            f"(first on line {seen[frame]})")
        seen[frame] = lineno
        image = row[idx["image"]].strip()
        if not image:
            raise UserError(f"{path}:{lineno}: empty image name")
        if not _plain_file_name(image):
            raise UserError(f"{path}:{lineno}: image name {image!r} must be a plain file name "
                            f"inside the scene's pano/ or yaw_*/ folders")
        extra = {header[i]: row[i] for i in extra_cols}
        frames.append(Frame(scene_id, frame, image, x, y, ts, deck, "", extra))
    if not frames:
        raise UserError(f"{path}: no labelled frames")
    frames.sort(key=lambda f: (f.timestamp_ms, f.frame))
    val_start, test_start = split_bounds(len(frames))
    return [Frame(f.scene, f.frame, f.image, f.x, f.y, f.timestamp_ms, f.deck,
                  "train" if i < val_start else "val" if i < test_start else "test", f.extra)
            for i, f in enumerate(frames)]


def _check_images(scene: Scene) -> None:
    """Every labelled frame has its panorama or all six crops, and the files are not empty."""
    has_pano = (scene.root / "pano").is_dir()
    has_yaws = all((scene.root / f"yaw_{yaw}").is_dir() for yaw in YAWS)
    if not has_pano and not has_yaws:
        raise UserError(f"{scene.root}: neither pano/ nor yaw_0/ … yaw_300/ folders exist")
    for f in scene.frames:
        paths = ([scene.pano_path(f)] if has_pano else []) + (
            [scene.view_path(f, yaw) for yaw in YAWS] if has_yaws else [])
        for p in paths:
            try:
                size = p.stat().st_size
            except FileNotFoundError:
                raise UserError(f"{p} is missing (labelled in {scene.root / 'labels.csv'})") from None
            if size == 0:
                raise UserError(f"{p} is empty (unreadable image)")


def read_image(path: Path, flags: int | None = None):
    """Decode an image with OpenCV; an unreadable file is a clear error, never a None."""
    import cv2
    import numpy as np

    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR if flags is None else flags) if data.size else None
    if img is None:
        raise UserError(f"{path} cannot be decoded as an image")
    return img


class SceneWriter:
    """Writes one scene folder; labels.csv is written atomically on close()."""

    def __init__(self, root: Path, scene_id: str, extra_columns: Iterable[str] = (),
                 jpeg_quality: int = 92):
        self.root = Path(root) / scene_id
        self.scene_id = scene_id
        self.extra_columns = list(extra_columns)
        self.jpeg_quality = jpeg_quality
        self.rows: list[list[str]] = []
        self._frames: set[int] = set()
        self.root.mkdir(parents=True, exist_ok=True)

    def add(self, frame: int, x: float, y: float, timestamp_ms: int, pano=None,
            views: dict[int, object] | None = None, extra: dict | None = None) -> str:
        import cv2

        if frame in self._frames:
            raise ValueError(f"frame {frame} written twice in scene {self.scene_id}")
        self._frames.add(frame)
        name = frame_filename(self.scene_id, frame)
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        images = ({"pano": pano} if pano is not None else {}) | {
            f"yaw_{yaw}": img for yaw, img in (views or {}).items()}
        for folder, img in images.items():
            (self.root / folder).mkdir(exist_ok=True)
            ok, buf = cv2.imencode(".jpg", img, params)
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for {name}")
            buf.tofile(str(self.root / folder / name))
        extra = extra or {}
        self.rows.append([name, str(frame), f"{x:.4f}", f"{y:.4f}", str(int(timestamp_ms))]
                         + [str(extra.get(c, "")) for c in self.extra_columns])
        return name

    def close(self) -> Path:
        path = self.root / "labels.csv"
        tmp = path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["image", "frame", "x", "y", "timestamp_ms"] + self.extra_columns)
            w.writerows(self.rows)
        os.replace(tmp, path)
        return path

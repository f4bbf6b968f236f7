"""Folder replay: XHZ panoramas (`<scene>/pano/` + `labels.csv`) with their labels as ground truth.

Accepts a dataset root (every scene, in scene order), a sim output folder (its `survey/`), one
scene folder, or its `pano/` folder. A scene without `pano/` but with `yaw_0/` replays the yaw-0
perspective crops (azimuth 0). A folder of images without labels replays in name order at 5 Hz.
Frames are spaced by `timestamp_ms` of labels.csv, scenes one after another.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

import numpy as np

from proteus_edge.core.xhz import XHZDataset
from proteus_edge.edge.sources import Frame, FrameSource, GroundTruth, ImageRefused, decode_image
from proteus_edge.core.errors import UserError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
UNLABELLED_PERIOD_NS = 200_000_000      # 5 Hz for a bare folder of images


def _scene_roots(path: Path) -> tuple[Path, list[str]] | None:
    """(dataset root, scene ids) for the folder kinds that have labels, else None."""
    if (path / "survey").is_dir():
        path = path / "survey"
    if path.name == "pano" and (path.parent / "labels.csv").is_file():
        return path.parent.parent, [path.parent.name]
    if (path / "labels.csv").is_file():
        return path.parent, [path.name]
    scenes = sorted(p.name for p in path.iterdir() if (p / "labels.csv").is_file())
    return (path, scenes) if scenes else None


class FolderSource(FrameSource):
    name = "folder"

    def __init__(self, path: str, **kwargs):
        super().__init__(path, **kwargs)
        self.path = Path(path)
        self.items: list[tuple[int, Path, str, float | None, GroundTruth | None]] = []
        found = _scene_roots(self.path)
        if found is None:
            files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise UserError(f"--source {path}: no labels.csv and no images "
                                f"({', '.join(IMAGE_SUFFIXES)}) in this folder")
            for i, p in enumerate(files):
                kind = "pano"  # a bare folder is taken as panoramas if 2:1, decided at decode
                self.items.append((i * UNLABELLED_PERIOD_NS, p, kind, None, None))
            return

        root, scene_ids = found
        dataset = XHZDataset.load(root, scenes=scene_ids, check_images=False)
        offset_ns = 0
        for scene_id in scene_ids:
            scene = dataset.scenes[scene_id]
            use_pano = (scene.root / "pano").is_dir()
            if not use_pano and not (scene.root / "yaw_0").is_dir():
                raise UserError(f"{scene.root}: neither pano/ nor yaw_0/ to replay")
            first = scene.frames[0].timestamp_ms if scene.frames else 0
            last_t = offset_ns
            for f in scene.frames:
                t = offset_ns + (f.timestamp_ms - first) * 1_000_000
                heading = f.extra.get("heading_deg")
                truth = GroundTruth(f.x, f.y, f.deck,
                                    float(heading) if heading not in (None, "") else None,
                                    f.scene, f.frame)
                image = scene.pano_path(f) if use_pano else scene.view_path(f, 0)
                self.items.append((t, image, "pano" if use_pano else "perspective",
                                   None if use_pano else 0.0, truth))
                last_t = t
            offset_ns = last_t + UNLABELLED_PERIOD_NS   # next scene starts one period later

    def __len__(self) -> int:
        return len(self.items)

    def expected_frames(self) -> int | None:
        return len(self.items)

    def _frames(self) -> Iterator[Frame]:
        for t_ns, path, kind, azimuth, truth in self.items:
            t0 = time.perf_counter()
            try:
                data = np.fromfile(str(path), dtype=np.uint8)
            except OSError as exc:
                self.failed(str(path), f"cannot read ({exc.strerror})")
                continue
            try:
                image, factor = decode_image(data, self.min_pano_width,
                                             panorama=(kind == "pano"))
            except ImageRefused as exc:
                self.failed(str(path), str(exc))
                continue
            if image is None:
                self.failed(str(path), "image cannot be decoded")
                continue
            if truth is None:   # an unlabelled folder: 2:1 images are panoramas
                h, w = image.shape[:2]
                kind = "pano" if abs(w - 2 * h) <= 2 else "perspective"
            yield Frame(t_ns, image, kind, azimuth, truth, source_id=path.name,
                        decode_scale=factor, decode_ms=(time.perf_counter() - t0) * 1e3)


def create(spec: str, speed=1.0, min_pano_width=None, camera_size=None) -> FolderSource:
    # camera_size is not used: a folder's images carry their own size
    return FolderSource(spec, speed=speed, min_pano_width=min_pano_width)

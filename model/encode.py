"""Running stage 1 over many crops, with the frozen part of the backbone cached on disk.

Stage 1 is split at a block boundary: `frozen(x)` (stem + early blocks, never trained) and
`tail(a)` (the last blocks + heads, trained in `tra` mode). Frozen activations of every crop are
computed once (on ONNX Runtime, model/frozen_onnx.py) and cached (float16) under the cache
folder, keyed by the dataset's labels and a digest of the frozen weights and split point, so
fine-tuning epochs, stage-2 features and evaluation run only the cheap tail. `descriptors_features(...)` from the cache equals the full module's forward
on the same images (tested), so results do not depend on whether the cache was used.
"""
from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch import nn

from proteus_edge.calib.equirect import CropSpec
from proteus_edge.model.crops_torch import augment, crop_batch
from proteus_edge.model.data import CropTable, load_pano, load_view
from proteus_edge.model.frozen_onnx import FrozenRunner, frozen_digest
from proteus_edge.model.stage1 import Stage1Model, load_stage1, read_stage1_config
from proteus_edge.core.report import progress

DEFAULT_CACHE = Path(".cache") / "model"


def to_tensor(images: list[np.ndarray]):
    """List of RGB uint8 HxWx3 -> float32 [N,3,H,W] in 0..1."""
    arr = np.stack(images).astype(np.float32) / 255.0
    return torch.from_numpy(arr).permute(0, 3, 1, 2).contiguous()


class SplitStage1:
    """Stage-1 model viewed as frozen part + trainable tail (sharing the model's parameters)."""

    def __init__(self, model: Stage1Model, trainable_blocks: int = 0):
        self.model = model
        self.trainable_blocks = int(trainable_blocks)
        if model.kind == "cnn":
            frozen, tail = model.backbone.split_cnn(trainable_blocks)
        else:   # ViTs: the whole encoder is frozen, only the aggregator trains
            frozen, tail = model.backbone, nn.Identity()
        self.frozen, self.tail = frozen, tail

    def tag(self) -> str:
        return f"{self.model.spec.name}-{self.model.kind}-tb{self.trainable_blocks}"

    @torch.no_grad()
    def frozen_acts(self, images01: torch.Tensor) -> torch.Tensor:
        x = (images01 - self.model.mean) / self.model.std
        self.frozen.eval()
        return self.frozen(x)

    def maps(self, acts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(map entering the head, last map) from frozen activations: the CNN tail is the
        trainable blocks then conv_head and bn2 (Backbone.split_cnn)."""
        acts = acts.float()
        if self.model.kind != "cnn":
            out = self.tail(acts)
            return out, out
        pre = self.tail[:-2](acts)
        return pre, self.tail[-2:](pre)

    def from_acts(self, acts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pre, out = self.maps(acts)
        return self.model.heads(out, pre)

    def trainable_parameters(self):
        return list(self.tail.parameters()) + list(self.model.aggregator.parameters())


def _dataset_key(table: CropTable, ds) -> str:
    h = hashlib.sha1()
    h.update(str(Path(ds.root).resolve()).encode())
    for scene in ds.scenes.values():
        st = (scene.root / "labels.csv").stat()
        h.update(f"{scene.scene_id}:{st.st_size}:{st.st_mtime_ns}".encode())
    h.update(json.dumps([(v.frame.key, v.yaw) for v in table.views]).encode())
    return h.hexdigest()[:16]


def activations_key(split: SplitStage1, ds, table: CropTable, size: int, augmented: bool,
                    seed: int, yaw_jitter: float) -> str:
    """Cache key: which crops (dataset + rows), what the frozen part computes (its weights
    digest, split point, normalization), input size and the augmentation. Not the backend:
    torch and ONNX Runtime give the same float16 activations."""
    return hashlib.sha1(json.dumps([_dataset_key(table, ds), frozen_digest(split), size,
                                    augmented, seed, yaw_jitter]).encode()).hexdigest()[:20]


def cached_activations(split: SplitStage1, ds, table: CropTable, size: int,
                       cache_dir: str | Path | None = DEFAULT_CACHE, augmented: bool = False,
                       seed: int = 0, batch: int = 32, yaw_jitter: float = 10.0,
                       description: str = "", backend: str = "auto", log=print) -> torch.Tensor:
    """Frozen activations (float16) of every row of `table`. `augmented`: the crop is cut from
    the panorama at a jittered yaw (kornia remap, calib/ maps) and photometrically augmented.
    The frozen part runs on ONNX Runtime (model/frozen_onnx.py; `backend="torch"` forces torch)
    while a second thread decodes (and augments) the next batch."""
    path = None
    if cache_dir is not None:
        key = activations_key(split, ds, table, size, augmented, seed, yaw_jitter)
        path = Path(cache_dir) / f"acts-{key}.pt"
        if path.is_file():
            return torch.load(path, map_location="cpu", weights_only=True)
    runner = FrozenRunner(split, size, cache_dir, backend=backend, log=log)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)

    def images(s: int) -> torch.Tensor:   # batches are made in order: same RNG draws as before
        views = table.views[s:s + batch]
        if augmented:
            return augmented_crops(ds, views, size, rng, yaw_jitter)
        return to_tensor([load_view(ds, v, size) for v in views])

    starts = list(range(0, len(table), batch))
    acts = None
    desc = description or ("caching augmented activations" if augmented else "caching activations")
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending = pool.submit(images, starts[0]) if starts else None
        for i, s in enumerate(progress(starts, total=len(starts), description=desc)):
            x = pending.result()
            pending = pool.submit(images, starts[i + 1]) if i + 1 < len(starts) else None
            a = runner(x).half()
            if acts is None:        # one preallocated tensor: no second copy for a final cat
                acts = torch.empty((len(table),) + tuple(a.shape[1:]), dtype=torch.float16)
            acts[s:s + len(a)] = a
    if acts is None:
        raise ValueError("cached_activations: empty table")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(acts, tmp)
        os.replace(tmp, path)
    return acts


def augmented_crops(ds, views, size: int, rng: np.random.Generator, yaw_jitter: float):
    panos = [load_pano(ds, v) for v in views]
    if all(p is not None for p in panos) and len({p.shape for p in panos}) == 1:
        specs = [CropSpec(float(v.yaw + rng.uniform(-yaw_jitter, yaw_jitter)), 0.0, 120.0,
                          size, size) for v in views]
        # 0..255 floats straight from uint8, scaled after the crop (bilinear weights commute
        # with the scale): one pass over the big panorama tensor instead of three.
        pano255 = torch.from_numpy(np.stack(panos)).permute(0, 3, 1, 2).float()
        images = crop_batch(pano255, specs).div_(255.0)
    else:   # crops only (e.g. a dataset without panoramas)
        images = to_tensor([load_view(ds, v, size) for v in views])
    return augment(images)


@torch.no_grad()
def descriptors_features(split: SplitStage1, acts: torch.Tensor, batch: int = 256
                         ) -> tuple[np.ndarray, np.ndarray]:
    split.model.eval()
    d, f = [], []
    for s in range(0, len(acts), batch):
        dd, ff = split.from_acts(acts[s:s + batch])
        d.append(dd.numpy())
        f.append(ff.numpy())
    return np.concatenate(d).astype(np.float32), np.concatenate(f).astype(np.float32)


@torch.no_grad()
def encode_images(model: Stage1Model, ds, table: CropTable, size: int, batch: int = 32,
                  description: str = "stage 1") -> tuple[np.ndarray, np.ndarray]:
    """Full stage-1 forward (no cache) over every row of `table`."""
    model.eval()
    d, f = [], []
    starts = range(0, len(table), batch)
    for s in progress(starts, total=len(starts), description=description):
        dd, ff = model(to_tensor([load_view(ds, v, size) for v in table.views[s:s + batch]]))
        d.append(dd.numpy())
        f.append(ff.numpy())
    return np.concatenate(d), np.concatenate(f)


def survey_features(models_dir, ds, table, cache_dir):
    """Descriptors + features of every survey crop with M's stage 1 (through the cache)."""
    model = load_stage1(models_dir)
    cfg = read_stage1_config(models_dir)
    split = SplitStage1(model, cfg.get("trainable_blocks", 0))
    acts = cached_activations(split, ds, table, model.spec.input_size, cache_dir,
                              description="stage 1: frozen pass")
    return descriptors_features(split, acts)

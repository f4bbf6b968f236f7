"""Exported models run with ONNX Runtime over dataset crops: the same code path for building
the map, calibrating int8 and measuring parity (so the map matches what the edge computes)."""
from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from proteus_edge.export.quantize import session
from proteus_edge.core.report import progress


def rgb01_batch(images: list[np.ndarray]) -> np.ndarray:
    """RGB uint8 HxWx3 crops -> float32 [N,3,H,W] in 0..1 (the stage-1 contract's input)."""
    return np.ascontiguousarray(np.stack(images).transpose(0, 3, 1, 2), dtype=np.float32) / 255.0


class OnnxStage1:
    def __init__(self, path: Path, threads: int = 2):
        self.path = Path(path)
        self.sess = session(path, threads)
        self.input = self.sess.get_inputs()[0].name

    def __call__(self, batch01: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        desc, feat = self.sess.run(["descriptor", "feature"], {self.input: batch01})
        return desc, feat

    def encode_views(self, ds, views, size: int, batch: int = 16, description: str = ""):
        """Descriptors and features of dataset views (crop files, else cut from panoramas)."""
        from proteus_edge.model.data import load_view

        descs, feats = [], []
        starts = range(0, len(views), batch)
        for s in progress(starts, len(starts), description or f"stage 1 ({self.path.name})"):
            imgs = [load_view(ds, v, size) for v in views[s:s + batch]]
            d, f = self(rgb01_batch(imgs))
            descs.append(d), feats.append(f)
        return np.concatenate(descs), np.concatenate(feats)


# the encoding worker's model: one ONNX Runtime session of one thread per process
_WORKER: dict = {}


def _worker_start(path: str, ds, size: int) -> None:
    _WORKER.update(model=OnnxStage1(Path(path), threads=1), ds=ds, size=size)


def _worker_encode(views) -> tuple[np.ndarray, np.ndarray]:
    from proteus_edge.model.data import load_view

    w = _WORKER
    descs, feats = [], []
    for s in range(0, len(views), 16):
        d, f = w["model"](rgb01_batch([load_view(w["ds"], v, w["size"]) for v in views[s:s + 16]]))
        descs.append(d), feats.append(f)
    return np.concatenate(descs), np.concatenate(feats)


def encode_views_parallel(path: Path, ds, views, size: int, workers: int, chunk: int = 256,
                          description: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Descriptors and features of dataset views over `workers` processes, each with its own
    one-thread session, in chunks of `chunk` views (rows in the order of `views`). One worker
    encodes in this process."""
    if workers <= 1 or len(views) <= chunk:
        return OnnxStage1(path, threads=max(1, workers)).encode_views(
            ds, views, size, description=description)
    chunks = [views[s:s + chunk] for s in range(0, len(views), chunk)]
    # spawn: the export holds torch, whose threads a forked child must not inherit
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_start, initargs=(str(path), ds, size)) as pool:
        parts = list(progress(pool.map(_worker_encode, chunks), len(chunks),
                              description or f"stage 1 ({Path(path).name})"))
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


class OnnxStage2Runner:
    """Stage 2 on ONNX Runtime in metres (same interface as model.evaluate.Stage2Runner)."""

    def __init__(self, path: Path, norm, threads: int = 2):
        self.sess = session(path, threads)
        self.norm = norm

    def __call__(self, fq, fr, pr_m, az, batch: int = 512):
        pos, pin, ws = [], [], []
        for s in range(0, len(fq), batch):
            f32 = lambda a: np.ascontiguousarray(np.asarray(a[s:s + batch]), dtype=np.float32)
            p, pi, w = self.sess.run(["position", "p_init", "weights"], {
                "query_feature": f32(fq), "ref_features": f32(fr),
                "ref_positions": f32(self.norm.normalize(pr_m[s:s + batch])),
                "azimuths": f32(az)})
            pos.append(p), pin.append(pi), ws.append(w)
        if not pos:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3))
        return (self.norm.denormalize(np.concatenate(pos)),
                self.norm.denormalize(np.concatenate(pin)), np.concatenate(ws))

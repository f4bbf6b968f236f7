"""The frozen part of stage 1 on ONNX Runtime, for the activation cache (model/encode.py).

On this CPU the frozen pass over a survey dominates stage-1 training when torch runs it
(~78 ms/crop for EfficientNet-Lite0 at 320 px with 2 threads); ONNX Runtime runs the same graph
several times faster (bench/stage1_frozen_pass.py measures both side by side). So the frozen
part, pixel normalization included, is exported once per (frozen weights, split point, input
size) into the cache folder and run with the CPUExecutionProvider on every core. If the export
or the session fails, `FrozenRunner` says so in one log line and runs torch instead.

Both backends give the same activations to float32 rounding (tested against
`SplitStage1.frozen_acts`); the cache stores them as float16 either way, so an activation cache
written by one backend is valid for the other.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from proteus_edge.core.ort_session import session_options

OPSET = 17


class FrozenWithNorm(nn.Module):
    """images01 [N,3,H,W] (raw 0..1 RGB) -> frozen activations, as SplitStage1.frozen_acts."""

    def __init__(self, split):
        super().__init__()
        self.frozen = split.frozen
        self.register_buffer("mean", split.model.mean.clone())
        self.register_buffer("std", split.model.std.clone())

    def forward(self, images01: torch.Tensor) -> torch.Tensor:
        return self.frozen((images01 - self.mean) / self.std)


def frozen_digest(split) -> str:
    """Hash of what the frozen pass computes: its weights and buffers (BN statistics), the
    normalization, the split point. Two models with this digest give the same activations."""
    h = hashlib.sha1(split.tag().encode())
    for t in [*split.frozen.state_dict().values(), split.model.mean, split.model.std]:
        t = t.detach().contiguous().cpu()
        h.update(str((t.dtype, tuple(t.shape))).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def export_frozen(split, size: int, path: Path) -> Path:
    """Export the frozen part (normalization included) with a dynamic batch axis."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = FrozenWithNorm(split).eval()
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the TorchScript exporter is deprecated but exact here
        torch.onnx.export(module, (torch.rand(1, 3, size, size),), str(tmp),
                          input_names=["image"], output_names=["acts"],
                          dynamic_axes={"image": {0: "N"}, "acts": {0: "N"}},
                          opset_version=OPSET, dynamo=False, do_constant_folding=True)
    onnx.checker.check_model(onnx.load(str(tmp)))
    os.replace(tmp, path)          # atomic: a reader never sees half a model
    return path


def ort_session(path: Path, threads: int | None = None):
    return ort.InferenceSession(str(path), session_options(threads or os.cpu_count() or 1),
                                providers=["CPUExecutionProvider"])


class FrozenRunner:
    """Runs the frozen part of `split` on batches of 0..1 images: ONNX Runtime when the export
    works, torch otherwise. `backend` is "onnxruntime" or "torch"."""

    def __init__(self, split, size: int, cache_dir: str | Path | None = None,
                 backend: str = "auto", threads: int | None = None, log=print):
        self.split, self.size = split, int(size)
        self.backend, self.session, self._tmp = "torch", None, None
        if backend not in ("auto", "onnxruntime", "torch"):
            raise ValueError(f"backend {backend!r}")
        if backend == "torch":
            return
        try:
            self.session = ort_session(self._model_path(cache_dir), threads)
            self.backend = "onnxruntime"
        except Exception as exc:  # noqa: BLE001 - any export/runtime failure falls back the same
            if backend == "onnxruntime":
                raise
            log(f"stage 1: frozen part could not run on ONNX Runtime "
                f"({type(exc).__name__}: {exc}); using torch (slower)")

    def _model_path(self, cache_dir) -> Path:
        name = f"frozen-{frozen_digest(self.split)}-{self.size}.onnx"
        if cache_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="proteus-frozen-")
            cache_dir = self._tmp.name
        path = Path(cache_dir) / name
        if not path.is_file():
            export_frozen(self.split, self.size, path)
        return path

    def __call__(self, images01: torch.Tensor) -> torch.Tensor:
        if self.session is not None:
            x = np.ascontiguousarray(images01.numpy(), dtype=np.float32)
            return torch.from_numpy(self.session.run(None, {"image": x})[0])
        return torch_frozen_acts(self.split, images01)


@torch.inference_mode()
def torch_frozen_acts(split, images01: torch.Tensor) -> torch.Tensor:
    """The torch fallback, channels-last (~1.8x faster than contiguous NCHW here); the
    module's weights go back to their usual layout afterwards."""
    split.frozen.eval()
    x = ((images01 - split.model.mean) / split.model.std).contiguous(memory_format=torch.channels_last)
    try:
        return split.frozen.to(memory_format=torch.channels_last)(x).contiguous()
    finally:
        split.frozen.to(memory_format=torch.contiguous_format)

"""Stage 1 and stage 2 to ONNX (opset 17, dynamic batch), checked and shape-inferred.

The stage-2 graph carries the paper's geometry (pair descriptors, centroid, Gram–Schmidt frame
with the collinear fallback) as ordinary ONNX ops, so the edge only feeds tensors in and reads
the normalized position out; the inverse normalization is in the manifest (coord_norm)."""
from __future__ import annotations

import warnings
from pathlib import Path

import onnx
import torch
from onnxruntime.quantization.shape_inference import quant_pre_process

from proteus_edge.core.bundle import STAGE1_INPUT, STAGE1_OUTPUTS, STAGE2_INPUTS, STAGE2_OUTPUTS

OPSET = 17


def _export(module, args, path: Path, inputs, outputs) -> Path:
    inputs, outputs = list(inputs), list(outputs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    axes = {name: {0: "N"} for name in inputs + outputs}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter is deprecated but exact here
        torch.onnx.export(module.eval(), args, str(path), input_names=inputs, output_names=outputs,
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)
    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))
    return path


def export_stage1(model, path: Path, input_size: tuple[int, int]) -> Path:
    h, w = input_size
    return _export(model, (torch.rand(1, 3, h, w),), path, [STAGE1_INPUT], STAGE1_OUTPUTS)


def stage2_example(feature_dim: int, n: int = 2):
    g = torch.Generator().manual_seed(0)
    return (torch.randn(n, feature_dim, generator=g), torch.randn(n, 3, feature_dim, generator=g),
            torch.rand(n, 3, 2, generator=g) * 2 - 1, torch.rand(n, 4, generator=g) * 300)


def export_stage2(model, path: Path, feature_dim: int) -> Path:
    return _export(model, stage2_example(feature_dim), path, STAGE2_INPUTS, STAGE2_OUTPUTS)


def prepare_for_quantization(src: Path, dst: Path) -> Path:
    """ONNX Runtime's pre-processing (symbolic shape inference + graph optimization) so the
    quantizer sees fused Conv/BN nodes with known shapes."""
    quant_pre_process(str(src), str(dst), skip_symbolic_shape=False)
    return Path(dst)

"""Check a user's stage-1 ONNX model against the contract before it goes into a bundle:

    input  image       float32 [N, 3, H, W], RGB 0..1
    output descriptor  float32 [N, D], L2-normalized
    output feature     float32 [N, F]

The names are the contract's in core/bundle.py (check_model_io, the same check the edge runtime
makes on its sessions); the shapes and the values on sample images are checked here. A model
that breaks it is refused with one line saying what is wrong."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from proteus_edge.core.bundle import STAGE1_INPUT, STAGE1_OUTPUTS, check_model_io
from proteus_edge.core.errors import UserError
from proteus_edge.core.ort_session import session_options


def _dims(value_info) -> list:
    return [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
            for d in value_info.type.tensor_type.shape.dim]


def validate_stage1_onnx(path: Path, input_size: tuple[int, int] | None,
                         samples: np.ndarray | None = None) -> dict:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path} does not exist")
    try:
        model = onnx.load(str(path))
        onnx.checker.check_model(model)
    except Exception as exc:  # onnx raises several types for broken files
        raise UserError(f"{path}: not a valid ONNX model ({str(exc).splitlines()[0]})") from None
    check_model_io(model, 1, path)   # the names; the shapes and values are checked below
    graph = model.graph
    image = next(i for i in graph.input if i.name == STAGE1_INPUT)
    dims = _dims(image)
    if len(dims) != 4 or dims[1] != 3:
        raise UserError(f"{path}: input {STAGE1_INPUT!r} has shape {dims}, the contract needs "
                        f"[N,3,H,W]")
    if input_size and all(isinstance(d, int) and d > 0 for d in dims[2:]) \
            and tuple(dims[2:]) != tuple(input_size):
        raise UserError(f"{path}: input {STAGE1_INPUT!r} is {dims[2]}x{dims[3]}, the map crops "
                        f"are {input_size[0]}x{input_size[1]}")
    if image.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
        raise UserError(f"{path}: input {STAGE1_INPUT!r} must be float32")
    outputs = {o.name: _dims(o) for o in graph.output}
    for name in STAGE1_OUTPUTS:
        if len(outputs[name]) != 2:
            raise UserError(f"{path}: output {name!r} has shape {outputs[name]}, needs "
                            f"[N,{name[0].upper()}]")
    info = {"inputs": {STAGE1_INPUT: dims}, "outputs": outputs}
    if samples is not None:
        sess = ort.InferenceSession(str(path), session_options(),
                                    providers=["CPUExecutionProvider"])
        try:
            desc, feat = sess.run(list(STAGE1_OUTPUTS), {STAGE1_INPUT: samples.astype(np.float32)})
        except Exception as exc:
            raise UserError(f"{path}: fails on {samples.shape} sample images "
                            f"({str(exc).splitlines()[0]})") from None
        if desc.shape[0] != len(samples) or feat.shape[0] != len(samples):
            raise UserError(f"{path}: batch of {len(samples)} gave {desc.shape[0]} descriptors "
                            f"(the batch dimension must be dynamic or match)")
        if not (np.isfinite(desc).all() and np.isfinite(feat).all()):
            raise UserError(f"{path}: outputs NaN or inf on sample images")
        norms = np.linalg.norm(desc, axis=1)
        if np.abs(norms - 1).max() > 1e-3:
            raise UserError(f"{path}: descriptors are not L2-normalized (norms "
                            f"{norms.min():.3f}..{norms.max():.3f}); add the normalization to the graph")
        info |= {"descriptor_dim": int(desc.shape[1]), "feature_dim": int(feat.shape[1])}
    return info

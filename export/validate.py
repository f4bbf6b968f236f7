"""Check a user's stage-1 ONNX model against the contract before it goes into a bundle:

    input  image       float32 [N, 3, H, W], RGB 0..1
    output descriptor  float32 [N, D], L2-normalized
    output feature     float32 [N, F]

The names are the contract's in core/bundle.py (check_model_io, the same check the edge runtime
makes on its sessions); the shapes and the values on sample images are checked here. A model
that breaks it is refused with one line saying what is wrong.

Also the int8 acceptance test (paired_r1_test): fp32 and int8 stage 1 on the same test queries,
compared query by query, so a few flipped top-1s on a small vessel are not read as a loss."""
from __future__ import annotations

import math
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


# ------------------------------------------------------------------ int8 vs fp32, paired
R1_ALPHA = 0.05     # one-sided: the chance of refusing an int8 model no worse than fp32


def binom_tail(k: int, m: int, p: float) -> float:
    """P(X >= k) for X ~ Binomial(m, p), summed in log space (no scipy)."""
    if k <= 0:
        return 1.0
    if k > m or p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    lp, lq, lm = math.log(p), math.log1p(-p), math.lgamma(m + 1)
    logs = [lm - math.lgamma(i + 1) - math.lgamma(m - i + 1) + i * lp + (m - i) * lq
            for i in range(k, m + 1)]
    top = max(logs)
    return min(1.0, math.exp(top) * math.fsum(math.exp(v - top) for v in logs))


def _solve_increasing(f, target: float) -> float:
    """The p in [0, 1] where the increasing f(p) crosses target (bisection)."""
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) < target else (lo, mid)
    return (lo + hi) / 2


def paired_r1_test(hit_fp32, hit_int8, alpha: float = R1_ALPHA, tol_points: float = 0.0
                   ) -> dict:
    """Exact McNemar test of "int8 finds the right place less often than fp32" on the same
    queries. b = queries fp32 gets right and int8 wrong, c = the reverse; under "no worse" a
    changed query is b or c with even odds, so p = P(X >= b), X ~ Binomial(b + c, 1/2).
    The interval on the R@1 change (int8 - fp32, points) is the two-sided 1 - 2 alpha
    Clopper-Pearson interval on b / (b + c), taken with b + c fixed; it lies wholly below 0
    exactly when p < alpha. The verdict is "refuse" only when the loss is beyond noise
    (p < alpha) and over `tol_points`, the loss accepted even when real."""
    a32, a8 = (np.asarray(h, bool).ravel() for h in (hit_fp32, hit_int8))
    if a32.shape != a8.shape:
        raise ValueError(f"paired test needs the same queries ({a32.size} vs {a8.size})")
    n = int(a32.size)
    b, c = int((a32 & ~a8).sum()), int((~a32 & a8).sum())
    m = b + c
    p_value = sum(math.comb(m, i) for i in range(b, m + 1)) / 2 ** m   # exact, any m
    pi_lo = 0.0 if b == 0 else _solve_increasing(lambda p: binom_tail(b, m, p), alpha)
    pi_hi = 1.0 if b == m else _solve_increasing(lambda p: binom_tail(b + 1, m, p),
                                                 1.0 - alpha)
    scale = 100.0 * m / n if n else 0.0
    change = 100.0 * (c - b) / n if n else 0.0
    refuse = p_value < alpha and -change > tol_points
    return {"test": "exact McNemar, one-sided", "n": n, "b_fp32_only": b, "c_int8_only": c,
            "r1_fp32": 100.0 * a32.mean() if n else None,
            "r1_int8": 100.0 * a8.mean() if n else None,
            "r1_change": change, "alpha": alpha, "p_value": p_value,
            "interval_level": 1.0 - 2 * alpha,
            "r1_change_interval": [scale * (1 - 2 * pi_hi) + 0.0,    # + 0.0: no -0.0
                                   scale * (1 - 2 * pi_lo) + 0.0],
            "tolerance_points": tol_points, "verdict": "refuse" if refuse else "accept"}

"""Stage 2: the relative displacement estimation network (paper, "Second Stage"), exactly as its
equations define it, written so the whole geometry exports to ONNX (no data-dependent Python
control flow: the collinear fallback and the degenerate guards are torch.where).

Forward (the stage2.onnx contract):
    query_feature  [N, F]      stage-1 feature of the query
    ref_features   [N, 3, F]   r1 = retrieved reference, r2, r3 = the two previous frames
    ref_positions  [N, 3, 2]   normalized coordinates ([-1, 1], calib.ship.CoordNorm)
    azimuths       [N, 4]      degrees: y_q, y_r1, y_r2, y_r3
 -> position [N, 2] normalized,  p_init [N, 2],  weights [N, 3] (w_sim)

Pipeline (paper's equation in brackets):
    f = phi([CLS; mean patch]) for query and refs (phi: Linear F -> d, d = 768)   [feature_enhance]
    F_hat = LN(F_ref + MHSA(F_ref))                     inter-reference self-attention
    f_qref = MHA(q = f_q, k = v = F_hat)                query -> reference cross-attention
    f_att = MLP([mean(F_hat); f_qref]) -> d
    w_sim = softmax(tau * cos(f_q, f_ri)), tau = 10;  p_init = sum_i w_i p_ri     [sim_weights]
    g_ij = [dx, dy, d, theta] for (1,2), (1,3), (2,3); psi_pair -> 384 each; psi_geo -> 768
    c = mean p_ri; v1 = p_r2 - p_r1; v2 = p_r3 - p_r1; u2 = v2 - (v2.v1 / v1.v1) v1;
        u2 = (-v1y, v1x) when |u2| < eps;  T = [v1/|v1|, u2/|u2|]
    f_yaw = psi_yaw([y_q, y_r1, y_r2, y_r3]) -> 128
    delta_local = psi_reg([f_att; f_geo; p_init; f_yaw]) -> 2;   p_hat = c + T delta_local
Ablations (paper, "Variant Definitions"):
    geo: no psi_pair/psi_geo, f_geo dropped from psi_reg's input
    loc: no local frame: p_hat = p_init + delta_global
    azi: no psi_yaw, f_yaw dropped
Guards beyond the paper's text (needed for finite outputs): non-finite features are zeroed;
v1 ~ 0 (r1 and r2 at the same place) falls back to e_x = (1, 0); theta is 0 for a zero-length
pair; distances use a clamped sqrt so gradients stay finite.
Azimuths enter psi_yaw divided by 180 (a fixed rescale of psi_yaw's first layer, equivalent to
feeding degrees, but better conditioned for AdamW). `yaw_encoding="sincos"` (beyond the paper)
feeds [sin y; cos y] of the four azimuths instead, so 359 and 1 degrees are neighbours, as the
headings are; the graph input stays degrees.
Lengths in metres (`unit_m`, metres per normalized unit, = coord_norm scale / 2): the pair
descriptors' dx, dy, d enter psi_pair multiplied by unit_m, and psi_reg's delta_local is divided
by it, so both sides stay in the paper's normalized space. Again a fixed rescale of a first and a
last layer (the same function family), but on a 160 m vessel a 0.25 m step is 0.003 normalized
units, which psi_pair's default-initialized first layer barely sees. unit_m = 1 is the plain
network (models trained before it existed load so).

`geo_frame="local"` (beyond the paper; train_stage2's default): the positions enter psi_pair and
psi_reg as coordinates in the local frame (c, T) that delta_local is read in, (p - c) T and
(p_init - c) T, instead of ship coordinates. In the paper's form the network must rotate the
history's step from ship axes into T, a product of its inputs that an MLP learns poorly, so it
shrinks delta_local toward the centroid, which lies behind the walker. In the local frame the
estimate moves with the references under any rigid motion (tested), and "one more step" is a
linear map. w/o Loc has no local frame and keeps ship coordinates. Models from before it load
as "world".

Models folder: M/stage2.pt (state dict) + M/stage2.json (dims, tau, ablation, unit_m, coord_norm).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from proteus_edge.core.errors import UserError
from proteus_edge.core.views import SINGLE

ABLATIONS = ("geo", "loc", "azi")
YAW_ENCODINGS = ("degrees", "sincos")
GEO_FRAMES = ("world", "local")
PAIRS = ((0, 1), (0, 2), (1, 2))
EPS = 1e-6


def mlp(*dims: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class Attention(nn.Module):
    """Plain multi-head attention (own module so the ONNX graph is simple MatMul/Softmax)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        assert dim % heads == 0
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        n, lq, d = q.shape
        lk = kv.shape[1]
        h = self.heads
        qh = self.q(q).reshape(n, lq, h, d // h).transpose(1, 2)
        kh = self.k(kv).reshape(n, lk, h, d // h).transpose(1, 2)
        vh = self.v(kv).reshape(n, lk, h, d // h).transpose(1, 2)
        att = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(d // h), dim=-1)
        return self.o((att @ vh).transpose(1, 2).reshape(n, lq, d))


def safe_norm(v: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(torch.clamp((v * v).sum(-1), min=EPS * EPS))


def pair_descriptors(p: torch.Tensor) -> torch.Tensor:
    """g_ij = [dx, dy, d, theta] for the pairs (1,2), (1,3), (2,3): [N, 3, 4]."""
    out = []
    for i, j in PAIRS:
        delta = p[:, j] - p[:, i]
        dist = safe_norm(delta)
        zero = dist <= EPS
        dx_safe = torch.where(zero, torch.ones_like(delta[:, 0]), delta[:, 0])
        theta = torch.where(zero, torch.zeros_like(dist), torch.atan2(delta[:, 1], dx_safe))
        out.append(torch.stack([delta[:, 0], delta[:, 1], dist, theta], dim=-1))
    return torch.stack(out, dim=1)


def local_frame(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centroid c [N,2] and T = [e_x e_y] [N,2,2] (columns), Gram-Schmidt + collinear fallback."""
    c = p.mean(dim=1)
    v1 = p[:, 1] - p[:, 0]
    v2 = p[:, 2] - p[:, 0]
    n1 = safe_norm(v1)
    ex_default = torch.zeros_like(v1) + torch.tensor([1.0, 0.0], dtype=p.dtype)
    v1 = torch.where((n1 > EPS).unsqueeze(-1), v1, ex_default)   # r1 == r2: global x axis
    n1 = safe_norm(v1)
    u2 = v2 - ((v2 * v1).sum(-1) / (n1 * n1)).unsqueeze(-1) * v1
    perp = torch.stack([-v1[:, 1], v1[:, 0]], dim=-1)
    u2 = torch.where((safe_norm(u2) > EPS).unsqueeze(-1), u2, perp)   # collinear fallback
    ex = v1 / n1.unsqueeze(-1)
    ey = u2 / safe_norm(u2).unsqueeze(-1)
    return c, torch.stack([ex, ey], dim=-1)


class Stage2Model(nn.Module):
    def __init__(self, feature_dim: int, dim: int = 768, heads: int = 8, tau: float = 10.0,
                 ablate: str | None = None, pair_dim: int = 384, yaw_dim: int = 128,
                 unit_m: float = 1.0, yaw_encoding: str = "degrees", geo_frame: str = "world"):
        super().__init__()
        if ablate not in (None, *ABLATIONS):
            raise UserError(f"unknown ablation {ablate!r}; choose one of {', '.join(ABLATIONS)}")
        if yaw_encoding not in YAW_ENCODINGS:
            raise UserError(f"unknown yaw encoding {yaw_encoding!r}; choose one of "
                            f"{', '.join(YAW_ENCODINGS)}")
        if geo_frame not in GEO_FRAMES:
            raise UserError(f"unknown geometry frame {geo_frame!r}; choose one of "
                            f"{', '.join(GEO_FRAMES)}")
        self.feature_dim, self.dim, self.heads, self.tau = feature_dim, dim, heads, float(tau)
        self.ablate = ablate
        self.pair_dim, self.yaw_dim = pair_dim, yaw_dim
        self.unit_m = float(unit_m)
        self.yaw_encoding = yaw_encoding
        self.geo_frame = geo_frame
        self.phi = nn.Linear(feature_dim, dim)
        self.self_att = Attention(dim, heads)
        self.self_norm = nn.LayerNorm(dim)
        self.cross_att = Attention(dim, heads)
        self.att_mlp = mlp(2 * dim, dim, dim)
        reg_in = dim + 2
        if ablate != "geo":
            self.psi_pair = mlp(4, pair_dim, pair_dim)
            self.psi_geo = mlp(3 * pair_dim, dim, dim)
            reg_in += dim
        if ablate != "azi":
            self.psi_yaw = mlp(8 if yaw_encoding == "sincos" else 4, yaw_dim, yaw_dim)
            reg_in += yaw_dim
        self.psi_reg = mlp(reg_in, 512, 256, 2)

    def forward(self, query_feature, ref_features, ref_positions, azimuths):
        fq_raw = torch.where(torch.isfinite(query_feature), query_feature,
                             torch.zeros_like(query_feature))
        fr_raw = torch.where(torch.isfinite(ref_features), ref_features,
                             torch.zeros_like(ref_features))
        fq = self.phi(fq_raw)                                     # [N, d]
        fr = self.phi(fr_raw)                                     # [N, 3, d]
        fr_hat = self.self_norm(fr + self.self_att(fr, fr))
        f_qref = self.cross_att(fq.unsqueeze(1), fr_hat).squeeze(1)
        f_att = self.att_mlp(torch.cat([fr_hat.mean(dim=1), f_qref], dim=-1))

        cos = (fr * fq.unsqueeze(1)).sum(-1) / (safe_norm(fr) * safe_norm(fq).unsqueeze(1))
        w = torch.softmax(self.tau * cos, dim=-1)                  # [N, 3]
        p = ref_positions
        p_init = (w.unsqueeze(-1) * p).sum(dim=1)

        # w/o Loc has no local frame: it neither builds one nor reads its inputs in one
        c, T = local_frame(p) if self.ablate != "loc" else (None, None)
        p_geo, p_init_in = p, p_init
        if self.geo_frame == "local" and T is not None:
            # the positions as coordinates in the local frame that delta_local is read in, so
            # "one more step along the walk" is a linear map from input to output, the same
            # anywhere on the ship and in any heading
            p_geo = (p - c.unsqueeze(1)) @ T
            p_init_in = (((p_init - c).unsqueeze(1) @ T).squeeze(1)) * self.unit_m
        parts = [f_att]
        if self.ablate != "geo":
            # the pairs of the positions in metres: dx, dy, d scale, theta does not
            g = self.psi_pair(pair_descriptors(p_geo * self.unit_m))   # [N, 3, 384]
            parts.append(self.psi_geo(g.flatten(1)))
        parts.append(p_init_in)
        if self.ablate != "azi":
            parts.append(self.psi_yaw(self.encode_yaw(azimuths)))
        delta = self.psi_reg(torch.cat(parts, dim=-1)) / self.unit_m   # metres -> normalized
        if self.ablate == "azi":   # keep `azimuths` a graph input so every variant has one contract
            delta = delta + 0.0 * azimuths[:, :2]
        if self.ablate == "loc":
            position = p_init + delta
        else:
            position = c + (T @ delta.unsqueeze(-1)).squeeze(-1)
        return position, p_init, w

    def encode_yaw(self, azimuths: torch.Tensor) -> torch.Tensor:
        if self.yaw_encoding == "sincos":
            rad = azimuths * (math.pi / 180.0)
            return torch.cat([torch.sin(rad), torch.cos(rad)], dim=-1)
        return azimuths / 180.0

    def config(self) -> dict:
        return {"feature_dim": self.feature_dim, "dim": self.dim, "heads": self.heads,
                "tau": self.tau, "ablate": self.ablate, "pair_dim": self.pair_dim,
                "yaw_dim": self.yaw_dim, "unit_m": self.unit_m,
                "yaw_encoding": self.yaw_encoding, "geo_frame": self.geo_frame,
                "inputs": {"query_feature": ["N", self.feature_dim],
                           "ref_features": ["N", 3, self.feature_dim],
                           "ref_positions": ["N", 3, 2], "azimuths": ["N", 4]},
                "outputs": {"position": ["N", 2], "p_init": ["N", 2], "weights": ["N", 3]},
                "azimuth_units": "degrees", "positions": "normalized (coord_norm)"}


def stage2_loss(pred: torch.Tensor, gt: torch.Tensor, ref_positions: torch.Tensor,
                lambda_abs: float = 1.0, lambda_geo: float = 0.2, lambda_cons: float = 0.3,
                rho: float = 0.1) -> tuple[torch.Tensor, dict]:
    """L = l_abs * L_abs + l_geo * L_geo_cons (paper, "Loss Function"), normalized coords."""
    l_abs = safe_norm(pred - gt).mean()
    c = ref_positions.mean(dim=1)
    to_refs = safe_norm(pred.unsqueeze(1) - ref_positions).amin(dim=1)
    l_geo = (safe_norm(pred - c) + lambda_cons * F.relu(to_refs - rho)).mean()
    total = lambda_abs * l_abs + lambda_geo * l_geo
    return total, {"abs": float(l_abs.detach()), "geo_cons": float(l_geo.detach())}


def save_stage2(model: Stage2Model, out_dir: str | Path, coord_norm: dict, extra: dict | None = None):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / "stage2.pt")
    cfg = model.config() | {"coord_norm": coord_norm} | (extra or {})
    (out / "stage2.json").write_text(json.dumps(cfg, indent=2) + "\n")


def read_stage2_config(models_dir: str | Path) -> dict:
    path = Path(models_dir) / "stage2.json"
    if not path.is_file():
        raise UserError(f"{path} is missing: train stage 2 first (proteus-edge train --stage 2)")
    return json.loads(path.read_text())


def view_offsets(cfg: dict) -> tuple[int, ...]:
    """The retrieval views (proteus_edge.core.views) a stage-2 config was trained with; a models
    folder from before they existed retrieved with the single crop."""
    return tuple(int(v) for v in cfg.get("view_offsets", SINGLE))


def load_stage2(models_dir: str | Path) -> Stage2Model:
    cfg = read_stage2_config(models_dir)
    weights = Path(models_dir) / "stage2.pt"
    if not weights.is_file():
        raise UserError(f"{weights} is missing")
    model = Stage2Model(int(cfg["feature_dim"]), int(cfg["dim"]), int(cfg["heads"]),
                        float(cfg["tau"]), cfg.get("ablate"), int(cfg.get("pair_dim", 384)),
                        int(cfg.get("yaw_dim", 128)), float(cfg.get("unit_m", 1.0)),
                        cfg.get("yaw_encoding", "degrees"), cfg.get("geo_frame", "world"))
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    return model.eval()

"""Aggregation of a backbone's local features into one global descriptor (paper, "Aggregation
Layer"): GeM pooling (default) and NetVLAD, each followed by a linear projection to D (512, the
paper's common dimension) and L2 normalization.

Inputs are local features as [N, C, L] (L = h*w for CNN maps, the patch tokens for ViTs).
Everything here is plain tensor algebra that exports to ONNX opset 17.
"""
from __future__ import annotations

import torch
from torch import nn

from proteus_edge.core.errors import UserError

AGGREGATORS = ("gem", "netvlad")


def l2n(x: torch.Tensor, dim: int = -1, eps: float = 1e-12) -> torch.Tensor:
    # Written out (not F.normalize) so the exported graph is the same simple ops everywhere.
    return x / torch.sqrt(torch.clamp((x * x).sum(dim=dim, keepdim=True), min=eps * eps))


class GeM(nn.Module):
    """Generalized mean pooling over L with a learnable exponent p (init 3)."""

    def __init__(self, channels: int, dim: int = 512, p: float = 3.0, eps: float = 1e-6):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps
        self.proj = nn.Linear(channels, dim)
        self.out_dim = dim

    def pool(self, x: torch.Tensor) -> torch.Tensor:
        p = torch.clamp(self.p, min=1.0)
        return torch.clamp(x, min=self.eps).pow(p).mean(dim=-1).pow(1.0 / p)

    def pre(self, x: torch.Tensor) -> torch.Tensor:
        """The vector the projection acts on ([N, C])."""
        return self.pool(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return l2n(self.proj(self.pre(x)))


class NetVLAD(nn.Module):
    """NetVLAD (Arandjelovic et al.) on channel-reduced features: 1x1 reduction to `reduced`
    channels, K soft-assigned clusters, intra-normalized residuals, projection to D."""

    def __init__(self, channels: int, dim: int = 512, clusters: int = 32, reduced: int = 128):
        super().__init__()
        self.reduce = nn.Linear(channels, reduced)
        self.assign = nn.Linear(reduced, clusters)
        self.centroids = nn.Parameter(torch.randn(clusters, reduced) * 0.1)
        self.proj = nn.Linear(clusters * reduced, dim)
        self.out_dim = dim

    def pre(self, x: torch.Tensor) -> torch.Tensor:
        x = l2n(self.reduce(x.transpose(1, 2)))                 # [N, L, R]
        a = torch.softmax(self.assign(x), dim=-1)               # [N, L, K]
        # sum_l a_lk (x_l - c_k) = a^T x - (sum_l a_lk) c_k
        vlad = a.transpose(1, 2) @ x - a.sum(dim=1).unsqueeze(-1) * self.centroids
        vlad = l2n(vlad, dim=-1).flatten(1)                     # intra-normalization
        return l2n(vlad)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return l2n(self.proj(self.pre(x)))

    @torch.no_grad()
    def init_from_features(self, feats: torch.Tensor, iters: int = 10) -> None:
        """k-means on sampled local features for the centroids (standard NetVLAD init)."""
        x = l2n(self.reduce(feats))                               # [M, R]
        k = self.centroids.shape[0]
        g = torch.Generator().manual_seed(0)
        c = x[torch.randperm(len(x), generator=g)[:k]].clone()
        for _ in range(iters):
            lab = (x @ c.T).argmax(1)
            for j in range(k):
                sel = x[lab == j]
                if len(sel):
                    c[j] = l2n(sel.mean(0))
        self.centroids.copy_(c)
        self.assign.weight.copy_(2.0 * 10.0 * c)
        self.assign.bias.copy_(-10.0 * (c * c).sum(1))


@torch.no_grad()
def init_linear_pca(layer: nn.Linear, x: torch.Tensor) -> None:
    """Set `layer` to the PCA projection of samples x [M, in] (centred, top components;
    rows beyond the data's rank stay orthogonal random). Unsupervised: used for `pre`."""
    x = x.double()
    mean = x.mean(0)
    _, _, vh = torch.linalg.svd(x - mean, full_matrices=False)
    out = layer.out_features
    w = torch.nn.init.orthogonal_(torch.empty(out, x.shape[1], dtype=torch.float64)) * 1e-3
    k = min(out, vh.shape[0])
    w[:k] = vh[:k]
    layer.weight.copy_(w.float())
    layer.bias.copy_((-w @ mean).float())


def make_aggregator(name: str, channels: int, dim: int = 512) -> nn.Module:
    if name == "gem":
        return GeM(channels, dim)
    if name == "netvlad":
        return NetVLAD(channels, dim)
    raise UserError(f"unknown aggregator {name!r}; choose one of {', '.join(AGGREGATORS)}")

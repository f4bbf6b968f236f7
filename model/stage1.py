"""Stage 1: the VPR network (paper, "First Stage: Image Retrieval Model").

Contract of the module (and of stage1.onnx exported from it):
    image       float32 [N, 3, H, W], RGB, raw 0..1 (normalization is INSIDE the module)
    -> descriptor float32 [N, D]  L2-normalized global descriptor (D = 512), for retrieval
    -> feature    float32 [N, F]  the stage-2 visual feature, from the SAME backbone pass:
                  CNN: [max-pooled; mean-pooled] of the last feature map   (F = 2C)
                  ViT: [CLS token; mean of patch tokens]                    (F = 2C)
The stage-2 projection phi of the paper is trainable and lives in stage 2, not here.

Models folder files (written by `proteus-edge train`, read by `load_stage1`):
    M/stage1.pt    state dict of Stage1Model
    M/stage1.json  {"backbone", "timm_name", "timm_kwargs", "kind", "aggregator",
                    "descriptor_dim", "feature_dim", "input_size": [H, W],
                    "channel_order": "RGB", "input_range": [0, 1], "mean", "std",
                    "normalization": "inside", "mode": "pre"|"tra", "weights_source"}
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from proteus_edge.errors import UserError
from proteus_edge.model.aggregation import make_aggregator
from proteus_edge.model.backbones import Backbone, resolve_spec

DESCRIPTOR_DIM = 512


class Stage1Model(nn.Module):
    def __init__(self, backbone: str = "efficientnet_lite0", aggregator: str = "gem",
                 dim: int = DESCRIPTOR_DIM, weights: str | Path | None = None,
                 pretrained: bool = True, input_size: int | None = None,
                 timm_kwargs: dict | None = None, kind: str | None = None):
        super().__init__()
        spec = resolve_spec(backbone, input_size, timm_kwargs, kind)
        self.backbone = Backbone(spec, weights=weights, pretrained=pretrained)
        self.kind = self.backbone.kind
        self.spec = spec
        channels = self.backbone.num_features
        self.aggregator_name = aggregator
        self.aggregator = make_aggregator(aggregator, channels, dim)
        self.descriptor_dim = dim
        self.feature_dim = 2 * channels
        self.register_buffer("mean", torch.tensor(spec.mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(spec.std, dtype=torch.float32).view(1, 3, 1, 1))
        self.mode = "pre"

    # ---- heads on the backbone output (shared by forward and the cached fine-tuning) ---
    def heads(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.kind == "vit":
            prefix = self.backbone.num_prefix_tokens
            cls, patches = out[:, 0], out[:, prefix:]
            local = patches.transpose(1, 2)                         # [N, C, P]
            feature = torch.cat([cls, patches.mean(dim=1)], dim=1)
        else:
            local = out.flatten(2)                                  # [N, C, h*w]
            feature = torch.cat([local.amax(dim=2), local.mean(dim=2)], dim=1)
        return self.aggregator(local), feature

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (image - self.mean) / self.std
        return self.heads(self.backbone(x))

    def config(self) -> dict:
        size = self.spec.input_size
        return {
            "backbone": self.spec.name, "timm_name": self.spec.timm_name,
            "timm_kwargs": self.spec.timm_kwargs, "kind": self.kind,
            "aggregator": self.aggregator_name, "descriptor_dim": self.descriptor_dim,
            "feature_dim": self.feature_dim, "input_size": [size, size],
            "channel_order": "RGB", "input_range": [0.0, 1.0],
            "mean": list(self.spec.mean), "std": list(self.spec.std),
            "normalization": "inside", "mode": self.mode,
            "weights_source": self.backbone.weights_source,
            "inputs": {"image": ["N", 3, size, size]},
            "outputs": {"descriptor": ["N", self.descriptor_dim],
                        "feature": ["N", self.feature_dim]},
        }


def save_stage1(model: Stage1Model, out_dir: str | Path) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), out / "stage1.pt")
    (out / "stage1.json").write_text(json.dumps(model.config(), indent=2) + "\n")


def read_stage1_config(models_dir: str | Path) -> dict:
    path = Path(models_dir) / "stage1.json"
    if not path.is_file():
        raise UserError(f"{path} is missing: train the models first (proteus-edge train --out "
                        f"{models_dir})")
    return json.loads(path.read_text())


def load_stage1(models_dir: str | Path) -> Stage1Model:
    """Rebuild the stage-1 module from M/stage1.json and load M/stage1.pt (eval mode)."""
    cfg = read_stage1_config(models_dir)
    weights = Path(models_dir) / "stage1.pt"
    if not weights.is_file():
        raise UserError(f"{weights} is missing")
    spec_name = cfg["backbone"] if cfg["backbone"] != cfg["timm_name"] else cfg["timm_name"]
    model = Stage1Model(spec_name, cfg["aggregator"], int(cfg["descriptor_dim"]),
                        pretrained=False, input_size=int(cfg["input_size"][0]),
                        timm_kwargs=cfg.get("timm_kwargs") or {}, kind=cfg.get("kind"))
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    model.mode = cfg.get("mode", "pre")
    model.backbone.weights_source = cfg.get("weights_source", "")
    return model.eval()

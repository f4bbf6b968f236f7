"""Stage 1: the VPR network (paper, "First Stage: Image Retrieval Model").

Contract of the module (and of stage1.onnx exported from it):
    image       float32 [N, 3, H, W], RGB, raw 0..1 (normalization is INSIDE the module)
    -> descriptor float32 [N, D]  L2-normalized global descriptor (D = 512), for retrieval
    -> feature    float32 [N, F]  the stage-2 visual feature, from the SAME backbone pass:
                  CNN: [max-pooled; mean-pooled] of the last feature map   (2C values)
                  ViT: [CLS token; mean of patch tokens]                    (2C values)
                  then, with spatial_grid G > 0, the G x G mean pools of the map that enters
                  the head (CNN: the last block's output, before conv_head; ViT: the patch
                  tokens) times grid_scale                                  (G*G*C' values)
The stage-2 projection phi of the paper is trainable and lives in stage 2, not here.

Why the grid (a deviation from the paper's feature, on by default in training, 0 = the paper's):
global pooling throws away where things are in the crop, which is what stage 2 has to see to
regress a displacement of tenths of a metre from a reference. grid_scale (fitted once after
training, stored in the state dict) makes the grid's mean norm equal to the pooled part's, so
neither half swamps the other in phi.

Models folder files (written by `proteus-edge train`, read by `load_stage1`):
    M/stage1.pt    state dict of Stage1Model
    M/stage1.json  {"backbone", "timm_name", "timm_kwargs", "kind", "aggregator",
                    "descriptor_dim", "feature_dim", "input_size": [H, W],
                    "channel_order": "RGB", "input_range": [0, 1], "mean", "std",
                    "normalization": "inside", "mode": "pre"|"tra", "weights_source",
                    "spatial_grid", "grid_scale"}   (no spatial_grid: 0, folders from before it)
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from proteus_edge.core.errors import UserError
from proteus_edge.model.aggregation import make_aggregator
from proteus_edge.model.backbones import Backbone, resolve_spec

DESCRIPTOR_DIM = 512


def grid_pool(x: torch.Tensor, grid: int) -> torch.Tensor:
    """[N, C, h, w] -> [N, grid*grid*C]: mean over each cell of a grid x grid split, cells as
    adaptive_avg_pool2d cuts them. Written as static slices so the ONNX graph is plain
    Slice/ReduceMean for any h, w (the ONNX export of adaptive pooling needs h, w divisible).
    The map's size is fixed by the model's input size, so the cell bounds are plain ints
    (constants in the graph, no shape arithmetic in the quantized tail)."""
    h, w = (int(v) for v in x.shape[-2:])
    cells = []
    for i in range(grid):
        r0, r1 = (i * h) // grid, ((i + 1) * h + grid - 1) // grid
        for j in range(grid):
            c0, c1 = (j * w) // grid, ((j + 1) * w + grid - 1) // grid
            cells.append(x[:, :, r0:r1, c0:c1].mean(dim=(2, 3)))
    return torch.stack(cells, dim=2).flatten(1)          # channel-major, as adaptive pooling


class Stage1Model(nn.Module):
    def __init__(self, backbone: str = "efficientnet_lite0", aggregator: str = "gem",
                 dim: int = DESCRIPTOR_DIM, weights: str | Path | None = None,
                 pretrained: bool = True, input_size: int | None = None,
                 timm_kwargs: dict | None = None, kind: str | None = None,
                 spatial_grid: int = 0):
        super().__init__()
        spec = resolve_spec(backbone, input_size, timm_kwargs, kind)
        self.backbone = Backbone(spec, weights=weights, pretrained=pretrained)
        self.kind = self.backbone.kind
        self.spec = spec
        channels = self.backbone.num_features
        self.aggregator_name = aggregator
        self.aggregator = make_aggregator(aggregator, channels, dim)
        self.descriptor_dim = dim
        if int(spatial_grid) < 0:
            raise UserError(f"spatial grid {spatial_grid}: give 0 (off) or a grid size >= 1")
        self.spatial_grid = int(spatial_grid)
        grid_channels = self.backbone.pre_head_features if self.spatial_grid else 0
        self.feature_dim = 2 * channels + self.spatial_grid ** 2 * grid_channels
        self.register_buffer("grid_scale", torch.ones(()))
        self.register_buffer("mean", torch.tensor(spec.mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(spec.std, dtype=torch.float32).view(1, 3, 1, 1))
        self.mode = "pre"

    # ---- heads on the backbone output (shared by forward and the cached fine-tuning) ---
    def heads(self, out: torch.Tensor, pre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`out`: the backbone's last map (or tokens); `pre`: the map entering its head (the
        spatial grid's source; Backbone.maps and SplitStage1.maps give both)."""
        if self.kind == "vit":
            prefix = self.backbone.num_prefix_tokens
            cls, patches = out[:, 0], out[:, prefix:]
            local = patches.transpose(1, 2)                         # [N, C, P]
            feature = torch.cat([cls, patches.mean(dim=1)], dim=1)
        else:
            local = out.flatten(2)                                  # [N, C, h*w]
            feature = torch.cat([local.amax(dim=2), local.mean(dim=2)], dim=1)
        if self.spatial_grid:
            feature = torch.cat([feature, self.grid_scale * self.grid(pre)], dim=1)
        return self.aggregator(local), feature

    def grid(self, pre: torch.Tensor) -> torch.Tensor:
        if self.kind == "vit":        # patch tokens back on their grid: [N, C, gh, gw]
            gh, gw = self.backbone.patch_grid
            pre = pre[:, self.backbone.num_prefix_tokens:].transpose(1, 2)
            pre = pre.reshape(pre.shape[0], pre.shape[1], gh, gw)
        return grid_pool(pre, self.spatial_grid)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (image - self.mean) / self.std
        pre, out = self.backbone.maps(x)
        return self.heads(out, pre)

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
            "spatial_grid": self.spatial_grid, "grid_scale": float(self.grid_scale),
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
                        timm_kwargs=cfg.get("timm_kwargs") or {}, kind=cfg.get("kind"),
                        spatial_grid=int(cfg.get("spatial_grid", 0)))
    state = torch.load(weights, map_location="cpu", weights_only=True)
    state.setdefault("grid_scale", torch.ones(()))      # folders from before the spatial grid
    model.load_state_dict(state)
    model.mode = cfg.get("mode", "pre")
    model.backbone.weights_source = cfg.get("weights_source", "")
    return model.eval()

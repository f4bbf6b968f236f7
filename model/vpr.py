"""A models folder's stage 1 (torch) for `proteus-edge eval --protocol vpr` (core/vpr.py scores it).

`output="gem"` describes with the aggregator's input instead of the `descriptor` output: GeM's
C-d pooled vector before the 512-d projection (1280-d for EfficientNet-Lite0), for benchmarks
that set the projection apart from the backbone."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from proteus_edge.core.errors import UserError
from proteus_edge.core.vpr import Describer
from proteus_edge.model.aggregation import l2n
from proteus_edge.model.stage1 import load_stage1

OUTPUTS = ("descriptor", "gem")


def models_describer(models_dir, output: str = "descriptor", name: str | None = None
                     ) -> Describer:
    if output not in OUTPUTS:
        raise UserError(f"output {output!r}: choose one of {', '.join(OUTPUTS)}")
    model = load_stage1(models_dir)
    if output == "gem" and (model.aggregator_name, model.kind) != ("gem", "cnn"):
        raise UserError(f"{models_dir}: the GeM vector needs a CNN stage 1 with GeM (this one: "
                        f"{model.kind}, {model.aggregator_name})")
    h, w = (int(v) for v in model.config()["input_size"])

    @torch.no_grad()
    def describe(batch: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(batch)
        if output == "descriptor":
            return model(x)[0].numpy()
        _, out = model.backbone.maps((x - model.mean) / model.std)
        return l2n(model.aggregator.pre(out.flatten(2))).numpy()

    return Describer(name or str(Path(models_dir)), "models", (h, w), describe,
                     output="descriptor" if output == "descriptor" else "GeM vector")

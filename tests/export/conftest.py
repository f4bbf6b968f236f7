"""Fixtures for the export tests: the model tests' tiny synthetic XHZ dataset and a models
folder built directly (untrained weights, fixed seeds: export needs a contract-true models
folder, not a good one) so the full export runs in seconds."""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PROTEUS_NO_PROGRESS", "1")
REPO = Path(__file__).resolve().parents[2]


def _model_fixtures():
    spec = importlib.util.spec_from_file_location("model_test_fixtures",
                                                  REPO / "tests" / "model" / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def tiny_xhz(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_xhz")
    _model_fixtures().make_tiny_xhz(root, frames=24, run_frames=6)
    return root


@pytest.fixture(scope="session")
def tiny_models(tiny_xhz, tmp_path_factory):
    import torch

    from proteus_edge.core.ship import CoordNorm
    from proteus_edge.model.data import load_survey
    from proteus_edge.model.stage1 import Stage1Model, save_stage1
    from proteus_edge.model.stage2 import Stage2Model, save_stage2

    out = tmp_path_factory.mktemp("tiny_models")
    torch.manual_seed(0)
    s1 = Stage1Model("efficientnet_lite0", "gem", 64, pretrained=False, input_size=64,
                     spatial_grid=2).eval()       # the feature as `proteus-edge train` makes it
    s1.grid_scale.fill_(4.0)
    save_stage1(s1, out)
    s2 = Stage2Model(s1.feature_dim, dim=32, heads=2, pair_dim=16, yaw_dim=16).eval()
    ds = load_survey(tiny_xhz)
    norm = CoordNorm.fit(np.array([[f.x, f.y] for f in ds.frames()]))
    save_stage2(s2, out, norm.to_dict())
    return out

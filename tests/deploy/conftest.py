import json
import os
from pathlib import Path

import numpy as np
import pytest

from proteus_edge.core.bundle import (STAGE1_INPUT, STAGE1_OUTPUTS, STAGE2_INPUTS, STAGE2_OUTPUTS,
                                      write_manifest)

# the contract's names (the deploy tests check files, not models)
CONTRACT = {"stage1": {"inputs": {STAGE1_INPUT: []}, "outputs": {n: [] for n in STAGE1_OUTPUTS}},
            "stage2": {"inputs": {n: [] for n in STAGE2_INPUTS},
                       "outputs": {n: [] for n in STAGE2_OUTPUTS}}}


def make_bundle(path: Path, tag: str, payload_mb: float = 0.0) -> Path:
    """A bundle with the required files; the deploy tests check files, not models."""
    path.mkdir(parents=True)
    (path / "stage1.onnx").write_bytes(b"stage1-" + tag.encode())
    (path / "stage2.onnx").write_bytes(b"stage2-" + tag.encode())
    np.savez(path / "map.npz", positions=np.zeros((4, 2), np.float32))
    (path / "calib.yaml").write_text("model: pinhole\n")
    if payload_mb:
        (path / "payload.bin").write_bytes(os.urandom(int(payload_mb * 2**20)))
    write_manifest(path, {"contract": CONTRACT,
                          "crop": {"hfov_deg": 120, "width": 32, "height": 32},
                          "coord_norm": {"min": [0, 0], "scale": 1}, "decks": [], "tag": tag})
    return path


@pytest.fixture
def bundles(tmp_path):
    return lambda tag, **kw: make_bundle(tmp_path / f"bundle-{tag}", tag, **kw)


def _release_tag(root: Path) -> str:
    manifest = root / "opt/proteus-edge/current/manifest.json"
    return json.loads(manifest.read_text())["tag"]


@pytest.fixture
def release_tag():
    """The tag of the bundle that <root>/opt/proteus-edge/current points at."""
    return _release_tag

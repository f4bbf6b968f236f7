"""`proteus-edge eval --protocol vpr` on a models folder (torch): the ImageNet stage 1 finds each
image again among distinct ones, and misses when the queries are shifted a frame, through its
512-d descriptor and through GeM's own vector."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from proteus_edge.cli import main
from proteus_edge.core.vpr import Benchmark
from proteus_edge.model.stage1 import Stage1Model, save_stage1
from proteus_edge.model.vpr import models_describer

N = 8


def write_places(folder, order, noisy=False):
    folder.mkdir()
    for n, i in enumerate(order):
        small = np.random.default_rng(i).integers(0, 255, (6, 6, 3), dtype=np.uint8)
        img = cv2.resize(small, (160, 90), interpolation=cv2.INTER_NEAREST).astype(np.int16)
        if noisy:
            img += np.random.default_rng(100 + n).integers(-6, 7, img.shape, dtype=np.int16)
        cv2.imwrite(str(folder / f"{n:03d}.jpg"), np.clip(img, 0, 255).astype(np.uint8))
    return folder


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    out = tmp_path_factory.mktemp("models")
    save_stage1(Stage1Model("efficientnet_lite0", input_size=64).eval(), out)
    return out


def test_a_models_folder_is_scored_through_its_descriptor_and_its_gem_vector(
        tmp_path, models, capsys):
    db = write_places(tmp_path / "db", range(N))
    same = write_places(tmp_path / "same", range(N))
    shifted = write_places(tmp_path / "shifted", [(i + 1) % N for i in range(N)], noisy=True)
    out = tmp_path / "r.json"
    assert main(["eval", "--protocol", "vpr", "--models", str(models), "--db", str(db),
                 "--queries", str(same), "--tolerance", "0", "--json", str(out)]) == 0
    capsys.readouterr()
    row = json.loads(out.read_text())["rows"][0]
    assert (row["kind"], row["descriptor_dim"], row["input_size"], row["r1"]) == \
        ("models", 512, [64, 64], 100.0)

    gem = models_describer(models, output="gem")
    assert gem.output == "GeM vector"
    moved = Benchmark.read(db, shifted, tolerance=0)
    r = moved.score(gem)
    assert (r["descriptor_dim"], r["r1"]) == (1280, 0.0)
    assert Benchmark.read(db, same, tolerance=0).score(gem)["r1"] == 100.0

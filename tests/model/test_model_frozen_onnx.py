"""The frozen part of stage 1 on ONNX Runtime (model/frozen_onnx.py) gives the activations and
descriptors of the torch path; the activation cache key follows what the frozen part computes."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from proteus_edge.model.data import crop_table, load_survey, load_view
from proteus_edge.model.encode import (SplitStage1, activations_key, cached_activations,
                                       descriptors_features, to_tensor)
from proteus_edge.model.frozen_onnx import FrozenRunner, frozen_digest, torch_frozen_acts
from proteus_edge.model.stage1 import Stage1Model

SIZE = 64   # the tiny fixture's crop size


@pytest.fixture(scope="module")
def survey(tiny_xhz):
    ds = load_survey(tiny_xhz)
    table = crop_table(ds)
    return ds, table


@pytest.fixture(scope="module")
def split():
    model = Stage1Model("efficientnet_lite0", input_size=SIZE).eval()
    return SplitStage1(model, trainable_blocks=1)


def _cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


def test_onnxruntime_frozen_pass_matches_torch(tmp_path, survey, split):
    ds, table = survey
    x = to_tensor([load_view(ds, v, SIZE) for v in table.views[:6]])
    runner = FrozenRunner(split, SIZE, tmp_path)
    assert runner.backend == "onnxruntime"
    assert len(list(tmp_path.glob("frozen-*.onnx"))) == 1
    ours, ref = runner(x), split.frozen_acts(x)
    assert ours.shape == ref.shape and ours.dtype == torch.float32
    assert float((ours - ref).abs().max()) <= 1e-3 * float(ref.abs().max())
    # the channels-last torch fallback is the same computation and leaves the weights as they were
    layout = [p.is_contiguous() for p in split.frozen.parameters()]
    assert torch.allclose(torch_frozen_acts(split, x), ref, atol=1e-4, rtol=1e-4)
    assert [p.is_contiguous() for p in split.frozen.parameters()] == layout
    # through float16 and the trainable tail: the descriptors agree
    d_ort, f_ort = descriptors_features(split, ours.half())
    d_ref, f_ref = descriptors_features(split, ref.half())
    assert _cos(d_ort, d_ref).min() >= 0.9999 and _cos(f_ort, f_ref).min() >= 0.9999


def test_cached_activations_onnxruntime_equals_torch_and_is_reused(tmp_path, survey, split):
    ds, table = survey
    rows = table.views[:40]
    from proteus_edge.model.data import CropTable
    sub = CropTable(rows, table.xy[:40], table.deck[:40], table.yaw[:40], table.scene[:40],
                    table.index[:40], table.split[:40])
    a_ort = cached_activations(split, ds, sub, SIZE, tmp_path / "c", batch=16)
    a_torch = cached_activations(split, ds, sub, SIZE, None, batch=16, backend="torch")
    assert a_ort.dtype == torch.float16 and a_ort.shape == a_torch.shape
    d1, _ = descriptors_features(split, a_ort)
    d2, _ = descriptors_features(split, a_torch)
    assert _cos(d1, d2).min() >= 0.9999
    # the file is found again (a torch run would reuse it: the key names no backend)
    files = list((tmp_path / "c").glob("acts-*.pt"))
    assert len(files) == 1
    again = cached_activations(split, ds, sub, SIZE, tmp_path / "c", backend="torch")
    assert torch.equal(again, a_ort)
    # augmented batches: same seed, same crops on either backend (RNG draws in batch order)
    g1 = cached_activations(split, ds, sub, SIZE, None, augmented=True, seed=3, batch=16)
    g2 = cached_activations(split, ds, sub, SIZE, None, augmented=True, seed=3, batch=16,
                            backend="torch")
    assert _cos(descriptors_features(split, g1)[0], descriptors_features(split, g2)[0]).min() >= 0.9999
    assert not torch.equal(g1, a_ort)


def test_cache_key_follows_the_frozen_weights_not_their_path(survey, split):
    ds, table = survey
    other = Stage1Model("efficientnet_lite0", input_size=SIZE).eval()
    other.backbone.weights_source = "/elsewhere/same-weights.pth"
    same = SplitStage1(other, trainable_blocks=1)
    assert frozen_digest(same) == frozen_digest(split)
    key = activations_key(split, ds, table, SIZE, False, 0, 10.0)
    assert activations_key(same, ds, table, SIZE, False, 0, 10.0) == key
    # a fine-tuned tail does not change the frozen part's key ...
    with torch.no_grad():
        next(same.tail.parameters()).add_(1.0)
    assert activations_key(same, ds, table, SIZE, False, 0, 10.0) == key
    # ... but frozen weights, the split point and the input size do
    with torch.no_grad():
        next(same.frozen.parameters()).add_(1e-3)
    assert activations_key(same, ds, table, SIZE, False, 0, 10.0) != key
    deeper = SplitStage1(Stage1Model("efficientnet_lite0", input_size=SIZE).eval(), 2)
    assert activations_key(deeper, ds, table, SIZE, False, 0, 10.0) != key
    assert activations_key(split, ds, table, 96, False, 0, 10.0) != key


def test_export_failure_falls_back_to_torch_with_a_log_line(tmp_path, survey, split):
    ds, table = survey
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder should be")
    lines = []
    runner = FrozenRunner(split, SIZE, blocker, log=lines.append)
    assert runner.backend == "torch" and len(lines) == 1 and "torch" in lines[0]
    x = to_tensor([load_view(ds, v, SIZE) for v in table.views[:2]])
    assert torch.allclose(runner(x), split.frozen_acts(x), atol=1e-4, rtol=1e-4)
    with pytest.raises(Exception):
        FrozenRunner(split, SIZE, blocker, backend="onnxruntime")

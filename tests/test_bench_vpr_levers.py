"""bench/vpr_levers.py: the descriptor levers' arithmetic (whitening, GeM exponents, regional
pooling, concatenation) and the pretrained-head stage 1 that an export of the lever would ship."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "bench" / "vpr_levers.py"
spec = importlib.util.spec_from_file_location("bench_vpr_levers", BENCH)
levers = importlib.util.module_from_spec(spec)
spec.loader.exec_module(levers)


def test_whitening_decorrelates_the_fit_set_and_gives_unit_vectors():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 16)) @ rng.normal(size=(16, 16))     # correlated dimensions
    w = levers.Whitening(x, 8)
    y = (levers.unit(x).astype(np.float64) - w.mean) @ w.p          # before the final norm
    assert np.allclose(np.cov(y.T), np.eye(8), atol=1e-6)
    out = w(x)
    assert out.shape == (400, 8) and np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    # shrinkage damps the small components' gain against the leading one's
    gain = lambda wh: np.linalg.norm(wh.p, axis=0)
    ws = levers.Whitening(x, 8, shrink=1.0)
    assert gain(ws)[-1] / gain(ws)[0] < gain(w)[-1] / gain(w)[0]


def test_gem_exponents_and_regions():
    x = torch.rand(3, 5, 6, 6)
    flat = x.flatten(2).numpy()
    assert np.allclose(levers.gem(x, np.inf), levers.unit(flat.max(2)), atol=1e-6)
    assert np.allclose(levers.gem(x, 1.0), levers.unit(flat.mean(2)), atol=1e-6)
    assert np.allclose(levers.regional_gem(x, 3.0, levels=(1,)), levers.gem(x, 3.0), atol=1e-6)
    # 2x2 cells of a map whose quadrants differ: the regional vector is not the global one
    x2 = torch.zeros(1, 2, 4, 4) + 1e-3
    x2[0, 0, :2, :2], x2[0, 1, 2:, 2:] = 1.0, 1.0
    x2[0, 1, :2, :2] = 0.5
    assert not np.allclose(levers.regional_gem(x2, levels=(1, 2)), levers.gem(x2, 3.0))


def test_concat_weights_the_second_part():
    a, b = np.eye(2, 3, dtype=np.float32) * 5, np.ones((2, 4), np.float32)
    c = levers.concat(a, b, 0.5)
    assert c.shape == (2, 7) and np.allclose(np.linalg.norm(c, axis=1), 1.0)
    assert np.isclose(np.linalg.norm(c[0, 3:]) / np.linalg.norm(c[0, :3]), 0.5)


@pytest.mark.parametrize("p", [3.0, np.inf])
def test_pretrained_head_module_describes_with_the_other_head(p):
    from proteus_edge.model.stage1 import Stage1Model

    torch.manual_seed(0)
    tra = Stage1Model("efficientnet_lite0", input_size=64, pretrained=False).eval()
    pre = Stage1Model("efficientnet_lite0", input_size=64, pretrained=False).eval()
    pre.backbone.net.conv_head.load_state_dict(tra.backbone.net.conv_head.state_dict())
    pre.backbone.net.bn2.load_state_dict(tra.backbone.net.bn2.state_dict())
    module = levers.pretrained_head_module(tra, pre, p, None)
    x = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        d, f = module(x)
        _, f_tra = tra(x)
        _, out = tra.backbone.maps((x - tra.mean) / tra.std)
    assert torch.equal(f, f_tra)                  # stage 2's feature is the fine-tuned model's
    assert np.allclose(d.numpy(), levers.gem(out, p), atol=1e-5)

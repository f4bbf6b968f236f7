"""Stage 2: the paper's equations, degenerate inputs, ablations, loss, ONNX parity."""
from __future__ import annotations

import math

import numpy as np
import onnxruntime as ort
import pytest
import torch

from proteus_edge.export.onnx_export import export_stage2
from proteus_edge.model.stage2 import (Stage2Model, load_stage2, local_frame, pair_descriptors,
                                       save_stage2, stage2_loss)

F = 32
NAMES_IN = ["query_feature", "ref_features", "ref_positions", "azimuths"]


def inputs(n=4, seed=0, positions=None):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, 2, generator=g) * 2 - 1 if positions is None else positions
    return (torch.randn(n, F, generator=g), torch.randn(n, 3, F, generator=g), p,
            torch.rand(n, 4, generator=g) * 300)


def small(ablate=None, yaw_encoding="degrees", geo_frame="world"):
    torch.manual_seed(0)
    return Stage2Model(F, dim=48, heads=4, ablate=ablate, yaw_encoding=yaw_encoding,
                       geo_frame=geo_frame).eval()


def test_pair_descriptors_and_local_frame_follow_the_equations():
    p = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [1.0, 2.0]]])
    g = pair_descriptors(p)[0]
    assert torch.allclose(g[0], torch.tensor([3.0, 0.0, 3.0, 0.0]))                # (1,2)
    assert torch.allclose(g[1], torch.tensor([1.0, 2.0, math.sqrt(5), math.atan2(2, 1)]))
    assert torch.allclose(g[2], torch.tensor([-2.0, 2.0, math.sqrt(8), math.atan2(2, -2)]))
    c, T = local_frame(p)
    assert torch.allclose(c, torch.tensor([[4 / 3, 2 / 3]]))
    assert torch.allclose(T[0], torch.tensor([[1.0, 0.0], [0.0, 1.0]]), atol=1e-6)   # e_x, e_y columns
    # v2 on the other side of v1: Gram-Schmidt gives e_y = -perp (a reflection), as the paper
    _, T2 = local_frame(torch.tensor([[[0.0, 0.0], [3.0, 0.0], [1.0, -2.0]]]))
    assert torch.allclose(T2[0], torch.tensor([[1.0, 0.0], [0.0, -1.0]]), atol=1e-6)


def test_collinear_and_identical_references_give_an_orthonormal_frame():
    collinear = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]])
    _, T = local_frame(collinear)
    s = 1 / math.sqrt(2)
    assert torch.allclose(T[0], torch.tensor([[s, -s], [s, s]]), atol=1e-6)  # u2 = (-v1y, v1x)
    for p in (torch.zeros(1, 3, 2), torch.tensor([[[0.5, 0.5], [0.5, 0.5], [0.9, 0.1]]])):
        _, T = local_frame(p)
        assert torch.isfinite(T).all()
        assert torch.allclose(T[0].T @ T[0], torch.eye(2), atol=1e-5)


def test_pinit_is_the_similarity_weighted_centroid_and_zero_delta_gives_centroid():
    m = small()
    fq, fr, p, az = inputs()
    with torch.no_grad():
        last = m.psi_reg[-1]
        last.weight.zero_(), last.bias.zero_()         # delta_local = 0
        pos, p_init, w = m(fq, fr, p, az)
        a, b = m.phi(fq), m.phi(fr)
        cos = torch.nn.functional.cosine_similarity(b, a.unsqueeze(1), dim=-1)
    assert torch.allclose(w, torch.softmax(10.0 * cos, -1), atol=1e-5)
    assert torch.allclose(p_init, (w.unsqueeze(-1) * p).sum(1), atol=1e-6)
    assert torch.allclose(pos, p.mean(1), atol=1e-6)                      # p_hat = c + T*0
    # the local frame rotates with the references: rotating the inputs rotates the output
    m2 = small()
    R = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    with torch.no_grad():
        m2.psi_reg[-1].bias.copy_(torch.tensor([0.3, -0.2]))
        m2.psi_reg[-1].weight.zero_()
        out = m2(fq, fr, p, az)[0]
        out_rot = m2(fq, fr, p @ R.T, az)[0]
    c, T = local_frame(p)
    expect = c + (T @ torch.tensor([0.3, -0.2]))
    assert torch.allclose(out, expect, atol=1e-5)
    assert torch.allclose(out_rot, expect @ R.T, atol=1e-5)


def test_ablation_variants():
    fq, fr, p, az = inputs()
    full, geo, loc, azi = small(), small("geo"), small("loc"), small("azi")
    assert not hasattr(geo, "psi_pair") and not hasattr(geo, "psi_geo") and hasattr(geo, "psi_yaw")
    assert not hasattr(azi, "psi_yaw") and hasattr(azi, "psi_geo")
    with torch.no_grad():
        az2 = az + 60
        assert not torch.allclose(full(fq, fr, p, az)[0], full(fq, fr, p, az2)[0])
        assert torch.allclose(azi(fq, fr, p, az)[0], azi(fq, fr, p, az2)[0])
        loc.psi_reg[-1].weight.zero_(), loc.psi_reg[-1].bias.zero_()
        pos, p_init, _ = loc(fq, fr, p, az)
    assert torch.allclose(pos, p_init)                      # w/o Loc: p_hat = p_init + delta


def test_degenerate_inputs_give_finite_sensible_outputs():
    m = small()
    fq, fr, p, az = inputs(3)
    same = torch.full((3, 3, 2), 0.25)
    nan_fq = fq.clone()
    nan_fq[0, :5] = float("nan")
    nan_fr = fr.clone()
    nan_fr[1, 2] = float("inf")
    other_deck = p.clone()
    other_deck[:, 0, 1] += 1.5                             # r1 retrieved on another deck
    with torch.no_grad():
        for args in [(fq, fr, same, az), (nan_fq, nan_fr, p, az), (fq, fr, other_deck, az)]:
            pos, p_init, w = m(*args)
            assert torch.isfinite(pos).all() and torch.isfinite(p_init).all()
            assert torch.allclose(w.sum(-1), torch.ones(3), atol=1e-5)
        pos, _, _ = m(fq, fr, same, az)
    assert (pos - 0.25).abs().max() < 2.0                   # near the (single) reference point
    # gradients through the guards stay finite (training on a robot standing still)
    m.train()
    same_g = same.clone().requires_grad_(True)
    pos, _, _ = m(fq, fr, same_g, az)
    loss, _ = stage2_loss(pos, torch.zeros(3, 2), same_g)
    loss.backward()
    assert torch.isfinite(same_g.grad).all()
    assert all(torch.isfinite(q.grad).all() for q in m.parameters() if q.grad is not None)


def test_loss_matches_the_paper():
    pred = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    gt = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    refs = torch.tensor([[[0.0, 0.5], [0.0, 0.5], [0.0, 0.5]], [[1.0, 0.0], [1.0, 0.0], [1.0, 0.3]]])
    total, parts = stage2_loss(pred, gt, refs)
    l_abs = (1.0 + 0.0) / 2
    c2 = torch.tensor([1.0, 0.1])
    l_geo = ((0.5 + 0.3 * (0.5 - 0.1)) + (float(torch.norm(pred[1] - c2)) + 0.0)) / 2
    assert parts["abs"] == pytest.approx(l_abs, abs=1e-5)
    assert parts["geo_cons"] == pytest.approx(l_geo, abs=1e-5)
    assert float(total) == pytest.approx(1.0 * l_abs + 0.2 * l_geo, abs=1e-5)


@pytest.mark.parametrize("ablate,yaw_encoding,geo_frame",
                         [(None, "degrees", "world"), ("geo", "degrees", "world"),
                          ("loc", "degrees", "world"), ("azi", "degrees", "world"),
                          (None, "sincos", "world"), (None, "degrees", "local")])
def test_stage2_onnx_matches_torch_including_degenerate_geometry(tmp_path, ablate, yaw_encoding,
                                                                 geo_frame):
    m = small(ablate, yaw_encoding, geo_frame)
    path = tmp_path / "s2.onnx"
    export_stage2(m, path, F)                             # as export writes it
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    fq, fr, p, az = inputs(6, seed=3)
    p[1] = torch.tensor([[0.1, 0.1], [0.3, 0.3], [0.5, 0.5]])       # collinear
    p[2] = 0.4                                                      # identical
    p[3, 1] = p[3, 0]                                               # v1 = 0
    fq[4, 0] = float("nan")
    with torch.no_grad():
        ref = m(fq, fr, p, az)
    got = sess.run(None, {k: v.numpy() for k, v in zip(NAMES_IN, (fq, fr, p, az))})
    for a, b in zip(got, ref):
        assert np.isfinite(a).all()
        assert np.abs(a - b.numpy()).max() < 1e-4


def test_sincos_azimuths_are_periodic_and_degrees_are_not():
    """A heading of 359 degrees is 2 degrees from 1 degree: with "sincos" a turn by 360 changes
    nothing, and 359 and 1 are closer than 1 and 5; raw degrees see 359 and 1 as far apart."""
    fq, fr, p, az = inputs()
    sincos, degrees = small(yaw_encoding="sincos"), small()
    az_359, az_1, az_5 = (torch.full_like(az, deg) for deg in (359.0, 1.0, 5.0))
    with torch.no_grad():
        for m, periodic in ((sincos, True), (degrees, False)):
            out = lambda a: m(fq, fr, p, a)[0]
            assert torch.allclose(out(az), out(az + 360.0), atol=1e-5) == periodic
            near = (out(az_359) - out(az_1)).abs().max()
            assert (near < (out(az_1) - out(az_5)).abs().max()) == periodic
    assert torch.allclose(sincos.encode_yaw(az_359), sincos.encode_yaw(torch.full_like(az, -1.0)),
                          atol=1e-6)


def test_unknown_yaw_encoding_is_refused():
    from proteus_edge.core.errors import UserError
    with pytest.raises(UserError, match="yaw encoding"):
        Stage2Model(F, dim=48, heads=4, yaw_encoding="radians")


def test_local_geometry_frame_moves_with_the_references_and_world_does_not():
    """With geo_frame "local" the network sees the positions only in the references' own frame:
    turning, mirroring and shifting them (a rigid motion of the whole scene) moves the estimate
    the same way. The paper's world coordinates see a different input and give a different
    displacement."""
    fq, fr, p, az = inputs(6, seed=7)
    a = 0.7
    rot = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    mirror = torch.tensor([[1.0, 0.0], [0.0, -1.0]])
    shift = torch.tensor([0.3, -0.2])
    with torch.no_grad():
        for m, equivariant in ((small(geo_frame="local"), True), (small(), False)):
            for motion in (rot, mirror @ rot):
                moved = m(fq, fr, p @ motion.T + shift, az)[0]
                expected = m(fq, fr, p, az)[0] @ motion.T + shift
                assert torch.allclose(moved, expected, atol=1e-5) == equivariant


def test_local_geometry_frame_keeps_the_loc_ablation_global_and_is_saved(tmp_path):
    """w/o Loc has no local frame, so it keeps the paper's inputs; a saved model keeps its frame;
    an unknown frame is refused."""
    from proteus_edge.core.errors import UserError
    args = inputs()
    with torch.no_grad():
        assert torch.equal(small("loc", geo_frame="local")(*args)[0], small("loc")(*args)[0])
    m = small(geo_frame="local")
    save_stage2(m, tmp_path, {"min": [0.0, -80.0], "scale": 160.0})
    back = load_stage2(tmp_path)
    assert back.geo_frame == "local"
    with torch.no_grad():
        assert torch.allclose(m(*args)[0], back(*args)[0])
    with pytest.raises(UserError, match="geometry frame"):
        Stage2Model(F, dim=48, heads=4, geo_frame="ship")


def test_save_load_roundtrip(tmp_path):
    m = small("azi")
    save_stage2(m, tmp_path, {"min": [0.0, -80.0], "scale": 160.0})
    back = load_stage2(tmp_path)
    args = inputs()
    with torch.no_grad():
        assert torch.allclose(m(*args)[0], back(*args)[0])
    import json
    cfg = json.loads((tmp_path / "stage2.json").read_text())
    assert cfg["tau"] == 10.0 and cfg["ablate"] == "azi" and cfg["coord_norm"]["scale"] == 160.0
    assert cfg["yaw_encoding"] == "degrees"


def test_save_load_keeps_the_yaw_encoding(tmp_path):
    m = small(yaw_encoding="sincos")
    save_stage2(m, tmp_path, {"min": [0.0, -80.0], "scale": 160.0})
    back = load_stage2(tmp_path)
    assert back.yaw_encoding == "sincos"
    args = inputs()
    with torch.no_grad():
        assert torch.allclose(m(*args)[0], back(*args)[0])


def test_metre_lengths_are_a_fixed_rescale_of_the_papers_network(tmp_path):
    """unit_m (metres per normalized unit) only rescales psi_pair's length inputs and psi_reg's
    output: the same function as the paper's network with those weights scaled."""
    u = 80.0
    torch.manual_seed(0)
    metric = Stage2Model(F, dim=48, heads=4, unit_m=u).eval()
    plain = Stage2Model(F, dim=48, heads=4).eval()
    plain.load_state_dict(metric.state_dict())
    args = inputs(6, seed=5)
    with torch.no_grad():
        unscaled = plain(*args)[0]
        plain.psi_pair[0].weight[:, :3] *= u          # dx, dy, d enter in metres
        plain.psi_reg[-1].weight /= u                 # delta leaves in metres
        plain.psi_reg[-1].bias /= u
        a, b = metric(*args)[0], plain(*args)[0]
    assert torch.allclose(a, b, atol=1e-5)
    assert not torch.allclose(a, unscaled, atol=1e-3)   # the rescale does change the function
    save_stage2(metric, tmp_path, {"min": [0.0, -80.0], "scale": 2 * u})
    back = load_stage2(tmp_path)
    assert back.unit_m == u
    with torch.no_grad():
        assert torch.allclose(back(*args)[0], a)

"""Stage 1: backbone registry, Lite0 weights, aggregators, one-pass descriptor + feature (with
and without the spatial grid), ONNX parity, the cached-activation path and the kornia crops."""
from __future__ import annotations

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import timm
import torch

from proteus_edge.calib.equirect import CropSpec, crop
from proteus_edge.core.errors import UserError
from proteus_edge.export.onnx_export import export_stage1
from proteus_edge.model.backbones import load_lite0_state, lite0_weights_path
from proteus_edge.model.crops_torch import augment, crop_batch
from proteus_edge.model.encode import SplitStage1
from proteus_edge.model.stage1 import Stage1Model, grid_pool, load_stage1, save_stage1


@pytest.fixture(scope="module")
def lite0():
    return Stage1Model("efficientnet_lite0", input_size=96).eval()


def test_lite0_weights_are_the_package_file_in_order(lite0):
    state = load_lite0_state()
    ours = lite0.backbone.net.state_dict()
    src = [(k, v) for k, v in state.items() if not k.startswith("_fc.")]
    assert len(src) == len(ours)
    for (sk, sv), (ok, ov) in zip(src, ours.items()):
        assert sv.shape == ov.shape, (sk, ok)
        assert torch.equal(sv, ov), (sk, ok)


def test_lite0_weights_of_other_bytes_are_not_unpickled(tmp_path):
    # the package's legacy-format file is unpickled in full, so only its known bytes are
    other = tmp_path / "efficientnet-lite0-57934424.pth"
    data = bytearray(lite0_weights_path().read_bytes())
    data[-1] ^= 1
    other.write_bytes(bytes(data))
    with pytest.raises(UserError, match="not the EfficientNet-Lite0 weights file.*reinstall"):
        load_lite0_state(other)


def test_lite0_classifies_a_real_photo():
    # The package's weights in timm's efficientnet_lite0 with mean = std = 0.5 (TF
    # preprocessing): Grace Hopper's portrait (shipped with matplotlib) is ImageNet class 652,
    # "military uniform". Wrong key mapping or wrong normalization breaks this.
    import matplotlib.cbook as cbook
    from proteus_edge.model.backbones import load_in_order

    img = cv2.imread(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False))[:, :, ::-1]
    x = torch.from_numpy(cv2.resize(img, (224, 224)).copy()).permute(2, 0, 1)[None].float() / 255
    net = timm.create_model("efficientnet_lite0").eval()
    load_in_order(net, load_lite0_state(), "pkg")
    with torch.no_grad():
        probs = net((x - 0.5) / 0.5).softmax(-1)[0]
        flipped = net((x.flip(-1) - 0.5) / 0.5).softmax(-1)[0]
    assert int(probs.argmax()) == 652 and float(probs[652]) > 0.3
    assert int(flipped.argmax()) == 652


def test_descriptor_and_feature_in_one_pass(lite0):
    x = torch.rand(3, 3, 96, 96)
    with torch.no_grad():
        d, f = lite0(x)
        fmap = lite0.backbone((x - 0.5) / 0.5).flatten(2)
    assert d.shape == (3, 512) and f.shape == (3, 2 * 1280) == (3, lite0.feature_dim)
    assert torch.allclose(d.norm(dim=1), torch.ones(3), atol=1e-5)
    assert torch.allclose(f, torch.cat([fmap.amax(2), fmap.mean(2)], 1), atol=1e-5)
    assert lite0.config()["normalization"] == "inside" and lite0.config()["channel_order"] == "RGB"


@pytest.fixture(scope="module")
def lite0_grid():
    m = Stage1Model("efficientnet_lite0", input_size=96, spatial_grid=2).eval()
    m.grid_scale.fill_(3.0)
    return m


def test_spatial_grid_is_the_last_block_map_pooled_by_quadrant(lite0, lite0_grid):
    x = torch.rand(3, 3, 96, 96)
    with torch.no_grad():
        d, f = lite0_grid(x)
        _, f0 = lite0(x)             # same pretrained weights, no grid
        net = lite0_grid.backbone.net
        pre = net.blocks(net.bn1(net.conv_stem((x - 0.5) / 0.5)))     # [3, 320, 3, 3]
    assert pre.shape[1] == 320 == lite0_grid.backbone.pre_head_features
    assert f.shape == (3, 2 * 1280 + 4 * 320) == (3, lite0_grid.feature_dim)
    assert d.shape == (3, 512) and torch.allclose(f[:, :2560], f0, atol=1e-5)
    # channel-major quadrant means of the 3x3 map, times the fitted scale; the top-left
    # quadrant of an odd map takes rows and columns 0..1, as adaptive pooling cuts it
    want = 3.0 * torch.nn.functional.adaptive_avg_pool2d(pre, 2).flatten(1)
    assert torch.allclose(f[:, 2560:], want, atol=1e-5)
    assert torch.allclose(f[:, 2560:2564].view(3, 4)[:, 0] / 3.0, pre[:, 0, :2, :2].mean((1, 2)),
                          atol=1e-5)
    assert not torch.allclose(want[:, 0::4], want[:, 3::4], atol=1e-3)   # quadrants differ


def test_grid_pool_matches_adaptive_pooling_on_any_map():
    for h, w, g in ((10, 10, 2), (7, 5, 3), (2, 3, 3), (4, 4, 1)):
        x = torch.randn(2, 5, h, w)
        assert torch.allclose(grid_pool(x, g),
                              torch.nn.functional.adaptive_avg_pool2d(x, g).flatten(1), atol=1e-6)


def test_spatial_grid_bad_size_is_refused():
    with pytest.raises(UserError, match="spatial grid -1"):
        Stage1Model("efficientnet_lite0", input_size=64, spatial_grid=-1)


def test_user_weights_file_for_a_vit(tmp_path):
    # A small randomly initialised DINOv2-style ViT saved to a file and loaded back.
    kw = {"depth": 2, "embed_dim": 64, "num_heads": 2}
    src = timm.create_model("vit_small_patch14_dinov2", img_size=56, num_classes=0, **kw)
    torch.save(src.state_dict(), tmp_path / "vit.pth")
    m = Stage1Model("dinov2_vits14", weights=tmp_path / "vit.pth", input_size=56,
                    timm_kwargs=kw).eval()
    for (k, a), b in zip(src.state_dict().items(), m.backbone.net.state_dict().values()):
        assert torch.equal(a, b), k
    x = torch.rand(2, 3, 56, 56)
    with torch.no_grad():
        d, f = m(x)
        tokens = src.forward_features((x - m.mean) / m.std)
    assert m.kind == "vit" and d.shape == (2, 512) and f.shape == (2, 128)
    assert torch.allclose(f, torch.cat([tokens[:, 0], tokens[:, 1:].mean(1)], 1), atol=1e-5)
    # a file for another architecture is one clear error
    torch.save(timm.create_model("resnet18").state_dict(), tmp_path / "resnet.pth")
    with pytest.raises(UserError, match="missing|tensors"):
        Stage1Model("dinov2_vits14", weights=tmp_path / "resnet.pth", input_size=56, timm_kwargs=kw)
    with pytest.raises(UserError, match="--weights"):
        Stage1Model("dinov2_vits14", input_size=56, timm_kwargs=kw)
    with pytest.raises(UserError, match="unknown backbone"):
        Stage1Model("no_such_net")
    # the spatial grid of a ViT pools the patch tokens on their 4 x 4 grid
    g = Stage1Model("dinov2_vits14", weights=tmp_path / "vit.pth", input_size=56,
                    timm_kwargs=kw, spatial_grid=2).eval()
    with torch.no_grad():
        _, fg = g(x)
    patches = tokens[:, 1:].transpose(1, 2).reshape(2, 64, 4, 4)
    assert fg.shape == (2, 128 + 4 * 64)
    assert torch.allclose(fg[:, 128:], grid_pool(patches, 2), atol=1e-5)


def _onnx_parity(model, x, path):
    export_stage1(model, path, tuple(x.shape[-2:]))       # as export writes it
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x2 = torch.rand(5, *x.shape[1:])               # another batch size: dynamic batch
    with torch.no_grad():
        d, f = model(x2)
    od, of = sess.run(None, {"image": x2.numpy()})
    assert od.shape == (5, 512)
    assert np.abs(od - d.numpy()).max() < 1e-4
    assert np.abs(of - f.numpy()).max() < 1e-3 * max(1.0, float(f.abs().max()))


@pytest.mark.parametrize("aggregator", ["gem", "netvlad"])
def test_stage1_onnx_matches_torch(tmp_path, aggregator):
    model = Stage1Model("efficientnet_lite0", aggregator, input_size=64).eval()
    _onnx_parity(model, torch.rand(2, 3, 64, 64), tmp_path / "s1.onnx")


def test_stage1_onnx_with_the_spatial_grid_matches_torch(tmp_path, lite0_grid):
    # 96 px gives a 3 x 3 map: the grid's cells overlap, which adaptive pooling's own ONNX
    # export cannot express
    _onnx_parity(lite0_grid, torch.rand(2, 3, 96, 96), tmp_path / "s1g.onnx")


def test_save_load_roundtrip_and_cached_path(tmp_path, lite0):
    lite0.aggregator.p.data.fill_(2.5)               # a non-default trained value survives
    save_stage1(lite0, tmp_path)
    loaded = load_stage1(tmp_path)
    x = torch.rand(2, 3, 96, 96)
    with torch.no_grad():
        a, b = lite0(x), loaded(x)
    assert torch.allclose(a[0], b[0], atol=1e-6) and torch.allclose(a[1], b[1], atol=1e-5)
    # frozen part + tail (what fine-tuning and the caches use) == the module's forward
    for k in (0, 1, 2):
        split = SplitStage1(loaded, k)
        with torch.no_grad():
            d, f = split.from_acts(split.frozen_acts(x))
        assert torch.allclose(d, a[0], atol=1e-5) and torch.allclose(f, a[1], atol=1e-4)


def test_grid_roundtrip_and_a_folder_from_before_the_grid(tmp_path, lite0_grid):
    save_stage1(lite0_grid, tmp_path / "g")
    loaded = load_stage1(tmp_path / "g")
    cfg = loaded.config()
    assert cfg["spatial_grid"] == 2 and cfg["grid_scale"] == 3.0 and cfg["feature_dim"] == 3840
    x = torch.rand(2, 3, 96, 96)
    with torch.no_grad():
        want = lite0_grid(x)[1]
        assert torch.allclose(loaded(x)[1], want, atol=1e-5)
        for k in (0, 1):          # the cached path gives the same grid, trained blocks or not
            split = SplitStage1(loaded, k)
            assert torch.allclose(split.from_acts(split.frozen_acts(x))[1], want, atol=1e-4)
    # a folder written before the grid: no spatial_grid key, no grid_scale tensor
    old = Stage1Model("efficientnet_lite0", input_size=96).eval()
    save_stage1(old, tmp_path / "old")
    state = torch.load(tmp_path / "old" / "stage1.pt", weights_only=True)
    del state["grid_scale"]
    torch.save(state, tmp_path / "old" / "stage1.pt")
    cfg_path = tmp_path / "old" / "stage1.json"
    cfg_path.write_text(cfg_path.read_text().replace('"spatial_grid": 0,', ""))
    back = load_stage1(tmp_path / "old")
    assert back.spatial_grid == 0 and back.feature_dim == 2560


def test_kornia_crop_matches_calib_crop():
    rng = np.random.default_rng(1)
    pano = cv2.GaussianBlur(rng.random((128, 256, 3)).astype(np.float32), (0, 0), 3)
    pano = (pano - pano.min()) / (pano.max() - pano.min())
    specs = [CropSpec(y, 0.0, 120.0, 64, 64) for y in (0.0, 60.0, 179.0, 300.0)]  # 179: seam
    torch_crops = crop_batch(torch.from_numpy(pano).permute(2, 0, 1)[None].repeat(4, 1, 1, 1), specs)
    for spec, tc in zip(specs, torch_crops):
        ref = crop(pano, spec)
        diff = np.abs(tc.permute(1, 2, 0).numpy() - ref)
        assert diff.max() < 0.01 and diff.mean() < 1e-3, spec
    # a crop at another yaw is clearly different (the comparison can fail)
    other = crop(pano, CropSpec(30.0, 0.0, 120.0, 64, 64))
    assert np.abs(torch_crops[0].permute(1, 2, 0).numpy() - other).mean() > 0.02


def test_augmentation_changes_images_but_keeps_range():
    torch.manual_seed(0)
    x = torch.rand(8, 3, 32, 32) * 0.5 + 0.25
    y = augment(x)
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
    assert float((y - x).abs().mean()) > 1e-3

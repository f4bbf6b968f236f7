"""The whole export on the tiny fixture: the same inputs give the same bundle bytes wherever
they lie, the bundle names no path of the building machine, and a user's stage 1 whose features
stage 2 was not trained on is refused."""
import hashlib
import json
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from torch import nn

from proteus_edge.core.errors import UserError
from proteus_edge.core.bundle import load_bundle, opened_bundle
from proteus_edge.export.main import ExportConfig, export


def sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _models_with_weights(tiny_models, root: Path) -> Path:
    """The fixture's models, copied under `root`, naming a weights file there by its absolute
    path as `proteus-edge train` does for the backbone weights it started from."""
    models = root / "models"
    shutil.copytree(tiny_models, models)
    weights = root / "weights" / "lite0.pth"
    weights.parent.mkdir()
    weights.write_bytes(b"the same weights file on every machine")
    cfg = json.loads((models / "stage1.json").read_text())
    (models / "stage1.json").write_text(json.dumps({**cfg, "weights_source": str(weights)}))
    return models


@pytest.fixture(scope="module")
def two_exports(tiny_xhz, tiny_models, tmp_path_factory):
    """The same models and survey exported twice from two build trees."""
    runs = []
    for k in range(2):
        root = tmp_path_factory.mktemp(f"build{k}")
        # Tolerances off: the fixture's models are untrained, only the bytes are judged.
        # The same release number: by default it is the export's time, which grows.
        report = export(ExportConfig(models=_models_with_weights(tiny_models, root),
                                     data=tiny_xhz, out=root / "bundle", calib_images=16,
                                     tol_r1=100, tol_s2_pct=1e9, tar=root / "bundle.tar",
                                     release=7))
        runs.append((root, report))
    return runs


def test_export_is_reproducible(two_exports, tiny_xhz):
    hashes = [{f: sha(root / "bundle" / f) for f in ("stage1.onnx", "stage2.onnx", "map.npz",
                                                      "manifest.json")}
              for root, _ in two_exports]
    assert hashes[0] == hashes[1]
    tars = [(root / "bundle.tar").read_bytes() for root, _ in two_exports]
    assert tars[0] == tars[1]
    assert two_exports[0][1]["tar"] == str(two_exports[0][0] / "bundle.tar")
    # What export writes passes the manifest schema and the contract, as a folder and packed.
    root = two_exports[0][0]
    loaded = load_bundle(root / "bundle", contract=True)
    assert loaded.release == 7
    with opened_bundle(root / "bundle.tar", contract=True) as packed:
        assert packed.id == loaded.id
    # The manifest carries the survey's deck exits for the edge tracker. The fixture's scenes
    # are recorded apart (every clock starts at 0), so there are none, and the rule stays off.
    from proteus_edge.model.data import crop_table, load_survey
    from proteus_edge.model.evaluate import survey_exits
    bundle = two_exports[0][0] / "bundle"
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert manifest["deck_exits"] == {} == survey_exits(crop_table(load_survey(tiny_xhz)))
    # The selftest frames are the survey's recorded panoramas, byte for byte, so the health
    # check on the robot runs the 360° camera's path (cut on the device, every view).
    assert [f["kind"] for f in manifest["selftest"]] == ["pano"] * 3
    recorded = {sha(p) for p in tiny_xhz.glob("survey/*/pano/*.jpg")}
    assert all(sha(bundle / f["image"]) in recorded
               for f in manifest["selftest"])
    # The paired R@1 test over the test queries is in the report and the manifest.
    test = two_exports[0][1]["tolerance"]["r1_test"]
    assert manifest["parity"]["r1_test"] == test
    assert test["n"] > 0 and test["b_fp32_only"] + test["c_int8_only"] <= test["n"]
    assert test["r1_change"] == pytest.approx(
        100 * (test["c_int8_only"] - test["b_fp32_only"]) / test["n"])
    assert test["r1_change_interval"][0] <= test["r1_change"] <= test["r1_change_interval"][1]
    assert 0 < test["p_value"] <= 1 and test["verdict"] in ("accept", "refuse")
    # The int8 model really is quantized (not a copy of the fp32 file).
    import onnx
    ops = {n.op_type for n in onnx.load(str(bundle / "stage1.onnx")).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops


def _strings(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, list):
        for v in value:
            yield from _strings(v)
    elif isinstance(value, str):
        yield value


def test_the_manifest_names_no_path_of_the_build_machine(two_exports, tiny_xhz):
    root, _ = two_exports[0]
    manifest = json.loads((root / "bundle" / "manifest.json").read_text())
    absolute = [s for s in _strings(manifest) if s.startswith("/")]
    assert absolute == []
    places = (str(root), str(tiny_xhz), str(Path.home()))
    assert [s for s in _strings(manifest) if any(p in s for p in places)] == []
    # the weights are named by file name and content instead
    stage1 = manifest["models"]["stage1"]
    assert stage1["weights_source"] == "lite0.pth"
    assert stage1["weights_sha256"] == sha(root / "weights" / "lite0.pth")


class OtherVPR(nn.Module):
    """A contract-true stage 1 whose feature is 48 wide (the fixture's stage 2 reads 3840)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 24, 3, stride=2)

    def forward(self, image):
        f = self.conv(image).mean(dim=(2, 3))
        return nn.functional.normalize(f, dim=1), torch.cat([f, f], dim=1)


def test_user_stage1_with_other_feature_dim_is_refused(tiny_xhz, tiny_models, tmp_path):
    path = tmp_path / "user.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(OtherVPR(), (torch.rand(1, 3, 64, 64),), str(path),
                          input_names=["image"], output_names=["descriptor", "feature"],
                          dynamic_axes={n: {0: "N"} for n in ("image", "descriptor", "feature")},
                          opset_version=17, dynamo=False)
    out = tmp_path / "bundle"
    with pytest.raises(UserError, match=r"'feature' output has 48 values but the stage 2 .* "
                                        r"trained on 3840-value features") as err:
        export(ExportConfig(models=tiny_models, data=tiny_xhz, out=out, calib_images=16,
                            stage1_onnx=path))
    assert "\n" not in str(err.value)
    assert not out.exists()


def test_selftest_frames_follow_the_camera(tiny_xhz, tmp_path):
    """A 360° camera's bundle carries the recorded panoramas; a perspective camera's the crops
    it retrieves with, at the map's crop size."""
    from proteus_edge.export.main import _write_selftest_frames
    from proteus_edge.model.data import crop_table, load_survey
    from proteus_edge.core.xhz import read_image

    ds = load_survey(tiny_xhz)
    table = crop_table(ds)
    for panorama, kind, shape in ((True, "pano", (64, 128, 3)), (False, "crop", (48, 48, 3))):
        stage = tmp_path / kind
        stage.mkdir()
        frames = _write_selftest_frames(stage, ds, table, 48, panorama=panorama)
        assert [f["kind"] for f in frames] == [kind] * 3
        assert all(read_image(stage / f["image"]).shape == shape for f in frames)

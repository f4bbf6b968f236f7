"""A user's own stage-1 ONNX model is checked against the contract; breaking it is one line."""
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from proteus_edge.core.errors import UserError
from proteus_edge.export.validate import validate_stage1_onnx


class TinyVPR(nn.Module):
    def __init__(self, normalize=True, nan=False):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, stride=2)
        self.normalize, self.nan = normalize, nan

    def forward(self, image):
        f = self.conv(image).mean(dim=(2, 3))
        d = nn.functional.normalize(f, dim=1) if self.normalize else f * 3
        if self.nan:
            d = d / 0.0 * 0.0
        return d, torch.cat([f, f], dim=1)


def export(module, path, inputs=("image",), outputs=("descriptor", "feature"), size=32):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (torch.rand(1, 3, size, size),), str(path),
                          input_names=list(inputs), output_names=list(outputs),
                          dynamic_axes={n: {0: "N"} for n in (*inputs, *outputs)},
                          opset_version=17, dynamo=False)
    return path


SAMPLES = np.random.default_rng(0).random((3, 3, 32, 32), dtype=np.float32)


def test_contract_model_passes(tmp_path):
    info = validate_stage1_onnx(export(TinyVPR(), tmp_path / "ok.onnx"), (32, 32), SAMPLES)
    assert info["descriptor_dim"] == 8 and info["feature_dim"] == 16


@pytest.mark.parametrize("kwargs, message", [
    (dict(inputs=("input",)), "exactly one input named 'image'"),
    (dict(outputs=("desc", "feature")), "no output named 'descriptor'"),
    (dict(size=64), "input 'image' is 64x64, the map crops are 32x32"),
])
def test_contract_violations_are_named(tmp_path, kwargs, message):
    path = export(TinyVPR(), tmp_path / "bad.onnx", **kwargs)
    with pytest.raises(UserError, match=message):
        validate_stage1_onnx(path, (32, 32), SAMPLES)


def test_unnormalized_or_nan_outputs_refused(tmp_path):
    with pytest.raises(UserError, match="not L2-normalized"):
        validate_stage1_onnx(export(TinyVPR(normalize=False), tmp_path / "n.onnx"), (32, 32),
                             SAMPLES)
    with pytest.raises(UserError, match="NaN or inf"):
        validate_stage1_onnx(export(TinyVPR(nan=True), tmp_path / "nan.onnx"), (32, 32), SAMPLES)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(UserError, match="not a valid ONNX model"):
        validate_stage1_onnx(tmp_path / "junk.onnx", (32, 32), SAMPLES)

"""The map's encoding over worker processes (one ONNX Runtime thread each) gives the rows of
the one-process encoding, in the crop table's order."""
from __future__ import annotations

import numpy as np

from proteus_edge.export import onnx_export as ox
from proteus_edge.export.onnx_models import encode_views_parallel
from proteus_edge.model.data import crop_table, load_survey
from proteus_edge.model.stage1 import load_stage1, read_stage1_config


def test_parallel_encoding_matches_one_process(tiny_xhz, tiny_models, tmp_path):
    size = tuple(int(s) for s in read_stage1_config(tiny_models)["input_size"])
    path = ox.export_stage1(load_stage1(tiny_models), tmp_path / "s1.onnx", size)
    ds = load_survey(tiny_xhz)
    views = crop_table(ds).views[:40]
    one = encode_views_parallel(path, ds, views, size[0], workers=1)
    two = encode_views_parallel(path, ds, views, size[0], workers=2, chunk=16)
    for a, b in zip(one, two):
        assert a.shape == b.shape and len(a) == 40
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)

"""The map's stage-2 features read a row per frame (core/map_features.py): the rows of the .npy,
no memory map left in the process, and a bad file refused in one line."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from proteus_edge.core import map_features
from proteus_edge.core.errors import UserError
from proteus_edge.core.map_features import FeatureRows


def mapped(path: Path) -> bool:
    return str(path.resolve()) in Path("/proc/self/maps").read_text()


@pytest.mark.parametrize("preadv", [True, False])
def test_rows_are_the_files_rows_and_the_file_is_not_mapped(tmp_path, monkeypatch, preadv):
    if not preadv:                  # a platform without os.preadv reads with os.pread
        monkeypatch.setattr(map_features, "_PREADV", False)
    feats = np.random.default_rng(0).standard_normal((50, 24)).astype(np.float16)
    path = tmp_path / "map_features.npy"
    np.save(path, feats)
    rows = FeatureRows(path)
    assert rows.shape == (50, 24) and rows.dtype == np.float16 and len(rows) == 50
    for i in (0, 17, 49, np.int64(3)):
        assert np.array_equal(rows[i], feats[int(i)])
    assert not mapped(path)         # read through the page cache, not into this process
    with pytest.raises(IndexError):
        rows[50]
    rows.close()


def test_a_cut_file_and_a_wrong_shape_are_refused(tmp_path):
    path = tmp_path / "map_features.npy"
    np.save(path, np.ones((10, 8), np.float32))
    rows = FeatureRows(path)
    with open(path, "r+b") as fh:            # the copy on the robot ended early
        fh.truncate(path.stat().st_size - 16)
    with pytest.raises(UserError, match="ends inside feature row 9"):
        rows[9]
    np.save(path, np.ones((4, 2, 3), np.float32))
    with pytest.raises(UserError, match=r"\[M, F\] array"):
        FeatureRows(path)
    np.save(path, np.ones((4, 3), np.int32))
    with pytest.raises(UserError, match="float16 or float32"):
        FeatureRows(path)

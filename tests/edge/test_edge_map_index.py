"""The map index (core/map_search.py) in the bundle: the same top-1 as exact search where that
is certain, for a place query, one crop and one view alone, the same estimates as a bundle
without it, memory-mapped stage-2 features, the index file verified like every bundle file,
and bundles without it, or with an index over the place descriptors, still loading."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from edge_testkit import build_bundle, pano_image, truth_xy
from proteus_edge.core.bundle import (MAP_FEATURES_FILE, MAP_INDEX_FILE, load_bundle,
                                      write_manifest)
from proteus_edge.core.errors import UserError
from proteus_edge.core.map_features import FeatureRows
from proteus_edge.core.map_search import (CropIndexSearch, ExactSearch, IndexSearch, build_index,
                                          build_map_index, index_layout, write_index)
from proteus_edge.core.views import place_descriptors
from proteus_edge.edge.localizer import Localizer
from proteus_edge.edge.sources import Frame

VIEWS = (0, 180)


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def random_map(m=6000, d=64, seed=3):
    """`m` random crops, each row's view behind the next crop."""
    rng = np.random.default_rng(seed)
    desc = _unit(rng.normal(size=(m, d))).astype(np.float16)
    partners = np.stack([np.arange(m), (np.arange(m) + 1) % m], 1).astype(np.int32)
    return rng, desc, partners


def test_index_search_finds_the_exact_top1_where_it_is_certain():
    # 6000 random rows of two views: a query near one row (noise far below the gap to any
    # other) has that row as its certain top-1, which the index must return with the exact
    # cosine; so must the best of a group of rows that the query's row belongs to. Both the
    # index over the crops (export's) and one over the place descriptors (older bundles').
    rng, desc, partners = random_map()
    m, d = desc.shape
    places = place_descriptors(desc, partners)
    crop_index, layout = build_map_index(desc)
    assert layout["over"] == "crops"
    place_layout = index_layout(*places.shape)
    searches = [CropIndexSearch(crop_index, desc, partners, layout["shortlist"], layout["nprobe"]),
                IndexSearch(build_index(places, place_layout), desc, partners,
                            place_layout["shortlist"], place_layout["nprobe"])]
    exact = ExactSearch(places)
    rows = rng.choice(m, 200, replace=False)
    group = np.arange(m // 2, m)
    in_group = np.arange(m) >= m // 2
    for r in rows:
        q = _unit(places[r] + rng.normal(0, 0.02 / np.sqrt(2 * d), 2 * d)).astype(np.float32)
        etop, esims = exact.search(q, 5)
        for indexed in searches:
            top, sims = indexed.search(q, 5)
            assert top[0] == etop[0] == r
            assert sims[0] == pytest.approx(esims[0], abs=1e-6)
            assert list(top) == sorted(top, key=lambda i: -places[i] @ q)   # best first
            # the best of a group from the short list: the query's row where it is in the
            # group, else nothing better than exact search's best of the group
            row, sim = indexed.best_where(in_group)
            erow, esim = exact.best_where(in_group)
            if r >= m // 2:
                assert indexed.best_in(group)[0] == exact.best_in(group)[0] == r
                assert row == erow == r
            else:
                assert sim is None or sim <= esim + 1e-6


def test_one_view_alone_finds_the_row_whose_crop_at_that_view_matches():
    # the views' agreement searches the view behind alone: the row whose crop at view 1 is
    # the one the query's view is near (row c - 1 here), as exact search finds it
    rng, desc, partners = random_map()
    m, d = desc.shape
    index, layout = build_map_index(desc)
    indexed = CropIndexSearch(index, desc, partners, layout["shortlist"], layout["nprobe"])
    exact = ExactSearch(place_descriptors(desc, partners))
    one_crop = CropIndexSearch(index, desc, np.arange(m)[:, None], layout["shortlist"],
                               layout["nprobe"])
    for c in rng.choice(m, 100, replace=False):
        view = (desc[c] + rng.normal(0, 0.02 / np.sqrt(d), d)).astype(np.float32)
        want = (c - 1) % m
        assert indexed.view_top1(1, view, 2) == exact.view_top1(1, view, 2) == want
        assert indexed.view_top1(0, view, 2) == exact.view_top1(0, view, 2) == c
        assert one_crop.search(_unit(view), 1)[0][0] == c           # a one-crop query
    assert indexed.view_top1(1, np.full(d, np.nan, np.float32), 2) is None


def test_a_nan_query_finds_nothing():
    rng = np.random.default_rng(0)
    desc = _unit(rng.normal(size=(500, 64))).astype(np.float16)
    partners = np.arange(500)[:, None]
    index, layout = build_map_index(desc)
    indexed = CropIndexSearch(index, desc, partners, layout["shortlist"], layout["nprobe"])
    assert indexed.search(np.full(64, np.nan, np.float32), 5) is None


def with_index(old, out, over="crops"):
    """`old` (a bundle as the edge test kit writes it, without an index) rewritten as export
    writes bundles now: map.npz without the features, map_features.npy, map_index.faiss and
    the manifest's map entries (`over="places"`: the index over the place descriptors that
    bundles exported before held, whose manifest entry has no "over")."""
    shutil.copytree(old, out)
    data = dict(np.load(out / "map.npz"))
    np.save(out / MAP_FEATURES_FILE, data.pop("features"))
    np.savez(out / "map.npz", **data)
    if over == "crops":
        index, layout = build_map_index(data["descriptors"])
    else:
        places = place_descriptors(data["descriptors"], data["view_partners"])
        layout = index_layout(*places.shape)
        index = build_index(places, layout)
    write_index(index, out / MAP_INDEX_FILE)
    manifest = json.loads((out / "manifest.json").read_text())
    fields = {k: v for k, v in manifest.items() if k not in ("files", "format_version")}
    fields["map"] = {"features_file": MAP_FEATURES_FILE,
                     "index": {"file": MAP_INDEX_FILE, **layout,
                               "view_offsets_deg": list(VIEWS)}}
    write_manifest(out, fields)
    return out


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    """Without an index, with export's index over the crops, with an older one over places."""
    root = tmp_path_factory.mktemp("mapindex")
    n = 40
    panos = [pano_image(i) for i in range(n)]
    old = build_bundle(root / "old", panos, [truth_xy(i) for i in range(n)],
                       ["L1" if i < n // 2 else "L2" for i in range(n)], view_offsets=VIEWS)
    return old, with_index(old, root / "new"), with_index(old, root / "places", "places")


@pytest.mark.parametrize("which", [1, 2], ids=["index over crops", "index over places"])
def test_the_indexed_bundle_localizes_as_the_exact_one(bundles, which):
    old, new = (Localizer(load_bundle(b, contract=True)) for b in (bundles[0], bundles[which]))
    assert isinstance(old._place_search, ExactSearch)            # no index: exact, as before
    kind = CropIndexSearch if which == 1 else IndexSearch
    assert type(new._place_search) is kind and new.places is None
    assert isinstance(new.features, FeatureRows)                 # read per frame from the file
    statuses = []
    for i in (3, 4, 5, 6, 30, 31, 32):
        frame = Frame(t_ns=i * 200_000_000, image=pano_image(i), kind="pano")
        a, b = old.localize(frame), new.localize(frame)
        statuses.append(b.status)
        assert a.views == b.views == 2
        assert b.reference_index == a.reference_index
        assert b.similarity == pytest.approx(a.similarity, abs=1e-6)
        assert (b.status, b.stage2_ran) == (a.status, a.stage2_ran)
        assert (b.x, b.y) == (a.x, a.y)                          # stage 2 got the same inputs
    assert np.array_equal(new._rf, old._rf)
    assert str(new.features.path.resolve()) not in Path("/proc/self/maps").read_text()
    # "ok" needs the view behind, searched alone, near the reference: through the index as
    # through the exact search
    assert "ok" in statuses
    if which == 1:      # a one-crop frame searches the same index, no exact matrix built
        new._searcher(1)
        assert new.descriptors is None


def test_the_index_file_is_verified_like_every_bundle_file(bundles, tmp_path):
    bad = shutil.copytree(bundles[1], tmp_path / "bad")
    data = bytearray((bad / MAP_INDEX_FILE).read_bytes())
    data[-5] ^= 0xFF
    (bad / MAP_INDEX_FILE).write_bytes(bytes(data))
    with pytest.raises(UserError, match=r"map_index.faiss: sha256 differs"):
        load_bundle(bad)
    (bad / MAP_INDEX_FILE).unlink()
    with pytest.raises(UserError, match=r"map_index.faiss is missing"):
        load_bundle(bad)


def _with_index_entry(bundle, out, key: str, value):
    """A copy of `bundle` whose manifest's map.index has `key` set to `value`."""
    b = shutil.copytree(bundle, out)
    manifest = json.loads((b / "manifest.json").read_text())
    fields = {k: v for k, v in manifest.items() if k not in ("files", "format_version")}
    fields["map"]["index"][key] = value
    write_manifest(b, fields)
    return b


def test_a_manifest_naming_an_unlisted_index_is_refused(bundles, tmp_path):
    b = _with_index_entry(bundles[1], tmp_path / "b", "file", "elsewhere.faiss")
    with pytest.raises(UserError, match=r"names 'elsewhere.faiss', which is not among its files"):
        Localizer(load_bundle(b, contract=True))


def test_an_index_over_something_unknown_is_refused(bundles, tmp_path):
    b = _with_index_entry(bundles[1], tmp_path / "b", "over", "regions")
    with pytest.raises(UserError, match=r"map.index.over is 'regions'"):
        Localizer(load_bundle(b, contract=True))

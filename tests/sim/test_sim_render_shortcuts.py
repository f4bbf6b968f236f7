"""The renderer's shortcuts change what a panorama shows by no more than noise: lamp light shared
by 2x2 pixel blocks on one plane, and the zenith/nadir rows cast at every 2nd/4th column."""
import math

import numpy as np
import pytest

from proteus_edge.sim import presets
from proteus_edge.sim.render import Lighting, RenderScene, pano_bands, render_pano, world_dirs
from proteus_edge.sim.vessel import LEVEL_Z, Vessel, VesselParams

TINY_SEED = 3


@pytest.fixture(scope="module")
def scene():
    v = Vessel(TINY_SEED, VesselParams(**presets.get("tiny")["vessel"]))
    return v, RenderScene(v, v.geometry()), Lighting(lamp_on=np.ones(len(v.lamps), bool), seed=v.seed)


def test_bands_cover_the_rows_symmetrically_and_thin_out_where_rows_crowd():
    for w, h in ((256, 128), (1024, 512), (2048, 1024)):
        bands = pano_bands(w, h)
        assert bands[0][0] == 0 and bands[-1][1] == h
        assert all(a[1] == b[0] for a, b in zip(bands, bands[1:]))
        assert [s for *_, s in bands] == [4, 2, 1, 2, 4]
        assert [b[1] - b[0] for b in bands] == [b[1] - b[0] for b in bands[::-1]]
        for r0, r1, step in bands:
            lat = np.radians(90.0 - (np.arange(r0, r1) + 0.5) / h * 180.0)
            # a sample spans no wider an angle than a pixel at the horizon
            assert (step * np.cos(lat) <= 1.0 + 1e-9).all()
    assert pano_bands(250, 125) == ((0, 125, 1),)      # odd sizes: every pixel cast


def test_shortcut_panorama_matches_a_pixel_by_pixel_render(scene):
    v, sc, light = scene
    w, h = 512, 256                                   # the tiny preset's size
    for cam, heading in (((v.Lc / 2 + 0.4, 0.1, LEVEL_Z["L2"] + 1.7), 30.0),
                         ((3.0, 0.0, LEVEL_Z["L0"] + 1.7), 200.0)):
        cam = np.array(cam, np.float32)
        pano = render_pano(sc, cam, heading, w, h, light)
        # every pixel cast and lit on its own (no grid: no block sharing)
        full = sc.shade(cam, world_dirs(w, h, heading), light, 2 * math.pi / w).reshape(h, w, 3)
        rel = np.abs(pano - full) / (np.abs(full) + 1e-3)
        for r0, r1, step in pano_bands(w, h):
            cast = rel[r0:r1, ::step]              # the columns a band does cast
            assert np.median(cast) < 0.01 and np.quantile(cast, 0.99) < 0.1, (r0, step)
        lum = np.log(pano.mean(-1) + 1e-3), np.log(full.mean(-1) + 1e-3)
        assert np.corrcoef(lum[0].ravel(), lum[1].ravel())[0, 1] > 0.99
        assert np.median(rel) < 0.005

"""A tiny synthetic XHZ dataset for the model tests: panoramas are smooth random textures
(random Fourier features of view direction and position, so nearby places look alike and far
ones do not), cropped into the six views with calib.equirect.six_views, written with
proteus_edge.core.xhz.SceneWriter. Layout as the sim's: ROOT/survey/<scene>/…, ROOT/runs/<run>/<scene>/…
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from proteus_edge.calib.equirect import pano_rays, six_views
from proteus_edge.core.ship import XHZ_DECKS
from proteus_edge.core.xhz import SceneWriter

os.environ.setdefault("PROTEUS_NO_PROGRESS", "1")

PANO_W, PANO_H, CROP = 128, 64, 64
SCENES = ("008", "011", "012", "018")


def texture_world(seed: int, k: int = 48):
    rng = np.random.default_rng(seed)
    omega = rng.normal(0, 4.0, (k, 3))              # direction frequencies
    nu = rng.normal(0, 1.2, (k, 2))                 # position frequencies (1/m)
    phase = rng.uniform(0, 2 * np.pi, k)
    colour = rng.normal(0, 1, (k, 3)) / np.sqrt(k)
    return omega, nu, phase, colour


def render_pano(world, x: float, y: float) -> np.ndarray:
    omega, nu, phase, colour = world
    rays = pano_rays(PANO_W, PANO_H).reshape(-1, 3)
    arg = rays @ omega.T + np.array([x, y]) @ nu.T + phase
    img = np.cos(arg) @ colour                       # [P, 3]
    img = 0.5 + 0.25 * img
    return (np.clip(img, 0, 1).reshape(PANO_H, PANO_W, 3) * 255).astype(np.uint8)


def walk(n: int, start: tuple[float, float], step: float, seed: int) -> np.ndarray:
    """A gently curving walk of n frames, `step` metres apart."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(0, 2 * np.pi)
    xy = [np.array(start, float)]
    for _ in range(n - 1):
        heading += rng.normal(0, 0.08)
        xy.append(xy[-1] + step * np.array([np.cos(heading), np.sin(heading)]))
    return np.array(xy)


def write_scene(root, scene: str, xy: np.ndarray, world, t0_ms: int = 0):
    writer = SceneWriter(root, scene, extra_columns=["deck", "heading_deg", "run"])
    deck = XHZ_DECKS.for_scene(scene).name
    for i, (x, y) in enumerate(xy):
        pano = render_pano(world, x, y)
        writer.add(i, float(x), float(y), t0_ms + 200 * i, pano=pano,
                   views=six_views(pano, size=CROP), extra={"deck": deck, "heading_deg": 0,
                                                            "run": "survey"})
    writer.close()


def make_tiny_xhz(root, frames: int = 36, run_frames: int = 18) -> None:
    for k, scene in enumerate(SCENES):
        deck = XHZ_DECKS.for_scene(scene)
        # Decks share half their texture components: cross-deck look-alikes.
        shared, own = texture_world(100), texture_world(200 + k)
        world = tuple(np.concatenate([a[:24], b[24:]]) for a, b in zip(shared, own))
        xy = walk(frames, (0.0, deck.y_offset), 0.25, seed=k)
        write_scene(root / "survey", scene, xy, world)
        # An inspection run: the same corridors walked again, offset by 8 cm, one deck after
        # the other (one walk: the eval follows it across its scenes by timestamp).
        run_xy = xy[frames // 2 - run_frames // 2: frames // 2 + run_frames // 2] + 0.08
        write_scene(root / "runs" / "run1", scene, run_xy, world,
                    t0_ms=10_000_000 + 200 * run_frames * k)


@pytest.fixture(scope="session")
def tiny_xhz(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_xhz")
    make_tiny_xhz(root)
    return root

"""Equirectangular panorama <-> perspective crop geometry.

Conventions (used by the renderer in sim/, the crops of the dataset and the edge runtime alike):
- Camera body frame: X forward, Y left, Z up (right-handed).
- Azimuth a (the paper's "yaw", degrees) is measured clockwise seen from above, from the
  panorama's forward direction; elevation e is positive up. The ray is
  (cos e cos a, -cos e sin a, sin e).
- Panorama of W x H pixels: the centre column is azimuth 0, azimuth grows to the right, row 0 is
  the zenith. Pixel centres: a = ((u + 0.5) / W - 0.5) * 360, e = (0.5 - (v + 0.5) / H) * 180.
- Perspective crop: OpenCV pinhole (x right, y down, z forward) with horizontal field of view
  `hfov_deg`, square pixels, principal point at the image centre; its boresight points at
  azimuth `yaw_deg` and elevation `pitch_deg`.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

# The crop spec and its rotation live in core (the bundle carries one); re-exported here.
from proteus_edge.core.crop import CropSpec, body_from_camera, focal_from_hfov  # noqa: F401

SIX_YAWS = (0, 60, 120, 180, 240, 300)


def pano_rays(width: int, height: int) -> np.ndarray:
    """Unit ray (body frame) through every pixel centre of a W x H panorama: [H, W, 3]."""
    a = np.radians((np.arange(width) + 0.5) / width * 360.0 - 180.0)
    e = np.radians(90.0 - (np.arange(height) + 0.5) / height * 180.0)
    a, e = np.meshgrid(a, e)
    return np.stack([np.cos(e) * np.cos(a), -np.cos(e) * np.sin(a), np.sin(e)], axis=-1)


def ray_to_pano_pixel(rays: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame rays [..., 3] -> continuous panorama pixel coordinates (u, v)."""
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    a = np.arctan2(-y, x)                                   # clockwise from forward
    e = np.arctan2(z, np.hypot(x, y))
    u = (a / (2 * np.pi) + 0.5) * width - 0.5
    v = (0.5 - e / np.pi) * height - 0.5
    return u, v


@functools.lru_cache(maxsize=64)
def crop_maps(spec: CropSpec, pano_width: int, pano_height: int) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap tables (fixed-point, fast) for `spec` from a pano of the given size; cached
    so the per-frame path only runs cv2.remap."""
    u, v = ray_to_pano_pixel(spec.camera_rays(), pano_width, pano_height)
    u = np.mod(u + 0.5, pano_width) - 0.5          # wrap across the seam
    # BORDER_WRAP is right across the azimuth seam but wrong at the poles (it would blend the
    # zenith row with the nadir row): rays within half a pixel of a pole take the pole row.
    v = np.clip(v, 0.0, pano_height - 1.0)
    return cv2.convertMaps(u.astype(np.float32), v.astype(np.float32), cv2.CV_16SC2)


def crop(pano: np.ndarray, spec: CropSpec) -> np.ndarray:
    """Cut the perspective view `spec` out of an equirectangular panorama."""
    h, w = pano.shape[:2]
    map1, map2 = crop_maps(spec, w, h)
    return cv2.remap(pano, map1, map2, interpolation=cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_WRAP)


def six_views(pano: np.ndarray, hfov_deg: float = 120.0, size: int = 320,
              yaws=SIX_YAWS) -> dict[int, np.ndarray]:
    """The paper's six-view set: yaw 0, 60, …, 300, 120° horizontal field of view."""
    return {int(y): crop(pano, CropSpec(float(y), 0.0, hfov_deg, size, size)) for y in yaws}

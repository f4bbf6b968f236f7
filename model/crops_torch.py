"""Perspective crops from equirectangular panoramas on tensors, with the SAME geometry as
calib/equirect.py (the maps come from `CropSpec.camera_rays` and `ray_to_pano_pixel`), so the
crops seen in training are the crops the edge computes with cv2.remap. Plus kornia
augmentation for stage-1 fine-tuning.

kornia's remap with pixel coordinates follows OpenCV's convention (pixel centres at integers);
the panorama seam is handled like cv2.BORDER_WRAP by padding one wrapped column on each side.
"""
from __future__ import annotations

import functools

import kornia.augmentation as K
from kornia.geometry.transform import remap
import numpy as np
import torch

from proteus_edge.calib.equirect import CropSpec, ray_to_pano_pixel


@functools.lru_cache(maxsize=128)
def crop_maps_float(spec: CropSpec, pano_width: int, pano_height: int) -> tuple[np.ndarray, np.ndarray]:
    """Float pixel maps (u, v) into the panorama, wrapped like calib.equirect.crop_maps."""
    u, v = ray_to_pano_pixel(spec.camera_rays(), pano_width, pano_height)
    u = np.mod(u + 0.5, pano_width) - 0.5
    return u.astype(np.float32), v.astype(np.float32)


def crop_batch(panos: torch.Tensor, specs: list[CropSpec]) -> torch.Tensor:
    """panos [N, C, H, W] float, one CropSpec per panorama -> crops [N, C, h, w] (bilinear)."""
    n, _, h, w = panos.shape
    padded = torch.cat([panos[..., -1:], panos, panos[..., :1]], dim=-1)   # wrap the seam
    maps = [crop_maps_float(s, w, h) for s in specs]
    map_x = torch.from_numpy(np.stack([m[0] for m in maps])) + 1.0        # +1: the pad column
    map_y = torch.from_numpy(np.stack([m[1] for m in maps]))
    return remap(padded, map_x.to(panos.dtype), map_y.to(panos.dtype), mode="bilinear",
                 padding_mode="border", align_corners=True, normalized_coordinates=False)


def augmenter(strength: float = 1.0, seed: int | None = None):
    """Training-time photometric + small geometric augmentation (kornia.augmentation)."""
    s = float(strength)
    return K.AugmentationSequential(
        K.ColorJitter(0.3 * s, 0.3 * s, 0.2 * s, 0.03 * s, p=0.9),
        K.RandomGaussianBlur((5, 5), (0.1, 1.5 * s + 0.1), p=0.4),
        K.RandomGaussianNoise(mean=0.0, std=0.03 * s, p=0.5),
        K.RandomRotation(degrees=5.0 * s, p=0.5),
        data_keys=["input"],
    )


def augment(images: torch.Tensor, strength: float = 1.0) -> torch.Tensor:
    """Augment a batch of 0..1 RGB images; output clamped back to 0..1."""
    with torch.no_grad():
        return augmenter(strength)(images).clamp(0.0, 1.0)

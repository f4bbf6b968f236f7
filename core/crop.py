"""One perspective view cut from a panorama: its boresight, field of view and size.

The conventions (body frame X forward, Y left, Z up; azimuth clockwise seen from above; OpenCV
camera axes) are those of calib/equirect.py, which cuts the views; the spec lives here because
the bundle (core/bundle.py) carries one and the runtime reads it without calib.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def focal_from_hfov(width: int, hfov_deg: float) -> float:
    return (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def body_from_camera(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """3x3 rotation taking OpenCV camera coordinates of a crop to body-frame coordinates."""
    # OpenCV camera axes expressed in the body frame for boresight at azimuth 0, elevation 0:
    # x (right) = -Y, y (down) = -Z, z (forward) = +X.
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = math.radians(pitch_deg)
    pitch = np.array([[math.cos(p), 0.0, -math.sin(p)], [0.0, 1.0, 0.0],
                      [math.sin(p), 0.0, math.cos(p)]])       # tilts forward toward +Z
    a = -math.radians(yaw_deg)                                  # clockwise azimuth
    yaw = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                    [0.0, 0.0, 1.0]])
    return yaw @ pitch @ base


@dataclass(frozen=True)
class CropSpec:
    """A perspective view cut from a panorama."""

    yaw_deg: float
    pitch_deg: float = 0.0
    hfov_deg: float = 120.0
    width: int = 320
    height: int = 320

    @property
    def focal(self) -> float:
        return focal_from_hfov(self.width, self.hfov_deg)

    def intrinsics(self) -> np.ndarray:
        """OpenCV camera matrix of the crop. OpenCV puts pixel centres at integer coordinates,
        so the image centre (the principal point) is at ((w - 1) / 2, (h - 1) / 2): this K
        with cv2.projectPoints gives exactly `project()`'s pixels."""
        f = self.focal
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    def camera_rays(self) -> np.ndarray:
        """Body-frame unit rays through every crop pixel centre: [h, w, 3]."""
        f = self.focal
        i = (np.arange(self.width) + 0.5 - self.width / 2.0) / f
        j = (np.arange(self.height) + 0.5 - self.height / 2.0) / f
        i, j = np.meshgrid(i, j)
        cam = np.stack([i, j, np.ones_like(i)], axis=-1)
        cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
        return cam @ body_from_camera(self.yaw_deg, self.pitch_deg).T

    def project(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Body-frame rays -> crop pixel (u, v) and a mask of rays in front of the camera."""
        cam = rays @ body_from_camera(self.yaw_deg, self.pitch_deg)   # inverse rotation
        front = cam[..., 2] > 1e-9
        z = np.where(front, cam[..., 2], 1.0)
        f = self.focal
        u = cam[..., 0] / z * f + self.width / 2.0 - 0.5
        v = cam[..., 1] / z * f + self.height / 2.0 - 0.5
        return u, v, front

"""The 360° camera: turns linear HDR radiance into the 8-bit image a real camera would record.

Stages, in the order light meets them: motion blur (yaw rotation smears the equirectangular
image horizontally; walking adds a little isotropic blur), bloom/glare around very bright
sources, auto exposure (log-average metering, limited gain, a per-run bias), imperfect auto
white balance, a stitching seam between the two fisheye halves, shot + read noise that grows
with gain, a filmic tone curve, sRGB encoding, and JPEG compression at the run's quality.
Every random choice comes from the frame's own Generator, so frames are reproducible alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SensorSettings:
    exposure_bias: float = 1.0       # multiplies the metered exposure
    max_gain: float = 8.0            # auto-exposure limit (dark scenes stay dark and noisy)
    exposure_time_s: float = 1 / 120
    read_noise: float = 0.002        # linear units at gain 1
    shot_noise: float = 0.0004
    wb_error: tuple = (1.0, 1.0, 1.0)   # residual white-balance error of the camera
    wb_strength: float = 0.6         # how much of a colour cast auto-WB removes
    seam_gain: float = 1.03          # brightness mismatch of the rear lens
    bloom: float = 0.12
    jpeg_quality: int = 88


def _wrap_blur_h(img: np.ndarray, k: int) -> np.ndarray:
    """Horizontal box blur that wraps around the 360° seam."""
    if k <= 1:
        return img
    pad = k
    ext = np.concatenate([img[:, -pad:], img, img[:, :pad]], axis=1)
    out = cv2.blur(ext, (k, 1), borderType=cv2.BORDER_REPLICATE)
    return out[:, pad:-pad]


def _bloom(img: np.ndarray, strength: float) -> np.ndarray:
    h, w = img.shape[:2]
    bright = np.maximum(img - 1.0, 0.0)
    if strength <= 0 or not bright.any():
        return img
    small = cv2.resize(bright, (max(8, w // 8), max(4, h // 8)), interpolation=cv2.INTER_AREA)
    glow = cv2.GaussianBlur(small, (0, 0), sigmaX=max(1.0, w / 400.0))
    wide = cv2.GaussianBlur(small, (0, 0), sigmaX=max(2.0, w / 90.0))
    glow = cv2.resize(glow * 0.6 + wide * 0.4, (w, h), interpolation=cv2.INTER_LINEAR)
    glow *= strength
    glow *= 8.0
    img += glow                            # in place: the caller owns img
    return img


def _filmic(x: np.ndarray) -> np.ndarray:
    # ACES-like curve (Narkowicz): soft shoulder so bright lamps and the sky roll off
    return np.clip((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)


def _srgb(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def expose(hdr: np.ndarray, s: SensorSettings, rng: np.random.Generator,
           yaw_rate_dps: float = 0.0, speed_mps: float = 0.0) -> np.ndarray:
    """Linear HDR [H, W, 3] RGB -> 8-bit BGR camera image."""
    h, w = hdr.shape[:2]
    img = hdr.astype(np.float32, copy=True)
    # motion blur during the exposure
    k = int(round(abs(yaw_rate_dps) * s.exposure_time_s * w / 360.0))
    img = _wrap_blur_h(img, min(k, w // 16))
    walk_px = speed_mps * s.exposure_time_s / 2.0 * w / (2 * np.pi)   # ~2 m to the scene
    if walk_px > 0.6:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=walk_px * 0.5)
    # auto exposure on the log-average luminance (mid-grey 0.18), limited gain
    sub = img[::4, ::4]                    # metering reads every 4th pixel
    lum = 0.2126 * sub[..., 0] + 0.7152 * sub[..., 1] + 0.0722 * sub[..., 2]
    key = float(np.exp(np.mean(np.log(lum + 1e-4))))
    gain = min(s.max_gain, 0.18 / max(key, 1e-6)) * s.exposure_bias
    img *= gain
    img = _bloom(img, s.bloom)
    # auto white balance (grey world, partial) and the camera's residual error
    mean = img[::4, ::4].reshape(-1, 3).mean(0) + 1e-6
    grey = mean.mean() / mean
    wb = (1.0 - s.wb_strength) + s.wb_strength * grey
    img *= (wb * np.asarray(s.wb_error, np.float32)).astype(np.float32)
    # stitching seam: the rear lens (|azimuth| > 90°) is a little brighter or darker
    cols = (np.arange(w) + 0.5) / w * 360.0 - 180.0
    rear = np.clip((np.abs(cols) - 85.0) / 10.0, 0.0, 1.0).astype(np.float32)
    img *= (1.0 + (s.seam_gain - 1.0) * rear)[None, :, None]
    # sensor noise (in linear units after gain: worse at high gain), in place:
    # img += N(0, 1) * sqrt(max(img, 0) * shot * gain + (read * gain)^2)
    sigma = np.maximum(img, 0.0)
    sigma *= s.shot_noise
    sigma *= gain
    sigma += (s.read_noise * gain) ** 2
    np.sqrt(sigma, out=sigma)
    noise = rng.standard_normal(img.shape, dtype=np.float32)
    noise *= sigma
    img += noise
    # filmic curve + sRGB encoding through one lookup table (the curve saturates at x = 16):
    # index min(max(img, 0) * scale, size - 1), channels reversed to BGR
    np.maximum(img, 0.0, out=img)
    img *= np.float32(_LUT_SCALE)
    np.minimum(img, _LUT_SIZE - 1, out=img)
    idx = img[..., ::-1].astype(np.int32)
    return _TONE_LUT[idx]


_LUT_SIZE = 1 << 16
_LUT_SCALE = (_LUT_SIZE - 1) / 16.0
_TONE_LUT = (np.clip(_srgb(_filmic(np.arange(_LUT_SIZE) / _LUT_SCALE)), 0.0, 1.0) * 255.0 + 0.5
             ).astype(np.uint8)


def jpeg(img_bgr: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()

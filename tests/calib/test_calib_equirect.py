"""Panorama <-> crop geometry checked against analytic 3D points, not just shapes.

The expected pixels are computed here independently of calib/equirect.py: azimuth/elevation by
hand for the panorama, and a look-at camera (boresight, right, down vectors) + the pinhole
formula / cv2.projectPoints for the crops.
"""
import math

import cv2
import numpy as np
import pytest

from proteus_edge.calib.equirect import (SIX_YAWS, CropSpec, crop, crop_maps, pano_rays,
                                         ray_to_pano_pixel, six_views)

PANO_W, PANO_H = 1024, 512


def direction(az_deg, el_deg):
    """Body frame X forward, Y left, Z up; azimuth clockwise seen from above."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(e) * math.cos(a), -math.cos(e) * math.sin(a), math.sin(e)])


def look_at(yaw_deg, pitch_deg):
    """Rows: the crop camera's right, down and forward axes in the body frame."""
    forward = direction(yaw_deg, pitch_deg)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def expected_crop_pixel(point, spec):
    """Pinhole projection with the crop's intrinsics: OpenCV pixel centres at integers."""
    cam = look_at(spec.yaw_deg, spec.pitch_deg) @ point
    uv, _ = cv2.projectPoints(cam.reshape(1, 1, 3), np.zeros(3), np.zeros(3),
                              spec.intrinsics(), None)
    # the same thing written out, so a wrong K cannot hide a wrong crop
    f = (spec.width / 2) / math.tan(math.radians(spec.hfov_deg) / 2)
    by_hand = (f * cam[0] / cam[2] + (spec.width - 1) / 2, f * cam[1] / cam[2] + (spec.height - 1) / 2)
    np.testing.assert_allclose(uv.ravel(), by_hand, atol=1e-6)
    return np.array(by_hand)


def marker_pano(direction_body, sigma_deg, width=PANO_W, height=PANO_H):
    """A panorama that is dark except for a small round (in angle) Gaussian dot."""
    cosang = np.clip(pano_rays(width, height) @ direction_body, -1.0, 1.0)
    ang = np.degrees(np.arccos(cosang))
    return (250.0 * np.exp(-0.5 * (ang / sigma_deg) ** 2)).astype(np.float32)


def peak(image):
    """Sub-pixel peak of a Gaussian blob: argmax refined by a parabola through log intensity."""
    img = np.log(np.maximum(image.astype(np.float64), 1e-6))
    v, u = np.unravel_index(np.argmax(img), img.shape)
    assert 0 < u < img.shape[1] - 1 and 0 < v < img.shape[0] - 1, "marker on the crop border"

    def refine(m, c, p):
        return 0.5 * (m - p) / (m - 2 * c + p)

    return np.array([u + refine(img[v, u - 1], img[v, u], img[v, u + 1]),
                     v + refine(img[v - 1, u], img[v, u], img[v + 1, u])])


def test_pano_pixel_of_analytic_points():
    W, H = 2048, 1024
    cases = [  # 3D point in the body frame, azimuth and elevation worked out by hand
        ((3.0, -3.0, 0.0), 45.0, 0.0),            # front-right, on the horizon
        ((0.0, 2.0, 0.0), -90.0, 0.0),            # to the left
        ((2.0, 0.0, 2.0), 0.0, 45.0),             # ahead, 45 deg up
        ((-1.0, -1.0, -math.sqrt(2)), 135.0, -45.0),
        ((0.5, 0.0, -7.0), 0.0, -math.degrees(math.atan(7 / 0.5))),
    ]
    for point, az, el in cases:
        u, v = ray_to_pano_pixel(np.array(point), W, H)
        assert u == pytest.approx((az / 360 + 0.5) * W - 0.5, abs=1e-6)
        assert v == pytest.approx((0.5 - el / 180) * H - 0.5, abs=1e-6)
    # straight behind is the left/right edge of the panorama (the seam)
    u, _ = ray_to_pano_pixel(np.array([-1.0, 1e-12, 0.0]), W, H)
    assert u == pytest.approx(-0.5, abs=1e-6)
    u, _ = ray_to_pano_pixel(np.array([-1.0, -1e-12, 0.0]), W, H)
    assert u == pytest.approx(W - 0.5, abs=1e-6)
    # pano_rays and ray_to_pano_pixel are inverses at every pixel centre
    u, v = ray_to_pano_pixel(pano_rays(W, H), W, H)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    assert np.abs(u - uu).max() < 1e-6 and np.abs(v - vv).max() < 1e-6


CASES = [
    # yaw, pitch, hfov, width, height, marker (azimuth, elevation) relative to the boresight
    (0.0, 0.0, 120.0, 320, 320, (20.0, 8.0)),
    (60.0, 0.0, 120.0, 320, 320, (-35.0, -20.0)),
    (180.0, 0.0, 120.0, 320, 320, (-12.0, 5.0)),     # the crop straddles the pano seam ...
    (180.0, 0.0, 120.0, 320, 320, (15.0, -10.0)),    # ... markers on both sides of it
    (180.0, 0.0, 90.0, 321, 241, (0.0, 0.0)),        # marker exactly on the seam
    (300.0, 0.0, 90.0, 640, 360, (30.0, 12.0)),
    (237.5, 25.0, 60.0, 200, 300, (-10.0, 9.0)),     # pitched up, portrait
    (10.0, -40.0, 120.0, 320, 320, (25.0, -15.0)),   # pitched down
    (170.0, 60.0, 100.0, 256, 256, (30.0, 10.0)),    # steep pitch across the seam
]


@pytest.mark.parametrize("yaw, pitch, hfov, w, h, offset", CASES)
def test_marker_lands_on_predicted_pixel(yaw, pitch, hfov, w, h, offset):
    spec = CropSpec(yaw, pitch, hfov, w, h)
    az, el = yaw + offset[0], pitch + offset[1]
    point = 4.5 * direction(az, el)                  # a 3D point 4.5 m away
    # sigma: a few pixels both in the pano and in the crop
    sigma = max(2.5 * 360.0 / PANO_W, 2.0 * math.degrees(1.0 / spec.focal))
    pano = marker_pano(point / np.linalg.norm(point), sigma)

    # the panorama: the dot is where the azimuth/elevation say (mod the seam)
    expected_u = ((az + 180) % 360 / 360) * PANO_W - 0.5
    shift = PANO_W // 2 - int(round(expected_u))           # roll the dot to the middle so a
    pu, pv = peak(np.roll(pano, shift, axis=1))            # dot on the seam is not split
    assert abs(pu - (expected_u + shift)) < 0.3 and abs(pv - ((0.5 - el / 180) * PANO_H - 0.5)) < 0.3

    # the crop: the dot is where the pinhole projection says
    view = crop(pano, spec)
    assert view.shape == (h, w)
    expected = expected_crop_pixel(point, spec)
    found = peak(view)
    assert np.linalg.norm(found - expected) < 1.0, (found, expected)
    u, v, front = spec.project(point)
    assert front and np.allclose([u, v], expected, atol=1e-6)


@pytest.mark.parametrize("spec", [CropSpec(0.0), CropSpec(180.0, 0.0, 120.0, 320, 240),
                                  CropSpec(135.0, -65.0, 90.0, 200, 200),
                                  CropSpec(200.0, 90.0, 120.0, 160, 160)],
                         ids=str)
def test_every_crop_pixel_sees_its_ray(spec):
    """A panorama whose 'colour' is the ray direction: each crop pixel must read the ray of the
    pinhole model, including across the seam and over the zenith."""
    pano = pano_rays(PANO_W, PANO_H).astype(np.float32)
    got = crop(pano, spec).astype(np.float64)
    got /= np.linalg.norm(got, axis=-1, keepdims=True)
    uu, vv = np.meshgrid(np.arange(spec.width), np.arange(spec.height))
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1).astype(np.float64)
    cam = pix @ np.linalg.inv(spec.intrinsics()).T
    want = cam @ look_at(spec.yaw_deg, spec.pitch_deg)         # camera -> body
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    err = np.degrees(np.arccos(np.clip((got * want).sum(-1), -1, 1)))
    # well under one crop pixel (pixel pitch is smallest at the centre: 1/f rad)
    assert err.max() < 0.25 * math.degrees(1.0 / spec.focal), err.max()


def test_zenith_is_not_blended_with_nadir():
    """Looking straight up, the centre pixel sits on the pole row; it must not wrap vertically
    into the bottom row of the panorama."""
    pano = np.zeros((PANO_H, PANO_W), np.uint8)
    pano[: PANO_H // 2] = 255                        # sky white, floor black
    up = crop(pano, CropSpec(0.0, 90.0, 90.0, 161, 161))
    assert up.min() == 255
    down = crop(pano, CropSpec(0.0, -90.0, 90.0, 161, 161))
    assert down.max() == 0


def test_pitch_tilts_the_view_up():
    spec = CropSpec(30.0, 20.0, 90.0, 320, 240)
    rays = spec.camera_rays()
    el = np.degrees(np.arcsin(rays[..., 2]))
    assert np.all(np.diff(el[:, spec.width // 2]) < 0)           # top row looks highest
    # the horizon (elevation 0) straight ahead in azimuth runs below the centre row
    u, v, front = spec.project(direction(30.0, 0.0))
    f = spec.focal
    assert front and v == pytest.approx((spec.height - 1) / 2 + f * math.tan(math.radians(20)))
    # and a point at the boresight elevation is at the centre
    u, v, _ = spec.project(direction(30.0, 20.0))
    assert (u, v) == pytest.approx(((spec.width - 1) / 2, (spec.height - 1) / 2))


def test_six_views_yaws_overlap_and_content():
    assert SIX_YAWS == (0, 60, 120, 180, 240, 300)
    pano = pano_rays(512, 256).astype(np.float32)
    views = six_views(pano, size=96)
    assert list(views) == [0, 60, 120, 180, 240, 300]
    for yaw, view in views.items():
        assert view.shape == (96, 96, 3)
        np.testing.assert_array_equal(view, crop(pano, CropSpec(float(yaw), 0.0, 120.0, 96, 96)))
        centre = view[47:49, 47:49].mean(axis=(0, 1))          # the four pixels around the centre
        az = math.degrees(math.atan2(-centre[1], centre[0])) % 360
        assert min(abs(az - yaw), 360 - abs(az - yaw)) < 0.5
    # adjacent views (60 deg apart, 120 deg wide) overlap by about half
    a, b = CropSpec(0.0), CropSpec(60.0)
    u, v, front = a.project(b.camera_rays())
    inside = front & (u > -0.5) & (u < a.width - 0.5) & (v > -0.5) & (v < a.height - 0.5)
    assert 0.4 < inside.mean() < 0.55
    row = inside[a.height // 2]
    assert row.mean() == pytest.approx(0.5, abs=0.01)           # exactly half along the horizon
    # the two views 120 deg apart only touch
    u, v, front = a.project(CropSpec(120.0).camera_rays())
    assert (front & (u > -0.5) & (u < a.width - 0.5)).mean() < 0.01


def test_crop_maps_are_cached():
    spec = CropSpec(60.0, 0.0, 120.0, 64, 64)
    first = crop_maps(spec, 256, 128)
    assert crop_maps(CropSpec(60, 0, 120, 64, 64), 256, 128) is first   # equal spec, same tables
    assert crop_maps(spec, 512, 256) is not first                      # other pano size
    assert crop_maps(CropSpec(61.0, 0.0, 120.0, 64, 64), 256, 128) is not first
    hits = crop_maps.cache_info().hits
    crop(np.zeros((128, 256), np.uint8), spec)
    assert crop_maps.cache_info().hits == hits + 1
    assert first[0].dtype == np.int16 and first[0].shape == (64, 64, 2)  # fixed-point maps

"""Camera calibration on checkerboards rendered from known intrinsics, calib.yaml, and the
camera -> map-crop remap.

Rendering is exact per pixel: each (super-sampled) pixel is back-projected through the TRUE model
with OpenCV's own undistortPoints, the ray is intersected with the board plane and coloured by
square parity. Nothing here uses calib/camera.py to make its ground truth.
"""
import importlib.util
import json
import math

import cv2
import numpy as np
import pytest

from proteus_edge.calib.camera import (CameraModel, board_points, calibrate, load_calib,
                                       parse_board, undistort_to_crop)
from proteus_edge.calib.equirect import CropSpec
from proteus_edge.calib.shipframe import ShipFrame
from proteus_edge.cli import main
from proteus_edge.core.errors import UserError

W, H = 640, 480
BOARD = (9, 6)
SQUARE = 0.04
TRUE = {
    "pinhole": CameraModel("pinhole", W, H, [[600.0, 0, 322.5], [0, 603.0, 236.8], [0, 0, 1]],
                           [-0.28, 0.09, 0.0008, -0.0005, 0.0]),
    "fisheye": CameraModel("fisheye", W, H, [[300.0, 0, 318.2], [0, 300.0, 243.4], [0, 0, 1]],
                           [0.06, -0.03, 0.01, -0.002]),
}
CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def back_project(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] -> camera-frame rays [N, 3] through the true model (OpenCV's inverse)."""
    pts = uv.reshape(-1, 1, 2).astype(np.float64)
    if cam.model == "pinhole":
        xy = cv2.undistortPoints(pts, cam.K, cam.dist, criteria=CRITERIA)
    else:
        xy = cv2.fisheye.undistortPoints(pts, cam.K, cam.dist, criteria=CRITERIA)
    xy = xy.reshape(-1, 2)
    return np.hstack([xy, np.ones((len(xy), 1))])


def forward(cam: CameraModel, points: np.ndarray) -> np.ndarray:
    pts = points.reshape(-1, 1, 3).astype(np.float64)
    if cam.model == "pinhole":
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    else:
        uv, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    return uv.reshape(-1, 2)


def pixel_grid(ss):
    """Sample positions of ss x ss sub-pixels (OpenCV: pixel centres at integers)."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(W)[:, None] + off[None, :]).ravel()
    v = (np.arange(H)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=-1)


_RAYS = {}


def subpixel_rays(cam, ss):
    """Rays of every sub-pixel; they do not depend on the board pose, so computed once."""
    if (cam.model, ss) not in _RAYS:
        uv = pixel_grid(ss)
        rays = back_project(cam, uv)
        # guard: the back-projection really inverts the true model here
        check = slice(None, None, 997)
        assert np.abs(forward(cam, rays[check]) - uv[check]).max() < 1e-3
        _RAYS[cam.model, ss] = rays
    return _RAYS[cam.model, ss]


def render_board(cam, rvec, tvec, ss=3, seed=0):
    """A checkerboard image of `cam` with the board at pose (rvec, tvec) (board -> camera)."""
    rays = subpixel_rays(cam, ss)
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    t = np.asarray(tvec, dtype=np.float64)
    # ray directions in the board frame (R^T d), written out: a BLAS matmul with 3 columns is
    # needlessly slow on 2.7 M rows
    d_b = [rays[:, 0] * R[0, c] + rays[:, 1] * R[1, c] + rays[:, 2] * R[2, c] for c in range(3)]
    o_b = -R.T @ t                          # camera centre in the board frame
    s = -o_b[2] / d_b[2]                    # hit the plane z_b = 0
    X = o_b[0] + s * d_b[0]
    Y = o_b[1] + s * d_b[1]
    cols, rows = BOARD
    i, j = np.floor(X / SQUARE), np.floor(Y / SQUARE)
    on_squares = (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1) & (s > 0)
    on_margin = (X > -2 * SQUARE) & (X < (cols + 1) * SQUARE) & (Y > -2 * SQUARE) & \
        (Y < (rows + 1) * SQUARE) & (s > 0)
    value = np.full(len(rays), 110.0)                                   # background
    value[on_margin] = 235.0                                          # white border
    value[on_squares & ((i + j) % 2 == 0)] = 25.0                     # black squares
    img = value.reshape(H, ss, W, ss).mean(axis=(1, 3))
    img += np.random.default_rng(seed).normal(0, 1.5, img.shape)     # a little sensor noise
    return np.clip(img, 0, 255).astype(np.uint8)


def board_poses(cam, n=12):
    """Board poses that put the board at different places and tilts, fully in view."""
    centre = board_points(BOARD, SQUARE).mean(axis=0)
    targets = [(0.5, 0.5), (0.25, 0.28), (0.75, 0.3), (0.28, 0.72), (0.72, 0.7), (0.5, 0.3),
               (0.5, 0.72), (0.3, 0.5), (0.7, 0.5), (0.42, 0.45), (0.6, 0.58), (0.35, 0.62)]
    tilts = [(0, 0, 0), (25, -20, 5), (-20, 25, -10), (30, 15, 20), (-15, -30, 0), (35, 0, -5),
             (-30, 5, 8), (10, 35, 0), (0, -35, -15), (20, 20, 30), (-25, -15, -25), (15, -25, 12)]
    distance = 0.75 if cam.model == "pinhole" else 0.42
    poses = []
    for (tx, ty), (ax, ay, az) in zip(targets[:n], tilts[:n]):
        R = cv2.Rodrigues(np.radians([ax, 0, 0]))[0] @ cv2.Rodrigues(np.radians([0, ay, 0]))[0] \
            @ cv2.Rodrigues(np.radians([0, 0, az]))[0]
        ray = back_project(cam, np.array([[tx * W, ty * H]]))[0]
        ray /= np.linalg.norm(ray)
        for step in range(12):              # back off until the board (and border) is in view
            t = distance * 1.08 ** step * ray - R @ centre
            corners = forward(cam, board_points(BOARD, SQUARE) @ R.T + t)
            if corners.min() > 30 and corners[:, 0].max() < W - 30 and corners[:, 1].max() < H - 30:
                break
        else:
            raise AssertionError(f"pose {tx, ty} does not fit in the image")
        poses.append((cv2.Rodrigues(R)[0].ravel(), t))
    return poses


@pytest.fixture(scope="module")
def board_images():
    return {model: [render_board(cam, r, t, seed=k) for k, (r, t) in enumerate(board_poses(cam))]
            for model, cam in TRUE.items()}


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_calibration_recovers_known_intrinsics(board_images, model):
    true = TRUE[model]
    result = calibrate(board_images[model], BOARD, SQUARE, model=model, mount_yaw_deg=90.0)
    cam = result.camera
    assert len(result.found) == len(board_images[model]) and not result.missed
    assert cam.model == model and (cam.width, cam.height) == (W, H)
    fx, fy = cam.focal_px
    assert fx == pytest.approx(true.K[0, 0], rel=0.01)
    assert fy == pytest.approx(true.K[1, 1], rel=0.01)
    assert abs(cam.K[0, 2] - true.K[0, 2]) < 3 and abs(cam.K[1, 2] - true.K[1, 2]) < 3
    assert cam.reprojection_error_px < 0.2
    assert max(result.per_image_error_px.values()) < 0.3
    assert cam.mount_yaw_deg == 90.0
    # the whole model, not only the focal length: rays over the field the boards covered project
    # to within a pixel of the truth
    grid = np.stack(np.meshgrid(np.linspace(60, W - 60, 12), np.linspace(50, H - 50, 9)),
                    axis=-1).reshape(-1, 2)
    uv, ok = cam.project(back_project(true, grid))
    # a small shift of the principal point trades against the board rotations (a gauge of
    # narrow-angle calibration), so compare the distortion shape and bound the shift separately
    shift = (uv - grid).mean(axis=0)
    assert ok.all() and np.abs(shift).max() < 3.0
    assert np.abs(uv - grid - shift).max() < 0.5


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_project_matches_opencv(model):
    cam = TRUE[model]
    rng = np.random.default_rng(3)
    pts = np.hstack([rng.uniform(-0.6, 0.6, (200, 2)), rng.uniform(0.8, 2.0, (200, 1))])
    uv, ok = cam.project(pts)
    np.testing.assert_allclose(uv, forward(cam, pts), atol=1e-6)
    inside = (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
    np.testing.assert_array_equal(ok, inside)
    assert not cam.project(np.array([0.1, 0.0, -1.0]))[1]            # behind a pinhole lens


def test_far_off_rays_do_not_fold_into_the_image():
    """A barrel polynomial without a k2 term turns back at large radii: a ray 60 deg off axis,
    far outside this ~56 deg camera, would land inside the image. It must count as not seen."""
    cam = CameraModel("pinhole", W, H, TRUE["pinhole"].K, [-0.28, 0.0, 0.0, 0.0, 0.0])
    point = np.array([[1.7, 0.0, 1.0]])
    folded = forward(cam, point)[0]
    assert 0 < folded[0] < W                                  # OpenCV alone folds it in
    uv, ok = cam.project(point)
    np.testing.assert_allclose(uv[0], folded, atol=1e-6)
    assert not ok[0]
    # while rays up to the image corners stay valid
    corners = back_project(cam, np.array([[0.0, 0.0], [W - 1.0, H - 1.0]]))
    assert cam.project(corners)[1].all()


def angular_dot_image(cam, cam_to_body, direction_body, sigma_deg):
    """A camera image, black except for a round (in angle) dot at a body-frame direction."""
    rays = back_project(cam, pixel_grid(1))
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    body = rays @ cam_to_body.T
    ang = np.degrees(np.arccos(np.clip(body @ direction_body, -1, 1)))
    return (250 * np.exp(-0.5 * (ang / sigma_deg) ** 2)).reshape(H, W).astype(np.float32)


def direction(az_deg, el_deg):
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(e) * math.cos(a), -math.cos(e) * math.sin(a), math.sin(e)])


def look_at(yaw_deg, pitch_deg):
    """Rows: camera right, down, forward in the body frame (independent of calib/)."""
    f = direction(yaw_deg, pitch_deg)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    return np.stack([r, np.cross(f, r), f])


def peak(img):
    img = np.log(np.maximum(img.astype(np.float64), 1e-6))
    v, u = np.unravel_index(np.argmax(img), img.shape)

    def refine(m, c, p):
        return 0.5 * (m - p) / (m - 2 * c + p)

    return np.array([u + refine(img[v, u - 1], img[v, u], img[v, u + 1]),
                     v + refine(img[v - 1, u], img[v, u], img[v + 1, u])])


@pytest.mark.parametrize("model, yaw, pitch, spec, offsets", [
    ("pinhole", 40.0, -10.0, CropSpec(0.0, 0.0, 90.0, 320, 240), [(8, 4), (-15, -6), (0, 12)]),
    ("fisheye", 300.0, 15.0, CropSpec(0.0, 0.0, 120.0, 320, 320), [(40, 0), (-45, -20), (5, 30)]),
])
def test_undistort_to_crop_puts_a_3d_point_on_its_crop_pixel(model, yaw, pitch, spec, offsets):
    cam = TRUE[model]
    mounted = CameraModel(cam.model, W, H, cam.K, cam.dist, None, yaw, pitch)
    cc = undistort_to_crop(mounted, spec)
    assert cc.spec.yaw_deg == yaw and cc.spec.pitch_deg == spec.pitch_deg   # levelled, mount azimuth
    assert (cc.spec.hfov_deg, cc.spec.width, cc.spec.height) == (spec.hfov_deg, spec.width, spec.height)
    f = cc.spec.focal
    for d_az, d_el in offsets:
        point = 3.0 * direction(yaw + d_az, d_el)           # a 3D point 3 m from the robot
        sigma = 2.0 * math.degrees(1.0 / min(f, cam.K[0, 0]))
        image = angular_dot_image(cam, look_at(yaw, pitch).T, point / 3.0, sigma)
        view = cc.apply(image)
        # the predicted crop pixel: pinhole with the crop's intrinsics, level, at the mount yaw
        c = look_at(yaw, spec.pitch_deg) @ point
        expected = np.array([f * c[0] / c[2] + (spec.width - 1) / 2,
                             f * c[1] / c[2] + (spec.height - 1) / 2])
        assert np.linalg.norm(peak(view) - expected) < 1.0, (d_az, d_el, peak(view), expected)
    # crop pixels outside what the camera sees stay black and are flagged
    assert 0.0 < cc.coverage <= 1.0
    full = cc.apply(np.full((H, W), 200, np.uint8))
    assert np.all(full[~cc.valid] == 0)
    inner = cv2.erode(cc.valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert inner.any() and np.all(full[inner] == 200)
    if model == "pinhole":                   # a ~56 deg camera cannot fill a 90 deg crop
        assert cc.coverage < 0.7 and not cc.valid[spec.height // 2, 0]
    with pytest.raises(UserError, match="calibration is for 640x480"):
        cc.apply(np.zeros((240, 320), np.uint8))


def test_calib_yaml_round_trip(tmp_path):
    cam = CameraModel("fisheye", W, H, TRUE["fisheye"].K, TRUE["fisheye"].dist, 0.123, 270.0, -5.0)
    ship = ShipFrame(cad_units_per_metre=100.0).fit_norm([[0, -80], [40, 80]])
    path = cam.save_yaml(tmp_path / "calib.yaml", ship_frame=ship)
    back = CameraModel.load_yaml(path)
    assert back.to_dict() == cam.to_dict()
    cam2, ship2 = load_calib(path)
    assert ship2 == ship and cam2.mount_pitch_deg == -5.0
    # without a ship frame
    TRUE["pinhole"].save_yaml(tmp_path / "p.yaml")
    cam3, ship3 = load_calib(tmp_path / "p.yaml")
    assert ship3 is None and cam3.to_dict() == TRUE["pinhole"].to_dict()


@pytest.mark.parametrize("text, message", [
    ("camera: [1, 2", "not valid YAML at line"),
    ("hello: 1\n", "no 'camera:' section"),
    ("format: other/9\ncamera: {}\n", "unsupported format"),
    ("camera: {model: pinhole, width: 640, height: 480, K: [[1,0,0],[0,1,0],[0,0,1]]}\n",
     "missing field 'dist'"),
    ("camera: {model: kodak, width: 640, height: 480, K: [], dist: []}\n", "model must be one of"),
    ("camera: {model: pinhole, width: -1, height: 480, K: [], dist: []}\n", "positive integers"),
    ("camera: {model: pinhole, width: 640, height: 480, K: [[1,0],[0,1]], dist: [0,0,0,0]}\n",
     "K must be a 3x3"),
    ("camera: {model: fisheye, width: 640, height: 480, K: [[1,0,0],[0,1,0],[0,0,1]], "
     "dist: [0,0,0,0,0]}\n", "needs 4 coefficients"),
    ("camera: {model: pinhole, width: 640, height: 480, K: [[1,0,0],[0,1,0],[0,0,1]], "
     "dist: [0,0,a,0]}\n", "dist must be"),
    ("camera: {model: pinhole, width: 640, height: 480, K: [[1,0,0],[0,1,0],[0,0,1]], "
     "dist: [0,0,0,0], mount_pitch_deg: 120}\n", "mount_pitch_deg must be within"),
    ("camera: {model: pinhole, width: 640, height: 480, K: [[1,0,0],[0,1,0],[0,0,1]], "
     "dist: [0,0,0,0], socket: 1}\n", "socket must be a string"),
    ("camera: {model: pinhole, width: 640, height: 480, K: [[1,0,0],[0,1,0],[0,0,1]], "
     "dist: [0,0,0,0]}\nship_frame: {cad: {units_per_metre: 0}}\n", "cad_units_per_metre"),
])
def test_malformed_calib_yaml(tmp_path, text, message):
    path = tmp_path / "calib.yaml"
    path.write_text(text)
    with pytest.raises(UserError, match=message) as err:
        CameraModel.load_yaml(path)
    assert "calib.yaml" in str(err.value)


def test_missing_calib_yaml(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        load_calib(tmp_path / "calib.yaml")


def test_parse_board():
    assert parse_board("9x6") == (9, 6) and parse_board("7X5") == (7, 5)
    for bad in ("9", "9x", "axb", "1x6", "9x6x2", ""):
        with pytest.raises(UserError, match="COLSxROWS"):
            parse_board(bad)


def test_cli_camera_round_trip_and_errors(tmp_path, board_images, capsys, monkeypatch):
    monkeypatch.setenv("PROTEUS_NO_PROGRESS", "1")
    images = tmp_path / "imgs"
    images.mkdir()
    for k, img in enumerate(board_images["pinhole"]):
        cv2.imwrite(str(images / f"board_{k:02d}.png"), img)
    cv2.imwrite(str(images / "no_board.png"), np.full((H, W), 128, np.uint8))
    (images / "notes.txt").write_text("not an image, ignored")
    out, report = tmp_path / "calib.yaml", tmp_path / "report.json"
    rc = main(["calib", "camera", "--images", str(images), "--board", "9x6", "--square", "0.04",
               "--mount-yaw", "180", "--out", str(out), "--json", str(report)])
    assert rc == 0
    assert "board found in 12 of 13 images" in capsys.readouterr().out
    cam = CameraModel.load_yaml(out)
    assert cam.model == "pinhole" and cam.mount_yaw_deg == 180.0
    assert cam.K[0, 0] == pytest.approx(600.0, rel=0.01)
    rep = json.loads(report.read_text())
    assert rep["boards_found"] == 12 and rep["missed"] == ["no_board.png"]
    assert rep["camera"]["K"] == cam.to_dict()["K"]

    def fails(argv, message):
        assert main(argv) == 2
        assert message in capsys.readouterr().err

    base = ["calib", "camera", "--square", "0.04", "--out", str(tmp_path / "x.yaml")]
    empty = tmp_path / "empty"
    empty.mkdir()
    fails(base + ["--images", str(empty), "--board", "9x6"], "no images (")
    fails(base + ["--images", str(tmp_path / "nope"), "--board", "9x6"], "is not a directory")
    fails(base + ["--images", str(images), "--board", "9by6"], "COLSxROWS")
    fails(base + ["--images", str(images), "--board", "10x7"], "no 10x7 board found in any of the 13")
    assert not (tmp_path / "x.yaml").exists()                      # nothing half-written


def test_cli_crop_and_undistort(tmp_path, capsys):
    from proteus_edge.calib.equirect import crop, pano_rays

    pano = ((pano_rays(512, 256) + 1) * 127.5).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "pano.png"), pano)
    assert main(["calib", "crop", "--pano", str(tmp_path / "pano.png"), "--yaw", "180",
                 "--size", "160x120", "--out", str(tmp_path / "crop.png")]) == 0
    got = cv2.imread(str(tmp_path / "crop.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(got, crop(pano, CropSpec(180.0, 0.0, 120.0, 160, 120)))
    # a camera image through calib.yaml into the map geometry
    TRUE["pinhole"].save_yaml(tmp_path / "calib.yaml")
    cv2.imwrite(str(tmp_path / "cam.png"), np.full((H, W, 3), 90, np.uint8))
    assert main(["calib", "undistort", "--calib", str(tmp_path / "calib.yaml"), "--image",
                 str(tmp_path / "cam.png"), "--hfov", "60", "--size", "200", "--out",
                 str(tmp_path / "u.png")]) == 0
    u = cv2.imread(str(tmp_path / "u.png"))
    assert u.shape == (200, 200, 3) and u[100, 100].tolist() == [90, 90, 90]
    assert main(["calib", "crop", "--pano", str(tmp_path / "missing.jpg"), "--yaw", "0",
                 "--out", str(tmp_path / "c.jpg")]) == 2
    assert "cannot read" in capsys.readouterr().err


# -- an OAK's factory calibration -------------------------------------------------------------
def _factory_calibration(dai, cam: CameraModel):
    """A dai.CalibrationHandler holding `cam` as an OAK's EEPROM does: at the sensor's full
    resolution (here twice the image size, scaled by depthai's convention, K x 2), the 14
    perspective coefficients (or fisheye's 4), the model."""
    handler = dai.CalibrationHandler()
    socket = dai.CameraBoardSocket.CAM_A
    full = cam.K.copy()
    full[:2] *= 2.0
    handler.setCameraIntrinsics(socket, full.tolist(), 2 * cam.width, 2 * cam.height)
    if cam.model == "pinhole":
        handler.setDistortionCoefficients(socket, list(np.pad(cam.dist, (0, 14 - len(cam.dist)))))
        handler.setCameraType(socket, dai.CameraModel.Perspective)
    else:
        handler.setDistortionCoefficients(socket, list(cam.dist))
        handler.setCameraType(socket, dai.CameraModel.Fisheye)
    return handler


def _sampled(cc) -> np.ndarray:
    """The camera pixel each crop pixel samples, from the crop's remap tables."""
    u, v = cv2.convertMaps(cc.map1, cc.map2, cv2.CV_32FC1)
    return np.stack([u, v], axis=-1).astype(np.float64)


def _crop_offset(a, b) -> np.ndarray:
    """How far (in crop pixels) each crop pixel of `a` lands from the same scene point in `b`:
    the camera-pixel difference of their tables through the inverse of b's local Jacobian,
    over the crop pixels both see (one pixel in from the edges of what they see)."""
    sa, sb = _sampled(a), _sampled(b)
    both = cv2.erode((a.valid & b.valid).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    jac = np.stack([np.gradient(sb, axis=1), np.gradient(sb, axis=0)], axis=-1)[both]
    return np.linalg.norm(np.linalg.solve(jac, (sa - sb)[both][..., None])[..., 0], axis=-1)


@pytest.mark.skipif(importlib.util.find_spec("depthai") is None, reason="needs the [oak] extra")
@pytest.mark.parametrize("model, hfov", [("pinhole", 90.0), ("fisheye", 120.0)])
def test_an_oak_factory_calibration_gives_the_checkerboard_crop(board_images, tmp_path, model,
                                                                   hfov):
    from proteus_edge.calib.camera import camera_from_oak
    from proteus_edge.core.oak import import_depthai

    dai = import_depthai("the test")
    true = TRUE[model]
    handler = _factory_calibration(dai, true)
    camera_from_oak(handler, (W, H), mount_yaw_deg=90.0,
                    device_id="14442C10D13EABCE00").save_yaml(tmp_path / "oak.yaml")
    calibrate(board_images[model], BOARD, SQUARE, model=model,
              mount_yaw_deg=90.0).camera.save_yaml(tmp_path / "board.yaml")
    oak, board = load_calib(tmp_path / "oak.yaml")[0], load_calib(tmp_path / "board.yaml")[0]
    assert (oak.model, oak.width, oak.height, oak.socket, oak.device_id) == \
        (model, W, H, "CAM_A", "14442C10D13EABCE00")
    np.testing.assert_allclose(oak.K, true.K, atol=1e-4)           # depthai stores float32
    np.testing.assert_allclose(np.pad(oak.dist, (0, 14 - len(oak.dist))),   # k3 = 0: 4 terms
                               np.pad(true.dist, (0, 14 - len(true.dist))), atol=1e-6)
    spec = CropSpec(0.0, 0.0, hfov, 320, 240)
    a, b = undistort_to_crop(oak, spec), undistort_to_crop(board, spec)
    assert a.spec == b.spec and (a.valid != b.valid).mean() < 0.005
    exact = undistort_to_crop(true, spec)          # the factory path is the true camera
    assert np.array_equal(a.valid, exact.valid)
    assert np.abs(_sampled(a) - _sampled(exact))[a.valid].max() <= 1 / 16
    # the checkerboard's estimate differs by its principal-point gauge (about a camera pixel);
    # in the crop the localizer sees, the two put every scene point within a pixel
    offset = _crop_offset(a, b)
    assert len(offset) > 0.3 * a.valid.size and offset.max() < 1.0
    # a 16:9 output is the 4:3 image's centre band (ImgResizeMode.CROP): cy moves, f does not
    wide = camera_from_oak(handler, (W, 360))
    np.testing.assert_allclose(wide.K, true.K - [[0, 0, 0], [0, 0, 60], [0, 0, 0]], atol=1e-4)


@pytest.mark.skipif(importlib.util.find_spec("depthai") is None, reason="needs the [oak] extra")
def test_oak_calibrations_proteus_edge_cannot_use_are_refused():
    from proteus_edge.calib.camera import camera_from_oak
    from proteus_edge.core.oak import import_depthai

    dai = import_depthai("the test")
    with pytest.raises(UserError, match="no intrinsics for CAM_A: calibrate it with a checker"):
        camera_from_oak(dai.CalibrationHandler(), (W, H))
    handler = _factory_calibration(dai, TRUE["pinhole"])
    with pytest.raises(UserError, match="--socket CAM_Z: not a camera socket"):
        camera_from_oak(handler, (W, H), socket="CAM_Z")
    socket = dai.CameraBoardSocket.CAM_A
    handler.setDistortionCoefficients(socket, [0.1] + [0.0] * 12 + [0.01])
    with pytest.raises(UserError, match="tilted-sensor model"):
        camera_from_oak(handler, (W, H))
    handler.setDistortionCoefficients(socket, [0.1, 0.0, 0.0, 0.0, 0.0, 0.02] + [0.0] * 8)
    assert camera_from_oak(handler, (W, H)).dist.tolist() == \
        pytest.approx([0.1, 0, 0, 0, 0, 0.02, 0, 0])               # the shortest OpenCV length
    handler.setCameraType(socket, dai.CameraModel.RadialDivision)
    with pytest.raises(UserError, match="RadialDivision model"):
        camera_from_oak(handler, (W, H))


def test_cli_camera_from_oak_flags(tmp_path, capsys):
    def fails(argv, message):
        assert main(["calib", "camera", "--out", str(tmp_path / "c.yaml")] + argv) == 2
        assert message in capsys.readouterr().err

    fails([], "needs --images, --board, --square (checkerboard images), or --from-oak")
    fails(["--from-oak", "--board", "9x6", "--model", "fisheye"],
          "--from-oak reads the lens model and intrinsics from the device; drop --board, --model")
    fails(["--images", str(tmp_path), "--board", "9x6", "--square", "0.04", "--size", "640x480"],
          "--size goes with --from-oak")
    fails(["--from-oak", "--size", "640y480"], "--size must be N or WxH")
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.skipif(importlib.util.find_spec("depthai") is None, reason="needs the [oak] extra")
def test_cli_camera_from_oak_writes_the_factory_calibration(tmp_path, capsys, monkeypatch):
    """The device only hands over its CalibrationHandler; here a real one stands in for it."""
    from proteus_edge.core import oak

    dai = oak.import_depthai("the test")
    handler = _factory_calibration(dai, TRUE["fisheye"])
    asked = []
    monkeypatch.setattr(oak, "read_calibration",
                        lambda wanted: asked.append(wanted) or (handler, "14442C10D13EABCE00"))
    out, report = tmp_path / "calib.yaml", tmp_path / "r.json"
    assert main(["calib", "camera", "--from-oak", "--mount-yaw", "90", "--out", str(out),
                 "--json", str(report)]) == 0
    said = capsys.readouterr().out
    assert "OAK 14442C10D13EABCE00 CAM_A factory calibration at 640x480: fisheye" in said
    assert "--source oak:14442C10D13EABCE00)" in said
    cam = CameraModel.load_yaml(out)
    assert cam.mount_yaw_deg == 90.0 and cam.device_id == "14442C10D13EABCE00"
    np.testing.assert_allclose(cam.K, TRUE["fisheye"].K, atol=1e-4)
    assert json.loads(report.read_text())["camera"] == cam.to_dict()
    assert main(["calib", "camera", "--from-oak", "14442C10D13EABCE00", "--size", "1280x960",
                 "--out", str(out)]) == 0
    assert "--source 'oak:14442C10D13EABCE00?width=1280&height=960')" in capsys.readouterr().out
    np.testing.assert_allclose(CameraModel.load_yaml(out).K[0], [600.0, 0, 636.4], atol=1e-3)
    assert asked == ["", "14442C10D13EABCE00"]

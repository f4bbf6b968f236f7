"""Camera intrinsics, mount angles, checkerboard calibration and the camera -> map-crop remap.

A robot or headset camera is not a panorama: its image is turned into the map's crop geometry
(`calib/equirect.py`: same horizontal FOV and size as the map's crops) by one precomputed remap,
so stage 1 sees the kind of image the map was built from.

Conventions:
- Pixel coordinates are OpenCV's: integer coordinates are pixel centres.
- Camera frame is OpenCV's (x right, y down, z forward). The camera sits on the robot with its
  boresight at azimuth `mount_yaw_deg` (clockwise from the robot's forward axis, like the paper's
  yaw) and elevation `mount_pitch_deg` (up positive; None = unknown, taken as level).
- 'pinhole' is OpenCV's standard model (dist = k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4]]]);
  'fisheye' is cv2.fisheye's equidistant model (dist = k1..k4 on theta).
- `calib.yaml` holds the camera under `camera:` and, optionally, the ship frame under
  `ship_frame:` (calib/shipframe.py).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import yaml

from proteus_edge.calib.equirect import CropSpec, body_from_camera
from proteus_edge.calib.shipframe import ShipFrame
from proteus_edge.core.errors import UserError

MODELS = ("pinhole", "fisheye")
CALIB_FORMAT = "proteus-edge-calib/1"
PINHOLE_DIST_LENGTHS = (4, 5, 8, 12)   # OpenCV's; 14 (tilted sensor) is not supported here
MIN_BOARDS = 3


@dataclass(eq=False)
class CameraModel:
    model: str                      # 'pinhole' | 'fisheye'
    width: int
    height: int
    K: np.ndarray                   # 3x3 camera matrix
    dist: np.ndarray                # distortion coefficients (see module docstring)
    reprojection_error_px: float | None = None   # RMS over all board corners
    mount_yaw_deg: float = 0.0
    mount_pitch_deg: float | None = None
    device_id: str | None = None    # where a factory calibration came from (an OAK's id
    socket: str | None = None       # and camera socket, e.g. CAM_A)

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()

    # -- projection ------------------------------------------------------------------------
    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points or rays [..., 3] -> distorted pixels [..., 2] and a validity mask
        (in front of the lens, inside the region where the distortion polynomial is monotonic,
        and inside the image)."""
        p = np.asarray(points_cam, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        if self.model == "fisheye":
            xd, yd, ok = self._fisheye_distort(x, y, z)
        else:
            xd, yd, ok = self._pinhole_distort(x, y, z)
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        ok &= (u > -0.5) & (u < self.width - 0.5) & (v > -0.5) & (v < self.height - 0.5)
        return np.stack([u, v], axis=-1), ok

    def _pinhole_distort(self, x, y, z):
        d = np.zeros(12)
        d[: len(self.dist)] = self.dist
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        a, b = x / zs, y / zs
        r2 = a * a + b * b
        radial = ((1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) /
                  (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3))
        xd = a * radial + 2 * p1 * a * b + p2 * (r2 + 2 * a * a) + s1 * r2 + s2 * r2**2
        yd = b * radial + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b + s3 * r2 + s4 * r2**2
        return xd, yd, front & (r2 <= self._fold_radius() ** 2)

    def _fisheye_distort(self, x, y, z):
        k1, k2, k3, k4 = self.dist[:4]
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        t2 = theta * theta
        theta_d = theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4)
        # theta_d / r -> 1 / z on the optical axis
        scale = np.where(r > 1e-12, theta_d / np.where(r > 1e-12, r, 1.0), 1.0 / np.where(z > 0, z, 1.0))
        return x * scale, y * scale, theta <= self._fold_radius()

    def _fold_radius(self) -> float:
        """Where the distortion stops being monotonic (tan(angle) for pinhole, the angle for
        fisheye): beyond it, far-off rays would fold back into the image."""
        if self.model == "fisheye":
            k1, k2, k3, k4 = self.dist[:4]
            t = np.linspace(0.0, math.pi, 4001)
            f = t * (1 + k1 * t**2 + k2 * t**4 + k3 * t**6 + k4 * t**8)
        else:
            d = np.zeros(12)
            d[: len(self.dist)] = self.dist
            t = np.linspace(0.0, 20.0, 8001)          # tan(87 deg) ~ 20
            r2 = t * t
            f = t * ((1 + d[0] * r2 + d[1] * r2**2 + d[4] * r2**3) /
                     (1 + d[5] * r2 + d[6] * r2**2 + d[7] * r2**3))
        rising = np.diff(f) > 0
        return float(t[-1] if rising.all() else t[np.argmin(rising)])

    @property
    def focal_px(self) -> tuple[float, float]:
        return float(self.K[0, 0]), float(self.K[1, 1])

    # -- calib.yaml ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"model": self.model, "width": int(self.width), "height": int(self.height),
                "K": [[float(v) for v in row] for row in self.K],
                "dist": [float(v) for v in self.dist],
                "reprojection_error_px": (None if self.reprojection_error_px is None
                                          else float(self.reprojection_error_px)),
                "mount_yaw_deg": float(self.mount_yaw_deg),
                "mount_pitch_deg": (None if self.mount_pitch_deg is None
                                    else float(self.mount_pitch_deg)),
                **{k: v for k, v in (("device_id", self.device_id), ("socket", self.socket))
                   if v is not None}}

    @classmethod
    def from_dict(cls, d, source: str = "camera") -> "CameraModel":
        """Validate and build; any problem is a UserError naming `source` and the field."""
        def bad(what):
            return UserError(f"{source}: {what}")

        if not isinstance(d, dict):
            raise bad(f"expected a mapping of camera fields, got {type(d).__name__}")
        for key in ("model", "width", "height", "K", "dist"):
            if key not in d:
                raise bad(f"missing field '{key}'")
        model = d["model"]
        if model not in MODELS:
            raise bad(f"model must be one of {', '.join(MODELS)}, got {model!r}")
        width, height = d["width"], d["height"]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (width, height)):
            raise bad(f"width and height must be positive integers, got {width!r} x {height!r}")
        K = _number_array(d["K"], bad, "K")
        if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
            raise bad("K must be a 3x3 camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                      "with fx, fy > 0")
        dist = _number_array(d["dist"], bad, "dist").ravel()
        allowed = (4,) if model == "fisheye" else PINHOLE_DIST_LENGTHS
        if len(dist) not in allowed:
            raise bad(f"dist for a {model} camera needs {' or '.join(map(str, allowed))} "
                      f"coefficients, got {len(dist)}")
        err = d.get("reprojection_error_px")
        if err is not None:
            err = _number(err, bad, "reprojection_error_px")
            if err < 0:
                raise bad("reprojection_error_px must be >= 0")
        yaw = _number(d.get("mount_yaw_deg", 0.0), bad, "mount_yaw_deg")
        pitch = d.get("mount_pitch_deg")
        if pitch is not None:
            pitch = _number(pitch, bad, "mount_pitch_deg")
            if not -90.0 <= pitch <= 90.0:
                raise bad(f"mount_pitch_deg must be within [-90, 90], got {pitch}")
        origin = {}
        for key in ("device_id", "socket"):
            if d.get(key) is not None:
                if not isinstance(d[key], str):
                    raise bad(f"{key} must be a string, got {d[key]!r}")
                origin[key] = d[key]
        return cls(model, width, height, K, dist, err, yaw, pitch, **origin)

    def save_yaml(self, path, ship_frame=None) -> Path:
        """Write calib.yaml (atomically), with the ship frame if given."""
        return save_calib(path, self, ship_frame)

    @classmethod
    def load_yaml(cls, path) -> "CameraModel":
        return load_calib(path)[0]


def _number(value, bad, name) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise bad(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _number_array(value, bad, name) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise bad(f"{name} must be a list of numbers") from None
    if arr.dtype == object or not np.isfinite(arr).all():
        raise bad(f"{name} must hold finite numbers only")
    return arr


def save_calib(path, camera: CameraModel, ship_frame=None) -> Path:
    path = Path(path)
    doc = {"format": CALIB_FORMAT, "camera": camera.to_dict()}
    if ship_frame is not None:
        doc["ship_frame"] = ship_frame.to_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("# proteus-edge calibration: camera intrinsics and mount, optional ship frame\n"
                   + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    os.replace(tmp, path)
    return path


def load_calib(path):
    """calib.yaml -> (CameraModel, ShipFrame or None); a malformed file is one clear UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: calibration file does not exist (make one with "
                        f"'proteus-edge calib camera')")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        line = f" at line {where.line + 1}" if where is not None else ""
        raise UserError(f"{path}: not valid YAML{line}") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file") from None
    if not isinstance(doc, dict) or "camera" not in doc:
        raise UserError(f"{path}: not a proteus-edge calib.yaml (no 'camera:' section)")
    if doc.get("format", CALIB_FORMAT) != CALIB_FORMAT:
        raise UserError(f"{path}: unsupported format {doc.get('format')!r} "
                        f"(this version reads {CALIB_FORMAT})")
    camera = CameraModel.from_dict(doc["camera"], source=f"{path}: camera")
    ship = None
    if doc.get("ship_frame") is not None:
        try:
            ship = ShipFrame.from_dict(doc["ship_frame"])
        except UserError as exc:
            raise UserError(f"{path}: {exc}") from None
    return camera, ship


# -- camera image -> map crop -----------------------------------------------------------------
@dataclass(eq=False)
class CameraCrop:
    """Precomputed remap from a camera image to a map-style crop. Build once, apply per frame."""

    spec: CropSpec            # the geometry of the result; spec.yaw_deg is the mount yaw
    map1: np.ndarray          # cv2.remap fixed-point tables
    map2: np.ndarray
    valid: np.ndarray         # [h, w] bool: crop pixels the camera actually sees
    source_size: tuple[int, int]  # (width, height) of the camera image

    @property
    def coverage(self) -> float:
        return float(self.valid.mean())

    def apply(self, image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        if (image.shape[1], image.shape[0]) != self.source_size:
            raise UserError(f"camera image is {image.shape[1]}x{image.shape[0]} but the "
                            f"calibration is for {self.source_size[0]}x{self.source_size[1]}")
        return cv2.remap(image, self.map1, self.map2, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0, dst=out)


def undistort_to_crop(camera: CameraModel, spec: CropSpec) -> CameraCrop:
    """Remap tables turning `camera`'s images into the crop geometry of `spec` (its hfov, size
    and elevation — normally the map's: level, 120 deg). The result looks along the camera's
    mount yaw, so its azimuth is `camera.mount_yaw_deg` (spec.yaw_deg is replaced); a pitched
    camera is levelled to spec.pitch_deg. Crop pixels the camera does not see are black."""
    out = CropSpec(float(camera.mount_yaw_deg), spec.pitch_deg, spec.hfov_deg, spec.width,
                   spec.height)
    mount = body_from_camera(camera.mount_yaw_deg, camera.mount_pitch_deg or 0.0)
    rays_cam = out.camera_rays() @ mount            # body -> camera frame (inverse rotation)
    uv, valid = camera.project(rays_cam)
    uv = np.where(valid[..., None], uv, -10.0).astype(np.float32)   # outside -> border colour
    map1, map2 = cv2.convertMaps(uv[..., 0], uv[..., 1], cv2.CV_16SC2)
    return CameraCrop(out, map1, map2, valid, (camera.width, camera.height))


# -- an OAK's factory calibration -------------------------------------------------------------
def camera_from_oak(calibration, size: tuple[int, int], socket: str = "CAM_A",
                    mount_yaw_deg: float = 0.0, mount_pitch_deg: float | None = None,
                    device_id: str | None = None) -> CameraModel:
    """The camera model of an OAK's factory calibration (`calibration`, a
    dai.CalibrationHandler) for the image the `oak:` source delivers: `socket`'s camera at
    output `size`, scaled and centre-cropped as ImgResizeMode.CROP does (depthai's
    getCameraIntrinsics with keepAspectRatio)."""
    from proteus_edge.core.oak import import_depthai

    dai = import_depthai("--from-oak")
    board_socket = getattr(dai.CameraBoardSocket, socket, None)
    if board_socket is None or not isinstance(board_socket, dai.CameraBoardSocket):
        raise UserError(f"--socket {socket}: not a camera socket (CAM_A is the colour camera)")
    if not calibration.hasCameraCalibration(board_socket):
        raise UserError(f"the OAK's calibration has no intrinsics for {socket}: calibrate it "
                        "with a checkerboard (calib camera --images ...)")
    width, height = size
    K = np.array(calibration.getCameraIntrinsics(board_socket, width, height,
                                                 keepAspectRatio=True), dtype=np.float64)
    kind = calibration.getDistortionModel(board_socket)
    dist = np.array(calibration.getDistortionCoefficients(board_socket), dtype=np.float64)
    if kind == dai.CameraModel.Fisheye:
        model, dist = "fisheye", dist[:4]
    elif kind == dai.CameraModel.Perspective:
        model = "pinhole"
        if len(dist) > 12:
            if np.any(dist[12:] != 0):
                raise UserError(f"the OAK's {socket} calibration uses a tilted-sensor model "
                                "(taux, tauy), which proteus-edge does not support")
            dist = dist[:12]
        # the shortest of OpenCV's lengths that keeps every non-zero coefficient
        length = next(n for n in PINHOLE_DIST_LENGTHS if n >= len(dist) or
                      not np.any(dist[n:] != 0))
        dist = np.pad(dist, (0, max(0, length - len(dist))))[:length]
    else:
        raise UserError(f"the OAK's {socket} calibration uses the {kind.name} model; "
                        "proteus-edge reads Perspective and Fisheye")
    return CameraModel(model, width, height, K, dist, None, float(mount_yaw_deg),
                       mount_pitch_deg, device_id=device_id, socket=socket)


# -- checkerboard calibration -----------------------------------------------------------------
def parse_board(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners per row and per column."""
    parts = str(text).lower().replace("*", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        cols = rows = 0
    if cols < 2 or rows < 2:
        raise UserError(f"--board must be COLSxROWS inner corners, e.g. 9x6 (a board of 10x7 "
                        f"squares), got {text!r}")
    return cols, rows


def board_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    """Board-frame corner positions [N, 3] in the order cv2.findChessboardCorners returns."""
    cols, rows = board
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    return np.hstack([grid * float(square_m), np.zeros((len(grid), 1))]).astype(np.float64)


def find_board(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners [N, 2] of a cols x rows board, or None."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, board, flags=flags)
    if not found:
        # the fast check rejects some steeply tilted boards; the sector-based detector finds them
        found, corners = cv2.findChessboardCornersSB(gray, board)
    if not found:
        return None
    # refine in a window that cannot reach the neighbouring corners
    c = corners.reshape(board[1], board[0], 2)
    spacing = min(np.linalg.norm(np.diff(c, axis=0), axis=-1).min(),
                  np.linalg.norm(np.diff(c, axis=1), axis=-1).min())
    half = int(max(2, min(11, spacing * 0.4)))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (half, half), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


@dataclass
class CalibrationResult:
    camera: CameraModel
    images: int                                   # images looked at
    found: list[str] = field(default_factory=list)     # names of images with the board
    missed: list[str] = field(default_factory=list)
    per_image_error_px: dict[str, float] = field(default_factory=dict)

    def report(self) -> dict:
        return {"camera": self.camera.to_dict(), "images": self.images,
                "boards_found": len(self.found), "found": self.found, "missed": self.missed,
                "per_image_rms_px": self.per_image_error_px}


def _read(item, index):
    if isinstance(item, np.ndarray):
        return f"image {index}", item
    path = Path(item)
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise UserError(f"{path}: cannot read this image (not an image file or corrupt)")
    return path.name, image


def calibrate(images: Iterable, board: tuple[int, int], square_m: float, model: str = "pinhole",
              mount_yaw_deg: float = 0.0, mount_pitch_deg: float | None = None) -> CalibrationResult:
    """Calibrate from checkerboard images (arrays or paths), OpenCV's pinhole or fisheye model."""
    if model not in MODELS:
        raise UserError(f"model must be one of {', '.join(MODELS)}, got {model!r}")
    if not (square_m > 0 and math.isfinite(square_m)):
        raise UserError(f"the square size must be a positive length in metres, got {square_m}")
    obj = board_points(board, square_m)
    names, corners, missed, size, count = [], [], [], None, 0
    for index, item in enumerate(images):
        name, image = _read(item, index)
        count += 1
        shape = (image.shape[1], image.shape[0])
        if size is None:
            size = shape
        elif shape != size:
            raise UserError(f"{name} is {shape[0]}x{shape[1]} but the first image is "
                            f"{size[0]}x{size[1]}: calibrate one camera mode at a time")
        found = find_board(image, board)
        if found is None:
            missed.append(name)
        else:
            names.append(name)
            corners.append(found)
    if count == 0:
        raise UserError("no images to calibrate from")
    board_text = f"{board[0]}x{board[1]}"
    if not corners:
        raise UserError(f"no {board_text} board found in any of the {count} images: --board counts "
                        f"INNER corners (squares minus one per side); check the board is fully in view")
    if len(corners) < MIN_BOARDS:
        raise UserError(f"the {board_text} board was found in only {len(corners)} of {count} "
                        f"images; need at least {MIN_BOARDS} views at different angles")

    if model == "pinhole":
        _, K, dist, rvecs, tvecs = cv2.calibrateCamera(
            [obj.astype(np.float32)] * len(corners), [c.astype(np.float32) for c in corners],
            size, None, None)
    else:
        K, dist, rvecs, tvecs = _fisheye_calibrate(obj, corners, size)
    camera = CameraModel(model, size[0], size[1], K, dist.ravel(), None, float(mount_yaw_deg),
                         mount_pitch_deg)

    # reprojection errors measured the same way for both models: RMS over corners
    sq, per_image = [], {}
    for name, c, rvec, tvec in zip(names, corners, rvecs, tvecs):
        R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
        cam = obj @ R.T + np.asarray(tvec, dtype=np.float64).reshape(1, 3)
        uv, _ = camera.project(cam)
        e2 = ((uv - c) ** 2).sum(-1)
        per_image[name] = float(np.sqrt(e2.mean()))
        sq.append(e2)
    camera.reprojection_error_px = float(np.sqrt(np.concatenate(sq).mean()))
    return CalibrationResult(camera, count, names, missed, per_image)


def _fisheye_calibrate(obj, corners, size):
    objs = [obj.reshape(-1, 1, 3)] * len(corners)
    imgs = [c.reshape(-1, 1, 2) for c in corners]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-9)
    base = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    try:
        _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            objs, imgs, size, np.eye(3), np.zeros(4), flags=base | cv2.fisheye.CALIB_CHECK_COND,
            criteria=criteria)
    except cv2.error:
        # CHECK_COND rejects an ill-conditioned view; try once more without the check
        try:
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                objs, imgs, size, np.eye(3), np.zeros(4), flags=base, criteria=criteria)
        except cv2.error as exc:
            raise UserError(f"fisheye calibration failed ({str(exc).strip().splitlines()[-1]}); "
                            f"add views with the board at more angles and across the image") from None
    return K, D, rvecs, tvecs

"""`proteus-edge calib ...`: camera calibration and crop checks."""
from __future__ import annotations

import argparse
from pathlib import Path

from proteus_edge.core.args import parse_size
from proteus_edge.core.errors import UserError
from proteus_edge.core.report import progress, write_json

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def register(subparsers) -> None:
    calib = subparsers.add_parser("calib", help="camera calibration and panorama crop geometry")
    sub = calib.add_subparsers(dest="calib_command", metavar="CALIB_COMMAND", required=True)

    cam = sub.add_parser("camera", help="calibrate a camera from checkerboard images, or read "
                         "an OAK's factory calibration -> calib.yaml")
    cam.add_argument("--images", type=Path, help="folder of checkerboard images")
    cam.add_argument("--board", help="inner corners COLSxROWS, e.g. 9x6")
    cam.add_argument("--square", type=float, help="square size in metres")
    cam.add_argument("--model", choices=("pinhole", "fisheye"), default=None,
                     help="checkerboard: the lens model (default pinhole)")
    cam.add_argument("--from-oak", nargs="?", const="", default=None, metavar="ID",
                     help="no checkerboard: the attached OAK's factory calibration (the first "
                     "OAK, or the one with this device id)")
    cam.add_argument("--size", default=None, metavar="WxH",
                     help="with --from-oak: the image size the oak: source delivers (default "
                     "640x480, its default)")
    cam.add_argument("--mount-yaw", type=float, default=0.0, metavar="DEG",
                     help="camera azimuth from the robot's forward axis, clockwise (default 0)")
    cam.add_argument("--mount-pitch", type=float, default=None, metavar="DEG",
                     help="camera elevation, up positive (default: unknown, taken as level)")
    cam.add_argument("--out", type=Path, default=Path("calib.yaml"))
    cam.add_argument("--json", type=Path, default=None, help="write a JSON report here")
    cam.set_defaults(func=run_camera)

    crop = sub.add_parser("crop", help="cut a perspective crop out of a panorama (to check it)")
    crop.add_argument("--pano", required=True, type=Path)
    crop.add_argument("--yaw", required=True, type=float, help="boresight azimuth, degrees")
    crop.add_argument("--pitch", type=float, default=0.0)
    crop.add_argument("--hfov", type=float, default=120.0)
    crop.add_argument("--size", default="320", help="N or WxH (default 320)")
    crop.add_argument("--out", required=True, type=Path)
    crop.set_defaults(func=run_crop)

    und = sub.add_parser("undistort", help="turn a camera image into the map's crop geometry")
    und.add_argument("--calib", required=True, type=Path, help="calib.yaml")
    und.add_argument("--image", required=True, type=Path)
    und.add_argument("--hfov", type=float, default=120.0)
    und.add_argument("--size", default="320", help="N or WxH (default 320)")
    und.add_argument("--out", required=True, type=Path)
    und.set_defaults(func=run_undistort)


def run_camera(args: argparse.Namespace) -> int:
    from proteus_edge.calib.camera import calibrate, parse_board
    if args.from_oak is not None:
        return _camera_from_oak(args)
    missing = [flag for flag, value in (("--images", args.images), ("--board", args.board),
                                        ("--square", args.square)) if value is None]
    if missing:
        raise UserError(f"calib camera needs {', '.join(missing)} (checkerboard images), or "
                        "--from-oak for an OAK's factory calibration")
    if args.size is not None:
        raise UserError("--size goes with --from-oak; a checkerboard calibration has the "
                        "images' size")
    board = parse_board(args.board)
    if not args.images.is_dir():
        raise UserError(f"--images {args.images} is not a directory")
    paths = sorted(p for p in args.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise UserError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {args.images}")
    result = calibrate(progress(paths, len(paths), "finding the board"), board, args.square,
                       model=args.model or "pinhole", mount_yaw_deg=args.mount_yaw,
                       mount_pitch_deg=args.mount_pitch)
    cam = result.camera
    cam.save_yaml(args.out)
    fx, fy = cam.focal_px
    print(f"board found in {len(result.found)} of {result.images} images; "
          f"{cam.model} fx={fx:.2f} fy={fy:.2f} cx={cam.K[0, 2]:.2f} cy={cam.K[1, 2]:.2f} px; "
          f"reprojection RMS {cam.reprojection_error_px:.3f} px; wrote {args.out}")
    if cam.reprojection_error_px > 1.0:
        print("warning: reprojection error above 1 px: blurred images, a bent board or the "
              "wrong --model? see the per-image errors in the --json report")
    report = result.report()
    report.update(board=list(board), square_m=args.square, out=str(args.out))
    write_json(args.json, report)
    return 0


def _camera_from_oak(args: argparse.Namespace) -> int:
    from proteus_edge.calib.camera import camera_from_oak
    from proteus_edge.core.oak import DEFAULT_SIZE, read_calibration

    given = [flag for flag, value in (("--images", args.images), ("--board", args.board),
                                      ("--square", args.square), ("--model", args.model))
             if value is not None]
    if given:
        raise UserError(f"--from-oak reads the lens model and intrinsics from the device; "
                        f"drop {', '.join(given)}")
    size = DEFAULT_SIZE if args.size is None else parse_size(args.size, minimum=16)
    calibration, device_id = read_calibration(args.from_oak)
    cam = camera_from_oak(calibration, size, mount_yaw_deg=args.mount_yaw,
                          mount_pitch_deg=args.mount_pitch, device_id=device_id)
    cam.save_yaml(args.out)
    fx, fy = cam.focal_px
    print(f"OAK {device_id} {cam.socket} factory calibration at {size[0]}x{size[1]}: "
          f"{cam.model} fx={fx:.2f} fy={fy:.2f} cx={cam.K[0, 2]:.2f} cy={cam.K[1, 2]:.2f} px; "
          f"wrote {args.out} (run with --source "
          + (f"oak:{device_id}" if size == DEFAULT_SIZE else
             f"'oak:{device_id}?width={size[0]}&height={size[1]}'") + ")")
    write_json(args.json, {"camera": cam.to_dict(), "out": str(args.out)})
    return 0


def _read_image(path: Path):
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if image is None:
        raise UserError(f"{path}: cannot read this image (missing, not an image or corrupt)")
    return image


def _write_image(path: Path, image) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise UserError(f"{path}: cannot write an image here (use .jpg or .png)")


def run_crop(args: argparse.Namespace) -> int:
    from proteus_edge.calib.equirect import CropSpec, crop

    width, height = parse_size(args.size)
    if not 0 < args.hfov < 180:
        raise UserError(f"--hfov must be between 0 and 180 degrees, got {args.hfov}")
    pano = _read_image(args.pano)
    if pano.shape[1] != 2 * pano.shape[0]:
        print(f"warning: {args.pano} is {pano.shape[1]}x{pano.shape[0]}, not 2:1 like an "
              "equirectangular panorama")
    _write_image(args.out, crop(pano, CropSpec(args.yaw, args.pitch, args.hfov, width, height)))
    print(f"wrote {args.out} ({width}x{height}, yaw {args.yaw:g}, pitch {args.pitch:g}, "
          f"hfov {args.hfov:g})")
    return 0


def run_undistort(args: argparse.Namespace) -> int:
    from proteus_edge.calib.camera import load_calib, undistort_to_crop
    from proteus_edge.calib.equirect import CropSpec

    width, height = parse_size(args.size)
    camera, _ = load_calib(args.calib)
    cc = undistort_to_crop(camera, CropSpec(camera.mount_yaw_deg, 0.0, args.hfov, width, height))
    _write_image(args.out, cc.apply(_read_image(args.image)))
    print(f"wrote {args.out} ({width}x{height}, azimuth {cc.spec.yaw_deg:g}, "
          f"{100 * cc.coverage:.0f}% of the crop seen by the camera)")
    return 0

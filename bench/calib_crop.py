"""Crop remap throughput: 2048x1024 panorama -> 320x320 crops, measured side by side.

Compares, in one run: the cached fixed-point tables the runtime uses (`crop`), float32 tables,
recomputing the tables every frame, the six-view set per panorama, and a camera image
(1280x720 fisheye) remapped into the map's crop geometry (`undistort_to_crop`).

    .venv/bin/python bench/calib_crop.py --json bench/results/calib_crop.json
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from proteus_edge.calib.camera import CameraModel, undistort_to_crop
from proteus_edge.calib.equirect import CropSpec, crop, crop_maps, ray_to_pano_pixel, six_views
from proteus_edge.core.report import write_json


def per_call_ms(fn, repeats: int) -> float:
    fn()                                             # warm-up (and cache fill)
    best = float("inf")
    for _ in range(3):                               # best of three batches: less noise
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - t0) / repeats)
    return best * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="2048x1024", help="panorama WxH")
    parser.add_argument("--crop", type=int, default=320)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    pw, ph = (int(v) for v in args.size.split("x"))
    rng = np.random.default_rng(0)
    pano = cv2.GaussianBlur(rng.integers(0, 255, (ph, pw, 3), dtype=np.uint8), (5, 5), 0)
    spec = CropSpec(60.0, 0.0, 120.0, args.crop, args.crop)

    u, v = ray_to_pano_pixel(spec.camera_rays(), pw, ph)
    fu = (np.mod(u + 0.5, pw) - 0.5).astype(np.float32)
    fv = np.clip(v, 0, ph - 1).astype(np.float32)

    def float_maps():
        return cv2.remap(pano, fu, fv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    def uncached():
        m1, m2 = crop_maps.__wrapped__(spec, pw, ph)
        return cv2.remap(pano, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    cam = CameraModel("fisheye", 1280, 720, [[420.0, 0, 639.5], [0, 420.0, 359.5], [0, 0, 1]],
                      [0.05, -0.02, 0.005, -0.001], mount_yaw_deg=90.0)
    t0 = time.perf_counter()
    cc = undistort_to_crop(cam, spec)
    build_ms = (time.perf_counter() - t0) * 1e3
    frame = rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    out = np.empty((args.crop, args.crop, 3), np.uint8)

    threads = cv2.getNumThreads()
    results = {}
    for label, n in (("default_threads", threads), ("one_thread", 1)):
        cv2.setNumThreads(n)
        r = {
            "cached_fixed_point_ms": per_call_ms(lambda: crop(pano, spec), args.repeats),
            "float_maps_ms": per_call_ms(float_maps, args.repeats),
            "recompute_maps_ms": per_call_ms(uncached, max(3, args.repeats // 20)),
            "six_views_ms": per_call_ms(lambda: six_views(pano, size=args.crop),
                                        max(3, args.repeats // 6)),
            "camera_to_crop_ms": per_call_ms(lambda: cc.apply(frame, out=out), args.repeats),
        }
        r["crops_per_s"] = 1e3 / r["cached_fixed_point_ms"]
        r["ratio_float_over_fixed"] = r["float_maps_ms"] / r["cached_fixed_point_ms"]
        r["ratio_recompute_over_cached"] = r["recompute_maps_ms"] / r["cached_fixed_point_ms"]
        results[label] = r
    cv2.setNumThreads(threads)

    report = {"pano": [pw, ph], "crop": [args.crop, args.crop], "hfov_deg": spec.hfov_deg,
              "cv2": cv2.__version__, "cv2_threads_default": threads,
              "camera_to_crop_build_ms": build_ms, "camera_to_crop_coverage": cc.coverage,
              **results}
    for label, r in results.items():
        print(f"[{label}] cached crop {r['cached_fixed_point_ms']:.3f} ms ({r['crops_per_s']:.0f}/s), "
              f"float maps x{r['ratio_float_over_fixed']:.2f}, recompute maps "
              f"x{r['ratio_recompute_over_cached']:.1f}, six views {r['six_views_ms']:.2f} ms, "
              f"camera->crop {r['camera_to_crop_ms']:.3f} ms")
    print(f"camera->crop tables built once in {build_ms:.1f} ms")
    write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

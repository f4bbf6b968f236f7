"""calib/ runs on the edge: importing every calib module must not pull in torch, kornia or timm."""
import pkgutil
import subprocess
import sys

import proteus_edge.calib as calib


def test_calib_never_imports_training_libraries():
    modules = [f"proteus_edge.calib.{m.name}" for m in pkgutil.iter_modules(calib.__path__)]
    assert {"proteus_edge.calib.equirect", "proteus_edge.calib.camera",
            "proteus_edge.calib.shipframe", "proteus_edge.calib.cli"} <= set(modules)
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            # run the functions that import lazily too
            "from proteus_edge.calib.camera import CameraModel, undistort_to_crop\n"
            "from proteus_edge.calib.equirect import CropSpec, crop\n"
            "import numpy as np\n"
            "cam = CameraModel('fisheye', 64, 48, [[30, 0, 32], [0, 30, 24], [0, 0, 1]], [0] * 4)\n"
            "undistort_to_crop(cam, CropSpec(0.0, 0.0, 90.0, 16, 16)).apply(np.zeros((48, 64), np.uint8))\n"
            "crop(np.zeros((32, 64), np.uint8), CropSpec(0.0, 0.0, 90.0, 16, 16))\n"
            "print(sorted(m for m in ('torch', 'kornia', 'timm') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"

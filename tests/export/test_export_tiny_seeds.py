"""The int8 acceptance on two tiny-preset vessels (seeds 0 and 1): `proteus-edge export` with
the preset's options, R@1 at the default tolerance, keeps the int8 bundle, and the report and
the manifest state the paired test over the test queries. About 35 test queries per vessel,
so one flipped top-1 is ~3 points of R@1: the fixed 1-point rule refused such exports.

Slow: per seed a `sim --preset tiny` vessel (the edge tests' one, kept under .cache/edge-tests)
and the preset's training (under .cache/export-tests, re-run when the training code changes)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from proteus_edge.demo import PRESETS, STEP_CODE, Steps

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
CACHE = REPO / ".cache" / "export-tests"
ENV = dict(os.environ, PROTEUS_NO_PROGRESS="1")


@pytest.fixture(scope="module", params=[0, 1], ids=lambda s: f"seed{s}")
def trained(request):
    seed, preset = request.param, PRESETS["tiny"]
    vessel = REPO / ".cache" / "edge-tests" / f"tiny-seed{seed}"
    if not (vessel / "recordings" / "inspect_01.mcap").is_file():
        subprocess.run([sys.executable, "-m", "proteus_edge", "sim", "--preset", "tiny",
                        "--seed", str(seed), "--out", str(vessel)], check=True, timeout=1800,
                       env=ENV, capture_output=True)
    models = CACHE / f"tiny-seed{seed}-models"
    steps = Steps(CACHE)
    steps.run(f"train-tiny-seed{seed}",
              steps.cli("train", "--data", vessel, "--out", models, "--cache", CACHE / "model",
                        *preset["train"]),
              [models / "stage1.json", models / "stage2.json"], code=STEP_CODE["train"],
              env=ENV, capture_output=True, timeout=3600)
    return vessel, models


def test_the_tiny_int8_export_passes_the_paired_test(trained, tmp_path):
    vessel, models = trained
    out, report_path = tmp_path / "bundle", tmp_path / "export.json"
    proc = subprocess.run(
        [sys.executable, "-m", "proteus_edge", "export", "--models", str(models), "--data",
         str(vessel), "--out", str(out), "--json", str(report_path),
         *PRESETS["tiny"]["export"]], capture_output=True, text=True, timeout=1800, env=ENV)
    assert "--tol-r1" not in PRESETS["tiny"]["export"]
    report = json.loads(report_path.read_text())
    test = report["tolerance"]["r1_test"]
    assert proc.returncode == 0, (test, proc.stderr[-2000:])
    assert report["precision"] == "int8" and test["verdict"] == "accept"
    assert 20 <= test["n"] <= 80 and test["tolerance_points"] == 1.0 and test["alpha"] == 0.05
    lo, hi = test["r1_change_interval"]
    assert lo <= test["r1_change"] <= hi and test["interval_level"] == pytest.approx(0.9)
    assert json.loads((out / "manifest.json").read_text())["parity"]["r1_test"] == test

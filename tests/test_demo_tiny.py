"""`make demo` end to end on the tiny vessel: every step as a user runs it, then a second run
that reuses the cache. Slow (a few minutes): sim, train, eval, export, flash, two edge runs."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader

pytestmark = pytest.mark.slow


def _demo(out, cache):
    return subprocess.run([sys.executable, "-m", "proteus_edge", "demo", "--preset", "tiny",
                           "--out", str(out), "--cache", str(cache)],
                          capture_output=True, text=True, timeout=1800,
                          env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))


def test_demo_tiny_end_to_end_then_cached(tmp_path):
    out, cache = tmp_path / "demo-out", tmp_path / "cache"
    first = _demo(out, cache)
    assert first.returncode == 0, first.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    for protocol in ("xhz", "closed-loop", "separate-run"):
        entry = report["eval"][protocol]
        assert entry["protocol"] == protocol
        decks = set(entry["decks"])
        # The survey has every deck; the inspection runs walk some of them.
        assert decks == {"L0", "L1", "L2", "L3"} if protocol != "separate-run" \
            else decks and decks <= {"L0", "L1", "L2", "L3"}
        for key in ("n", "r1", "r5", "stage1_mean", "stage1_p90", "stage2_mean", "stage2_p90",
                    "extrap_mean", "pinit_mean"):
            assert key in entry["mean_over_decks"]
    run = json.loads((out / "run.json").read_text())
    serial = report["serial"]
    # One POSE frame per processed camera frame, all of them through the pty, none corrupted.
    assert serial["pose_frames_received"] == run["processed"] > 0
    assert serial["frames_received"] > serial["pose_frames_received"]     # + 1 Hz heartbeats
    assert serial["crc_errors"] == 0
    with open(out / "run.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        poses = sum(1 for _ in reader.iter_messages(topics=["/localization/pose"]))
    assert poses == run["processed"]
    assert report["figures"] and all((out / os.path.basename(p)).is_file()
                                     for p in report["figures"])
    md = (out / "report.md").read_text()
    assert "## Accuracy, `xhz` protocol" in md and "## Latency" in md
    # the models' targets, checked on this run, with intervals from the per-query errors
    rows = {r["target"]: r for r in report["targets"]}
    ratio = rows["closed-loop stage-2 mean / xhz stage-2 mean"]
    assert np.isfinite(ratio["interval"]).all() and ratio["interval"][0] <= ratio["interval"][1]
    assert ratio["value"] == pytest.approx(
        report["eval"]["closed-loop"]["mean_over_decks"]["stage2_mean"]
        / report["eval"]["xhz"]["mean_over_decks"]["stage2_mean"])
    assert "## Accuracy targets" in md and "per_query" not in report["eval"]["xhz"]
    sep = report["eval"]["separate-run"]["coverage"]
    assert f"On the map ({sep['n_on_map']} frames" in md and f"off it ({sep['n_off_map']} frames)" in md
    assert (out / "robot/opt/proteus-edge/current/manifest.json").is_file()
    # the export was signed with the demo's key, which the demo robot trusts: flash and run
    # verified the signature
    flashed = json.loads((out / "flash.json").read_text())
    assert flashed["trust"]["signature_verified"] and flashed["trust"]["key"] == "demo"
    assert run["trust"]["signature_verified"] and not run["trust"]["allow_unsigned"]
    assert (out / "replay.mcap").is_file() and (out / "bundle/manifest.json").is_file()

    second = _demo(out, cache)
    assert second.returncode == 0, second.stderr[-3000:]
    again = json.loads((out / "report.json").read_text())
    assert {"sim", "train", "eval-xhz", "eval-closed-loop", "eval-separate-run",
            "export"} <= set(again["skipped_steps"])
    assert again["wall_s"] < report["wall_s"]

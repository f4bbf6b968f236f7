"""End to end on the synthetic vessel: `proteus-edge sim --preset tiny` recordings replayed by
`proteus-edge run` through a pseudo-terminal pair; the far end decodes exactly one POSE frame
per processed camera frame, with deck and position matching the run's own log."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from edge_testkit import PtyReader, build_bundle
from proteus_edge.core import topics
from proteus_edge.firmware_bridge import protocol

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    if importlib.util.find_spec("proteus_edge.sim.cli") is None:
        pytest.fail("proteus_edge.sim.cli is missing: the tiny vessel cannot be generated",
                    pytrace=False)
    out = REPO / ".cache" / "edge-tests" / "tiny-seed0"
    if not (out / "recordings" / "inspect_01.mcap").is_file():
        subprocess.run([sys.executable, "-m", "proteus_edge", "sim", "--preset", "tiny", "--seed",
                        "0", "--out", str(out)], check=True, timeout=900,
                       env=dict(os.environ, PROTEUS_NO_PROGRESS="1"), capture_output=True)
    from proteus_edge.core.xhz import XHZDataset, read_image

    ds = XHZDataset.load(out / "survey")
    frames = ds.frames()
    bundle = build_bundle(tmp_path_factory.mktemp("tiny") / "bundle",
                          [read_image(ds.pano_path(f)) for f in frames],
                          [(f.x, f.y) for f in frames], [f.deck for f in frames])
    return out, bundle


def test_tiny_vessel_replay_through_a_pty(tiny, tmp_path):
    out, bundle = tiny
    log, report = tmp_path / "run.mcap", tmp_path / "run.json"
    with PtyReader() as far_end:
        result = subprocess.run(
            [sys.executable, "-m", "proteus_edge", "run", "--bundle", str(bundle), "--source",
             str(out / "recordings" / "inspect_01.mcap"), "--speed", "max", "--serial",
             far_end.path, "--log", str(log), "--json", str(report), "--allow-unsigned"],
            capture_output=True, text=True, timeout=300,
            env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))
    assert result.returncode == 0, result.stderr
    r = json.loads(report.read_text())
    with open(log, "rb") as fh:
        msgs = [(c.topic, json.loads(m.data) if c.message_encoding == "json" else None)
                for _, c, m in make_reader(fh, validate_crcs=True).iter_messages()]
    status = [d for t, d in msgs if t == topics.EST_STATUS]
    poses = [m for m in far_end.received if isinstance(m, protocol.Pose)]
    assert r["processed"] == len(status) == len(poses) > 20
    assert far_end.decoder.crc_errors == 0
    decks = {d["name"]: d["index"] for d in json.loads((bundle / "manifest.json").read_text())["decks"]}
    for pose, s in zip(poses, status):
        assert pose.deck == decks[s["deck"]]
        assert pose.x == pytest.approx(s["x"], abs=1e-3) and pose.y == pytest.approx(s["y"], abs=1e-3)
        assert pose.status.value == s["status"]
    # the replay's ground truth is carried into the log, so live error can be plotted
    truth = [d for t, d in msgs if t == topics.LOG_GROUND_TRUTH_INFO]
    assert len(truth) == len(status) and all("error_m" in s for s in status)
    assert r["accuracy"] and r["deck_accuracy"] is not None

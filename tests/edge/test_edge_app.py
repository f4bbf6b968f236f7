"""The library API under `proteus-edge run`: run(RunConfig(...)) in this process, no argparse."""
from __future__ import annotations

import json
import signal
import threading

import pytest
from mcap.reader import make_reader

from edge_testkit import build_bundle, pano_image, truth_xy, write_recording
from proteus_edge.core import topics
from proteus_edge.core.errors import UserError
from proteus_edge.edge.app import RunConfig, run, summary

N = 8


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("app")
    rec = root / "rec.mcap"
    write_recording(rec, n=N)
    bundle = build_bundle(root / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N)
    return rec, bundle


def test_run_returns_the_report_and_writes_log_and_json(scene, tmp_path, monkeypatch):
    monkeypatch.setenv("PROTEUS_NO_PROGRESS", "1")
    rec, bundle = scene
    log, out = tmp_path / "run.mcap", tmp_path / "report.json"
    before = signal.getsignal(signal.SIGTERM)
    report = run(RunConfig(bundle=bundle, source=str(rec), speed="max", log=log, json=out,
                           max_frames=N - 2, allow_unsigned=True))
    assert report["processed"] == N - 2 and report["failed"] == 0
    assert report["speed"] == "max" and report["bundle"] == str(bundle)
    assert report["accuracy"]["L2"]["frames"] == N - 2 and report["deck_accuracy"] == 1.0
    written = json.loads(out.read_text())
    assert {k: written[k] for k in ("processed", "status", "source")} == \
        {k: report[k] for k in ("processed", "status", "source")}
    assert report["log"] == str(log)
    with open(log, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        poses = sum(1 for _ in reader.iter_messages(topics=[topics.EST_POSE]))
    assert poses == N - 2                                  # the log was finalized and complete
    assert signal.getsignal(signal.SIGTERM) is before      # the run's handlers are gone again
    assert summary(report).startswith(f"processed {N - 2} frames")


def test_run_from_another_thread_leaves_signals_alone(scene, monkeypatch):
    monkeypatch.setenv("PROTEUS_NO_PROGRESS", "1")
    rec, bundle = scene
    result = {}
    thread = threading.Thread(target=lambda: result.update(run(RunConfig(
        bundle=str(bundle), source=str(rec), speed="max", rate=10, threads=2,
        allow_unsigned=True))))
    thread.start()
    thread.join(60)
    assert result["processed"] == N and result["rate_hz"] == 10 and result["threads"] == 2


@pytest.mark.parametrize("change, message", [
    ({"rate": 0}, "--rate must be positive"),
    ({"threads": 0}, "--threads must be at least 1"),
    ({"bundle": "/nonexistent/bundle"}, "bundle /nonexistent/bundle does not exist"),
    ({"speed": "fast"}, "--speed 'fast'"),
])
def test_bad_config_is_refused_before_anything_opens(scene, change, message):
    rec, bundle = scene
    with pytest.raises(UserError, match=message):
        run(RunConfig(**{"bundle": bundle, "source": str(rec), **change}))

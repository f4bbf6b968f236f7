"""bench/real_vpr.py: skipped with a message where no real set is present, and, on a small set
written here (gt.json protocols over frame-aligned traversals), each present model's row with the
missing ones skipped by name."""
import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent / "edge"))
from edge_testkit import build_bundle, pano_image  # noqa: E402

BENCH = Path(__file__).resolve().parents[1] / "bench" / "real_vpr.py"
spec = importlib.util.spec_from_file_location("bench_real_vpr", BENCH)
real_vpr = importlib.util.module_from_spec(spec)
spec.loader.exec_module(real_vpr)

N = 10


def test_no_real_set_is_a_skip_with_a_message(tmp_path, capsys):
    (tmp_path / "data" / "not_a_set").mkdir(parents=True)       # a folder without gt.json
    out = tmp_path / "r.json"
    for root in (tmp_path / "data", tmp_path / "absent"):
        assert real_vpr.main(["--data-root", str(root), "--json", str(out)]) == 0
        assert f"real_vpr: skipped: no real set (a folder with gt.json protocols) under {root}" \
            in capsys.readouterr().out
    assert not out.exists()


def test_a_set_is_scored_for_the_models_present(tmp_path, capsys):
    data = tmp_path / "data" / "walk"
    for name, shift in (("day", 0), ("night", 0), ("later", 2)):
        (data / name).mkdir(parents=True)
        for i in range(N):
            small = np.random.default_rng((i + shift) % N).integers(0, 255, (8, 8, 3), np.uint8)
            img = cv2.resize(small, (96, 72), interpolation=cv2.INTER_NEAREST)
            cv2.imwrite(str(data / name / f"{i:02d}.png"), img)
    (data / "gt.json").write_text(json.dumps({"tolerance_frames": 1, "protocols": [
        {"name": "day->night", "db": "day", "query": "night"},
        {"name": "day->later", "db": "day", "query": "later"}]}))
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(2)],
                          [(0.0, 0.0), (1.0, 0.0)], ["L0", "L0"])
    out = tmp_path / "r.json"
    assert real_vpr.main(["--data-root", str(tmp_path / "data"), "--bundle", str(bundle),
                          "--models", str(tmp_path / "no-models"), "--pre", str(tmp_path / "p"),
                          "--vessel", str(tmp_path / "no-vessel"), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "skipped pre: no " in printed and "skipped tra fp32: no models folder" in printed
    assert "CPU " in printed and "commit " in printed
    result = json.loads(out.read_text())
    (walk,) = result["sets"]
    assert [p["n_queries"] for p in walk["protocols"]] == [N, N]
    (row,) = walk["rows"]
    # the same images: every query found at its frame; shifted by two frames: outside ±1
    assert row["model"] == "bundle" and row["protocols"]["day->night"]["r1"] == 100.0
    assert row["protocols"]["day->later"]["r1"] == 0.0
    assert "| day → night | day → later |" in printed

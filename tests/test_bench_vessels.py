"""bench/vessels.py: the summary and target verdicts on made-up vessels (fast), and the whole
bench on two tiny vessels, then again from its cache (slow)."""
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from proteus_edge.core.errors import UserError

BENCH = Path(__file__).resolve().parents[1] / "bench" / "vessels.py"
spec = importlib.util.spec_from_file_location("bench_vessels", BENCH)
vessels = importlib.util.module_from_spec(spec)
spec.loader.exec_module(vessels)


def figures(changes: dict | None = None) -> dict:
    """One vessel's figures that meet every target, with `changes` ({figure: value})."""
    f = {"closed-loop/stage2_mean": 0.4, "xhz/stage2_mean": 0.35, "closed_xhz_ratio": 0.4 / 0.35,
         "closed-loop/stage2_minus_ref_hi": -0.1, "separate-run/stage2_minus_ref_hi": -0.2,
         "closed-loop/deck_right_pct": 100.0, "separate-run/deck_right_pct": 97.0,
         "separate-run/stage2_mean": 2.0, "closed-loop/ok_max_m": 0.8,
         "separate-run/ok_max_m": 0.9, "closed-loop/ok_frames": 150, "separate-run/ok_frames": 90,
         "closed-loop/ok_wrong_deck": 0, "separate-run/ok_wrong_deck": 0}
    return f | (changes or {})


def verdicts(summary):
    return {r["figure"]: r for r in summary["targets"]}


def test_targets_are_decided_on_the_held_out_vessels_only():
    runs = [
        # a development vessel that misses most targets does not fail them
        {"seed": 7, "role": "development",
         "figures": figures({"closed-loop/stage2_mean": 1.5, "separate-run/deck_right_pct": 60.0,
                             "separate-run/ok_wrong_deck": 4})},
        {"seed": 1, "role": "held-out", "figures": figures()},
        {"seed": 2, "role": "held-out",
         "figures": figures({"closed-loop/stage2_mean": 0.6,
                             "closed-loop/stage2_minus_ref_hi": 0.05,
                             # nothing sent ok: no ok frame was off
                             "separate-run/ok_max_m": None, "separate-run/ok_frames": 0,
                             # no confidence model: not measured, so not met
                             "closed-loop/ok_max_m": None, "closed-loop/ok_frames": None})},
    ]
    s = vessels.summarize(runs)
    assert s["targets_on"] == [1, 2]
    v = verdicts(s)
    assert v["closed-loop/stage2_mean"]["verdict"] == "FAIL"
    assert v["closed-loop/stage2_mean"]["failed"] == [2]
    assert v["closed-loop/stage2_mean"]["worst"] == 0.6
    assert v["closed-loop/stage2_minus_ref_hi"]["verdict"] == "FAIL"
    assert v["separate-run/deck_right_pct"] == v["separate-run/deck_right_pct"] | {
        "verdict": "PASS", "worst": 97.0, "failed": []}
    assert v["separate-run/ok_wrong_deck"]["verdict"] == "PASS"
    assert v["separate-run/ok_max_m"]["verdict"] == "PASS"
    assert v["separate-run/ok_max_m"]["vessels"][2]["note"] == "no frame sent ok"
    assert v["closed-loop/ok_max_m"]["verdict"] == "FAIL"
    assert v["closed-loop/ok_max_m"]["vessels"][2]["note"] == "not measured"
    assert v["closed-loop/ok_max_m"]["worst"] == 0.8       # over the vessels that measure it
    passed = {k for k, r in v.items() if r["verdict"] == "PASS"}
    assert passed == {t[1] for t in vessels.TARGETS} - {
        "closed-loop/stage2_mean", "closed-loop/stage2_minus_ref_hi", "closed-loop/ok_max_m"}

    dev, held = s["by_role"]["development"], s["by_role"]["held-out"]
    assert dev["seeds"] == [7] and held["seeds"] == [1, 2]
    cl = held["figures"]["closed-loop/stage2_mean"]
    assert cl["min"] == 0.4 and cl["max"] == 0.6 and cl["n"] == 2
    assert cl["mean"] == pytest.approx(0.5)
    assert s["all"]["figures"]["closed-loop/stage2_mean"]["max"] == 1.5
    # a figure no held-out vessel gives has no spread
    assert held["figures"]["closed-loop/ok_max_m"]["n"] == 1


def test_a_boundary_value_meets_an_inclusive_target_not_a_strict_one():
    s = vessels.summarize([{"seed": 1, "role": "held-out", "figures": figures(
        {"closed-loop/stage2_mean": 0.5, "closed-loop/deck_right_pct": 99.0,
         "closed-loop/stage2_minus_ref_hi": 0.0})}])
    v = verdicts(s)
    assert v["closed-loop/stage2_mean"]["verdict"] == "PASS"
    assert v["closed-loop/deck_right_pct"]["verdict"] == "PASS"
    assert v["closed-loop/stage2_minus_ref_hi"]["verdict"] == "FAIL"   # interval touches 0


def test_without_held_out_vessels_nothing_is_decided():
    s = vessels.summarize([{"seed": 7, "role": "development", "figures": figures()}])
    assert s["targets_on"] == [] and {r["verdict"] for r in s["targets"]} == {None}
    assert "held-out" not in s["by_role"]


def test_roles_and_seeds():
    assert vessels.parse_roles("dev=3;heldout=4,5", [3, 4, 5], 7) == {
        3: "development", 4: "held-out", 5: "held-out"}
    assert vessels.parse_roles(None, [7, 1], 7) == {7: "development", 1: "held-out"}
    for bad in ("dev=3", "dev=3;heldout=4,6", "train=3;heldout=4", "dev=3;heldout=3,4", "dev:3"):
        with pytest.raises(UserError):
            vessels.parse_roles(bad, [3, 4], 7)
    for bad in ("", "3,x", "3,3"):
        with pytest.raises(UserError):
            vessels.parse_seeds(bad)
    tiny = vessels.PRESETS["tiny"]
    assert vessels.train_args(tiny, None) == tiny["train"]
    assert vessels.train_args(tiny, 2)[-2:] == ["--epochs", "2"]
    assert vessels.train_args(tiny, 2).count("--epochs") == 1


def test_a_bad_argument_is_one_line():
    r = subprocess.run([sys.executable, str(BENCH), "--seeds", "3,4", "--roles", "dev=3"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == "vessels: error: --roles must give every seed of --seeds one " \
                               "role; no role for [4]"


STEPS = {"sim", "train", "eval-xhz", "eval-closed-loop", "eval-separate-run"}


def _bench(tmp_path):
    return subprocess.run(
        [sys.executable, str(BENCH), "--preset", "tiny", "--seeds", "3,4",
         "--roles", "dev=3;heldout=4", "--cache", str(tmp_path / "cache"),
         "--json", str(tmp_path / "vessels.json")],
        capture_output=True, text=True, timeout=3600,
        env=dict(os.environ, PROTEUS_NO_PROGRESS="1"))


@pytest.mark.slow
def test_two_tiny_vessels_then_resumed_from_the_cache(tmp_path):
    first = _bench(tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    report = json.loads((tmp_path / "vessels.json").read_text())
    assert [(v["seed"], v["role"]) for v in report["vessels"]] == [(3, "development"),
                                                                    (4, "held-out")]
    for v in report["vessels"]:
        assert set(v["step_times_s"]) == STEPS and not v["skipped_steps"]
        f = v["figures"]
        assert set(f) == set(report["vessels"][0]["figures"])
        for key in ("closed_xhz_ratio", "closed_xhz_ratio_lo", "closed_xhz_ratio_hi",
                    *(f"{p}/{k}" for p in ("closed-loop", "separate-run")
                      for k in ("stage2_minus_ref", "stage2_minus_ref_lo", "stage2_minus_ref_hi",
                                "deck_right_pct", "wrong_deck_frames", "ok_frames", "ok_share",
                                "ok_wrong_deck")),
                    *(f"{p}/{k}" for p in ("xhz", "closed-loop", "separate-run")
                      for k in ("stage2_mean", "stage2_p90", "frames"))):
            assert isinstance(f[key], (int, float)) and math.isfinite(f[key]), key
        # the survey walks every deck
        for p in ("xhz", "closed-loop"):
            assert all(isinstance(f[f"{p}/{d}/stage2_mean"], float) for d in vessels.DECKS)
        for p in ("closed-loop", "separate-run"):
            assert f[f"{p}/stage2_minus_ref_lo"] <= f[f"{p}/stage2_minus_ref_hi"]
            assert 0 <= f[f"{p}/wrong_deck_frames"] <= f[f"{p}/frames"]
            assert f[f"{p}/deck_right_pct"] == pytest.approx(
                100 * (1 - f[f"{p}/wrong_deck_frames"] / f[f"{p}/frames"]), abs=0.01)
            assert f[f"{p}/ok_wrong_deck"] <= min(f[f"{p}/ok_frames"], f[f"{p}/wrong_deck_frames"])
        assert [t["target"] for t in v["targets"]] == [t[0] for t in vessels.TARGETS]
    s = report["summary"]
    assert s["targets_on"] == [4] and set(s["by_role"]) == {"development", "held-out"}
    assert {r["verdict"] for r in s["targets"]} <= {"PASS", "FAIL"}
    assert report["cpu"]["model"] and isinstance(report["cpu"]["avx2"], bool)
    assert report["wall_s"] > 0
    for seed in (3, 4):
        for step in STEPS:
            assert f"vessel {seed} (" in first.stdout and f") {step}: " in first.stdout
    assert "Targets on the held-out vessels" in first.stdout
    assert sum(line.startswith(("PASS  ", "FAIL  ")) for line in first.stdout.splitlines()) \
        == len(vessels.TARGETS)

    second = _bench(tmp_path)
    assert second.returncode == 0, second.stderr[-3000:]
    again = json.loads((tmp_path / "vessels.json").read_text())
    for v, w in zip(report["vessels"], again["vessels"]):
        assert set(w["skipped_steps"]) == STEPS and not w["step_times_s"]
        assert w["figures"] == v["figures"]
    assert second.stdout.count("cached, skipped") == 2 * len(STEPS)

"""bench/tracker_variants.py's arguments: a bad variant or protocol is one line, before any
model is loaded (the scoring itself runs in tests/model/test_model_e2e.py)."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "tracker_variants.py"
spec = importlib.util.spec_from_file_location("tracker_variants", BENCH)
tv = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tv)


def test_variants_and_protocols_parse():
    assert tv.parse_variant('g={"ref_gate_m": 0.0}') == ("g", {"ref_gate_m": 0.0})
    assert tv.parse_protocols("closed-loop,separate-run,closed-loop:test") == \
        [("closed-loop", "val"), ("separate-run", "test"), ("closed-loop", "test")]


@pytest.mark.parametrize("args, message", [
    (["--variants", 'x={"no_such_rule": 1}'], "'no_such_rule' is no TrackerConfig field"),
    (["--variants", "x={oops"], "not JSON"),
    (["--variants", "x"], "give name="),
    (["--protocols", "xhz"], "closed-loop[:val|test] or separate-run"),
    (["--protocols", "separate-run:val"], "closed-loop[:val|test] or separate-run"),
])
def test_a_bad_argument_is_one_line(tmp_path, args, message):
    run = subprocess.run([sys.executable, str(BENCH), "--data", str(tmp_path), "--models",
                          str(tmp_path), *args], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and message in run.stderr, run.stderr

"""bench/faults.py: three cheap faults through the bench's own entry point (a tampered bundle
flashed, flash killed after the switch, a stage 1 that outputs NaN), their rows and the JSON
summary; an unknown fault name is refused in one line."""
import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "faults.py"
spec = importlib.util.spec_from_file_location("bench_faults", BENCH)
faults = importlib.util.module_from_spec(spec)
spec.loader.exec_module(faults)


def test_three_faults_meet_their_targets(tmp_path, capsys):
    out = tmp_path / "faults.json"
    code = faults.main(["--only", "tampered,kill_flash_switched,nan_output", "--json", str(out)])
    printed = capsys.readouterr().out
    assert code == 0, printed
    result = json.loads(out.read_text())
    assert result["summary"]["all_ok"] and result["summary"]["faults"] == 3
    assert result["summary"]["commit"] and "cores" in result["summary"]["cpu"]
    rows = {r["fault"]: r for r in result["rows"]}
    tampered = rows["tampered"]
    assert tampered["ok"] and tampered["survived"] and tampered["detail"] == "current old"
    assert tampered["refused_with"].startswith("bundle-new/stage2.onnx: sha256 differs")
    killed = rows["kill_flash_switched"]
    # killed between the switch and the commit: the boot check falls back to the old release
    assert killed["ok"] and killed["detail"] == "current old, boot check fallback True"
    nan = rows["nan_output"]
    assert nan["ok"] and nan["frames_lost"] == 2 and nan["detail"].startswith("8/8 frames")
    assert "[3/3] nan_output: ok" in printed and "| tampered | yes |" in printed


def test_an_unknown_fault_is_refused(capsys):
    assert faults.main(["--only", "tampered,meteor"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("faults.py: error: unknown fault meteor (known: tampered, unsigned,")

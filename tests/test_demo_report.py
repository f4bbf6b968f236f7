"""The README's figures block, generated from a demo report.json."""
import json
from pathlib import Path

import pytest

from proteus_edge import cli
from proteus_edge.core.errors import UserError
from proteus_edge.demo_report import (BLOCK_END, BLOCK_START, figures_markdown, main,
                                      replace_block, update_readme)

ROOT = Path(__file__).resolve().parents[1]

REPORT = {
    "commit": "abc1234", "finished": "2026-12-18",
    "machine": {"cpu": "Test CPU 9000", "cores": 2, "vnni": False},
    "wall_s": 540.0, "skipped_steps": ["sim", "train"],
    "eval": {
        "xhz": {"mean_over_decks": {"r1": 77.14, "r5": 88.1, "stage1_mean": 2.181,
                                    "stage2_mean": 0.4}},
        "closed-loop": {"mean_over_decks": {"stage2_mean": 0.5, "own_ref_mean": 0.6321},
                        "deck_right": 100.0},
        "separate-run": {"mean_over_decks": {"stage1_mean": 20.44, "stage2_mean": 2.449},
                         "deck_right": 95.0}},
    "targets": [{"target": "xhz: stage-2 mean / stage-1 mean", "met": True},
                {"target": "closed-loop stage-2 mean / xhz stage-2 mean", "met": False}],
    "replay": {"processed": 151, "status": {"ok": 98, "coarse": 53, "lost": 0},
               "deck_accuracy": 0.9007, "accuracy_by_status": {"ok": {"mean_m": 0.2512}}},
    "latency": {"threads": 1, "e2e_p50_ms": 48.94, "e2e_p99_ms": 63.7, "max_speed_fps": 30.3,
                "peak_rss_mb": 305.4},
    "serial": {"frames_sent": 151, "pose_frames_received": 151, "crc_errors": 0},
    "export": {"precision": "int8", "stage2_precision": "int8",
               "parity_precision": {"mean_over_decks": {"r1_change": 2.4,
                                                        "stage2_mean_change_pct": -6.1}}},
}


def test_figures_name_the_run_and_carry_its_figures():
    md = figures_markdown(REPORT)
    assert "`abc1234`" in md and "Test CPU 9000, 2 cores, no VNNI" in md and "9.0 min" in md
    assert "sim, train" in md
    assert "77.1 % / 88.1 %" in md                        # retrieval
    assert "2.18 m → 0.400 m" in md                       # paper protocol
    assert "0.500 m (1.25× the paper protocol); 0.632 m; 100.0 %" in md
    assert "20.4 m → 2.45 m; 95.0 %" in md
    assert "1 of 2 (missed: closed-loop stage-2 mean / xhz stage-2 mean)" in md
    assert "151; 98 (mean 0.25 m), 53, 0; 90.1 %" in md
    assert "48.9 / 63.7 ms; 30.3 frames/s; 305 MB" in md
    assert "151 of 151 sent; 0" in md
    assert "+2.4 points; -6.1 % (stage 2 int8)" in md
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert all(line.count(" | ") == 2 for line in rows[1:])   # three cells, nothing split


def test_figures_of_an_incomplete_report_show_dashes():
    md = figures_markdown({"eval": {"xhz": None}})
    assert "an unrecorded commit" in md and "an unrecorded CPU" in md
    assert "– / –" in md and "targets" not in md


def test_the_block_is_replaced_and_nothing_else(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{BLOCK_START}\nold table\n{BLOCK_END}\n\nafter\n")
    assert update_readme(readme, REPORT) is True
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n\n" + BLOCK_START + "\n")
    assert text.endswith(BLOCK_END + "\n\nafter\n")
    assert "old table" not in text and figures_markdown(REPORT) in text
    assert update_readme(readme, REPORT) is False       # the same report: unchanged


@pytest.mark.parametrize("body", ["no markers here\n",
                                  f"{BLOCK_START}\na\n{BLOCK_END}\n{BLOCK_START}\nb\n{BLOCK_END}\n"])
def test_a_file_without_exactly_one_block_is_refused(body):
    with pytest.raises(UserError, match="one <!-- demo-figures:start -->"):
        replace_block(body, "x")


def test_the_readme_with_a_full_block_stays_short(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text((ROOT / "README.md").read_text())
    many = dict(REPORT, targets=[{"target": f"target number {i} of the models", "met": i % 2 == 0}
                                 for i in range(9)])
    update_readme(readme, many)
    assert len(readme.read_bytes()) <= 15 * 1024


def test_the_command_rewrites_from_a_report_file(tmp_path, capsys):
    readme, report = tmp_path / "README.md", tmp_path / "report.json"
    readme.write_text(f"{BLOCK_START}\n{BLOCK_END}\n")
    report.write_text(json.dumps(REPORT))
    assert main(["--readme", str(readme), "--report", str(report), "--commit", "def5678"]) == 0
    assert "`def5678`" in readme.read_text() and "Test CPU 9000" in readme.read_text()
    assert main(["--readme", str(readme), "--report", str(tmp_path / "none.json")]) == 2
    assert "none.json does not exist (run `make demo` first)" in capsys.readouterr().err


def test_demo_refuses_a_readme_without_the_block_before_running(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("# no block\n")
    out, cache = tmp_path / "out", tmp_path / "cache"
    code = cli.main(["demo", "--preset", "tiny", "--out", str(out), "--cache", str(cache),
                     "--readme", str(readme)])
    assert code == 2
    assert "must hold one <!-- demo-figures:start -->" in capsys.readouterr().err
    assert not out.exists() and not cache.exists()     # no step ran

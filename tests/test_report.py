"""core/report.py: the one progress bar every command shows, and atomic JSON reports."""
import json
import math

import numpy as np

from proteus_edge.core.report import ProgressBar, progress, write_json


def test_progress_yields_every_item_and_ends_on_the_total(capsys, monkeypatch):
    monkeypatch.delenv("PROTEUS_NO_PROGRESS", raising=False)
    assert list(progress(range(5), description="encoding")) == list(range(5))
    err = capsys.readouterr().err           # not a terminal: the final line only
    assert "encoding" in err and "5/5" in err and len(err.strip().splitlines()) == 1


def test_a_status_bar_shows_the_last_status(capsys, monkeypatch):
    monkeypatch.delenv("PROTEUS_NO_PROGRESS", raising=False)
    with ProgressBar("localizing", total=3, status=True) as bar:
        for k in range(3):
            bar.update(completed=k + 1, status=f"frame {k}")
    err = capsys.readouterr().err
    assert "3/3" in err and "frame 2" in err and "frame 1" not in err


def test_no_progress_turns_the_bar_off(capsys, monkeypatch):
    monkeypatch.setenv("PROTEUS_NO_PROGRESS", "1")
    assert sum(progress([1, 2, 3])) == 6
    with ProgressBar("quiet", total=1, status=True) as bar:
        bar.update(completed=1, status="done")
        bar.advance()
    assert capsys.readouterr().err == ""


def test_write_json_makes_numpy_and_nan_valid_json(tmp_path):
    path = tmp_path / "sub" / "r.json"
    write_json(path, {"a": np.float32(1.5), "b": np.arange(2), "c": math.nan, "d": tmp_path})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1], "c": None, "d": str(tmp_path)}
    assert not list(path.parent.glob("*.tmp"))


def test_cpu_info_names_the_model_and_the_speed_flags(tmp_path):
    from proteus_edge.core.report import cpu_info

    info = tmp_path / "cpuinfo"
    for flags, exact in (("fpu sse4_2 avx avx2 fma", True),
                         ("fpu avx2 avx512f avx512_vnni amx_int8 amx_tile", False)):
        info.write_text(f"processor\t: 0\nmodel name\t: Some CPU 7B13\nflags\t\t: {flags}\n\n"
                        f"processor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
        cpu = cpu_info(info)
        assert cpu["model"] == "Some CPU 7B13" and cpu["cores"] >= 1
        assert cpu["flags"] == [f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f",
                                            "avx512_vnni", "amx_int8") if f in flags.split()]
        if cpu["machine"] in ("x86_64", "AMD64"):
            assert cpu["int8_exact_kernels"] is exact
    missing = cpu_info(tmp_path / "missing")
    assert missing["model"] and missing["flags"] == [] and not missing["int8_exact_kernels"]

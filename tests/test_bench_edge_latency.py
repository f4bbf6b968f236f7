"""bench/edge_latency.py --compare: two runtime configurations measured on the same frames of
one recording, with the CPU and the commit in the report; a bad CONFIG is one line."""
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "edge"))   # the test kit's bundle and recording
spec = importlib.util.spec_from_file_location("bench_edge_latency",
                                              REPO / "bench" / "edge_latency.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

from edge_testkit import build_bundle, pano_image, truth_xy, write_recording  # noqa: E402

N = 16
DEFAULTS = {"bundle": "b", "threads": 1, "views": "all", "exact_int8": "auto"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("edge-latency")
    rec = root / "rec.mcap"
    write_recording(rec, n=N)
    bundle = build_bundle(root / "bundle", [pano_image(i) for i in range(N)],
                          [truth_xy(i) for i in range(N)], ["L2"] * N, view_offsets=(0, 180))
    return rec, bundle


def test_a_config_is_key_value_pairs_over_the_defaults():
    assert bench.parse_config("", DEFAULTS) == DEFAULTS
    assert bench.parse_config("default", DEFAULTS) == DEFAULTS
    assert bench.parse_config(" threads=2 , exact_int8=off,views=single", DEFAULTS) == {
        "bundle": "b", "threads": 2, "views": "single", "exact_int8": "off"}
    assert bench.parse_config("bundle=/x/y", DEFAULTS)["bundle"] == "/x/y"


@pytest.mark.parametrize("text,message", [
    ("thread=2", r"'thread=2' is not one of bundle=\.\.\., threads="),
    ("threads", r"'threads' is not one of"),
    ("threads=0", "threads must be a whole number, 1 or more"),
    ("exact_int8=yes", r"exact_int8 is one of auto\|on\|off"),
    ("views=both", r"views is one of all\|single"),
])
def test_a_bad_config_is_refused_in_one_line(text, message, capsys):
    with pytest.raises(ValueError, match=message):
        bench.parse_config(text, DEFAULTS)
    with pytest.raises(SystemExit) as exit_:
        bench.main(["--compare", "", text])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and "error: config" in err[-1]


def test_a_config_naming_no_bundle_is_refused_in_one_line(scene, tmp_path, capsys):
    rec, bundle = scene
    with pytest.raises(SystemExit) as exit_:
        bench.main(["--bundle", str(bundle), "--source", str(rec), "--compare", "",
                    f"bundle={tmp_path / 'nothing'}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and str(tmp_path / "nothing") in err[-1]


def test_the_paired_ratio_and_its_interval():
    a = np.arange(1.0, 101.0)
    same = bench.paired_ratio(a, 2 * a)
    assert same["ratio"] == pytest.approx(2.0)
    assert same["interval90"] == pytest.approx([2.0, 2.0])
    rng = np.random.default_rng(1)
    noisy = bench.paired_ratio(a, a * rng.uniform(1.0, 1.4, a.size))
    lo, hi = noisy["interval90"]
    assert 1.0 < lo < noisy["ratio"] < hi < 1.4


def test_the_exact_int8_knob_reaches_the_sessions(scene):
    _, bundle = scene
    entries = {}
    for choice in ("on", "off"):
        loc = bench._localizer({**DEFAULTS, "bundle": str(bundle), "exact_int8": choice})
        opts = loc.stage1.get_session_options()
        try:
            entries[choice] = opts.get_session_config_entry("session.x64quantprecision")
        except RuntimeError:        # ONNX Runtime: no such entry
            entries[choice] = None
        assert opts.intra_op_num_threads == 1
    assert entries == {"on": "1", "off": None}


def test_auto_runs_a_7_bit_bundle_on_the_fast_kernel_even_where_8_bit_saturates(
        scene, tmp_path, monkeypatch):
    import shutil

    import proteus_edge.core.ort_session as ort_session

    monkeypatch.setattr(ort_session, "int8_pairs_saturate", lambda: True)   # an AVX2-only CPU
    _, bundle = scene
    seven_bit = tmp_path / "bundle-7bit"
    shutil.copytree(bundle, seven_bit)
    manifest = json.loads((seven_bit / "manifest.json").read_text())
    manifest["quantization"] = {"method": "percentile", "per_channel": True, "reduce_range": True}
    (seven_bit / "manifest.json").write_text(json.dumps(manifest))
    entries = {}
    for name, path in (("unrecorded", bundle), ("7-bit", seven_bit)):
        loc = bench._localizer({**DEFAULTS, "bundle": str(path), "exact_int8": "auto"})
        try:
            entries[name] = loc.stage1.get_session_options().get_session_config_entry(
                "session.x64quantprecision")
        except RuntimeError:        # ONNX Runtime: no such entry
            entries[name] = None
    assert entries == {"unrecorded": "1", "7-bit": None}


def test_compare_measures_both_configs_on_the_same_frames(scene, tmp_path, capsys):
    rec, bundle = scene
    out = tmp_path / "compare.json"
    code = bench.main(["--bundle", str(bundle), "--source", str(rec), "--json", str(out),
                       "--compare", "views=single", "threads=2,exact_int8=on"])
    assert code == 0
    result = json.loads(out.read_text())
    assert result == json.loads(capsys.readouterr().out)
    assert result["frames"] == N - bench.WARMUP_FRAMES
    a, b = result["a"], result["b"]
    assert (a["views"], b["views"]) == (1, 2)
    assert b["config"] == {"bundle": str(bundle), "threads": 2, "views": "all",
                           "exact_int8": "on"}
    # every measured frame past the history ran stage 2 on both sides
    assert a["stage2_frames"] == b["stage2_frames"] == result["frames"]
    for side in (a, b):
        assert 0 < side["stage1"]["p50_ms"] <= side["localize"]["p50_ms"] \
            < side["e2e"]["p50_ms"] <= side["e2e"]["p99_ms"]
    ratio = result["b_over_a"]["e2e_p50"]
    assert ratio["ratio"] == pytest.approx(b["e2e"]["p50_ms"] / a["e2e"]["p50_ms"])
    assert ratio["interval90"][0] <= ratio["ratio"] <= ratio["interval90"][1]
    assert 0 < result["cpu_share"] < 3           # of a core, with at most 2 threads
    cpu = result["cpu"]
    assert cpu["model"] and isinstance(cpu["int8_exact_kernels"], bool)
    assert result["commit"] and result["labels"] == ["views=single", "threads=2,exact_int8=on"]

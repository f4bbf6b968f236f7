"""End to end on the tiny fixture dataset: `proteus-edge train` then `proteus-edge eval` under
the three protocols; the models folder satisfies the export/edge contract."""
from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch

from proteus_edge.cli import main as cli
from proteus_edge.model.data import crop_table, load_survey
from proteus_edge.model.stage1 import load_stage1
from proteus_edge.model.stage2 import load_stage2
from proteus_edge.core.xhz import XHZDataset

pytestmark = pytest.mark.slow   # ~45 s: trains both stages on the tiny fixture

FIELDS = ("n", "r1", "r5", "stage1_mean", "stage1_p90", "stage2_mean", "stage2_p90",
          "extrap_mean", "extrap_p90", "pinit_mean", "pinit_p90")


@pytest.fixture(scope="module")
def trained(tiny_xhz, tmp_path_factory):
    out = tmp_path_factory.mktemp("models")
    cache = out / "cache"
    rc = cli(["train", "--data", str(tiny_xhz), "--out", str(out / "M"), "--input-size", "64",
              "--s1-epochs", "1", "--s1-anchors", "96", "--epochs", "2", "--cache", str(cache),
              "--json", str(out / "train.json")])
    assert rc == 0
    return tiny_xhz, out / "M", cache, out


def test_models_folder_contract(trained):
    data, M, _, out = trained
    s1 = json.loads((M / "stage1.json").read_text())
    s2 = json.loads((M / "stage2.json").read_text())
    # the feature: [max; mean] of the 1280-channel last map, then the 2 x 2 grid of the
    # 320-channel map entering conv_head (the training default)
    assert s1["descriptor_dim"] == 512 and s1["feature_dim"] == 2560 + 4 * 320 == 3840
    assert s1["mode"] == "tra" and s1["spatial_grid"] == 2
    assert s1["input_size"] == [64, 64] and s1["normalization"] == "inside"
    assert s2["tau"] == 10.0 and s2["ablate"] is None and s2["feature_dim"] == 3840
    assert s2["yaw_encoding"] == "degrees"      # the paper's azimuths unless asked otherwise
    report = json.loads((M / "train_report.json").read_text())
    assert report == json.loads((out / "train.json").read_text())
    assert len(report["stage1"]["val_r1_by_epoch"]) == 2
    assert len(report["stage2"]["val_mean_m_by_epoch"]) == 2
    m1, m2 = load_stage1(M), load_stage2(M)
    with torch.no_grad():
        d, f = m1(torch.rand(2, 3, 64, 64))
        pos, _, _ = m2(f, torch.stack([f, f, f], 1), torch.zeros(2, 3, 2), torch.zeros(2, 4))
    assert d.shape == (2, 512) and torch.isfinite(pos).all()
    # CoordNorm was fitted on the survey: its positions map into [-1, 1]
    ds = XHZDataset.load(data / "survey")
    xy = np.array([[fr.x, fr.y] for fr in ds.frames()])
    from proteus_edge.core.ship import CoordNorm
    n = CoordNorm.from_dict(s2["coord_norm"]).normalize(xy)
    assert n.min() >= -1 - 1e-9 and n.max() <= 1 + 1e-9


def test_grid_scale_evens_the_two_parts_of_the_feature(trained):
    from proteus_edge.model.encode import survey_features

    data, M, cache, _ = trained
    report = json.loads((M / "train_report.json").read_text())["stage1"]
    assert report["grid_scale"] == json.loads((M / "stage1.json").read_text())["grid_scale"]
    ds = load_survey(data)
    table = crop_table(ds)
    _, feats = survey_features(M, ds, table, cache)
    train = feats[table.split == "train"]
    pooled, grid = (np.linalg.norm(part, axis=1).mean() for part in (train[:, :2560], train[:, 2560:]))
    assert report["grid_scale"] != 1.0 and grid == pytest.approx(pooled, rel=1e-3)


def test_confidence_is_fitted_for_the_views_and_for_the_crop_alone(trained, tmp_path,
                                                                   monkeypatch):
    """The tiny val walk has 6 stage-2 estimates, so the fit's minimum and threshold are
    moved (to 4 and their median error) to give it both outcomes."""
    import shutil

    from proteus_edge.core.policy import confidence_model, predict
    from proteus_edge.model import confidence
    from proteus_edge.model.evaluate import evaluate
    from proteus_edge.model.train import fit_confidence

    data, M, cache, _ = trained
    M2 = shutil.copytree(M, tmp_path / "M")
    pq = evaluate(data, M2, "closed-loop", cache, split="val")["_per_query"]
    estimated = pq["err"]["stage2"][~pq["coarse"]]
    monkeypatch.setattr(confidence, "THRESHOLD_M", float(np.median(estimated)))
    monkeypatch.setattr(confidence, "MIN_FIT_ESTIMATES", 4)
    report = fit_confidence(data, M2, cache)
    assert report["fitted"] and report["single_view"]["fitted"], report
    conf = confidence.load(M2)
    single = conf["single_view"]
    assert single["features"] == conf["features"] and single["weights"] != conf["weights"]
    assert confidence_model(conf, several_views=True) is conf
    assert confidence_model(conf, several_views=False) is single
    # eval with the crop alone reports that model's reliability
    r = evaluate(data, M2, "closed-loop", cache, views=(0,))
    cues, doubt = r["_per_query"]["cues"], r["_per_query"]["doubt"]
    stated = lambda m: np.where(doubt, np.minimum(predict(m, cues), 0.5), predict(m, cues)).mean()
    assert r["view_offsets"] == [0]
    assert r["confidence"]["mean_confidence"] == pytest.approx(stated(single))
    assert r["confidence"]["mean_confidence"] != pytest.approx(stated(conf))
    path = tmp_path / "single.json"
    assert cli(["eval", "--data", str(data), "--models", str(M2), "--protocol", "closed-loop",
                "--single-view", "--cache", str(cache), "--json", str(path)]) == 0
    cli_report = json.loads(path.read_text())
    assert cli_report["view_offsets"] == [0]
    assert cli_report["confidence"]["mean_confidence"] == \
        pytest.approx(r["confidence"]["mean_confidence"])


@pytest.mark.parametrize("protocol", ["xhz", "closed-loop", "separate-run"])
def test_eval_protocols(trained, protocol):
    data, M, cache, out = trained
    path = out / f"eval-{protocol}.json"
    assert cli(["eval", "--data", str(data), "--models", str(M), "--protocol", protocol,
                "--cache", str(cache), "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    assert r["protocol"] == protocol and set(r["decks"]) == {"L0", "L1", "L2", "L3"}
    for entry in list(r["decks"].values()) + [r["mean_over_decks"]]:
        assert set(FIELDS) <= set(entry)
        assert 0 <= entry["r1"] <= entry["r5"] <= 100
        assert all(np.isfinite(entry[k]) for k in FIELDS)
    n_test = {"xhz": 6, "closed-loop": 6, "separate-run": 18}[protocol]   # frames per scene
    assert all(e["n"] == n_test for e in r["decks"].values())
    if protocol == "xhz":
        # with ground-truth history a smooth walk is extrapolated almost exactly: the reason
        # this baseline is reported at all
        assert r["mean_over_decks"]["extrap_mean"] < 0.05
        assert r["n_coarse"] == 0
    else:
        # at least two coarse frames per sequence (more where the tracker restarts), and stage 2
        # ran on the rest
        n = sum(e["n"] for e in r["decks"].values())
        assert 2 * 4 <= r["n_coarse"] < n
        assert 0 <= r["n_confirmed"] <= n - r["n_coarse"]
        assert set(r["over_time"]["stage2"]) >= {"first_quarter_mean", "last_quarter_mean"}
        own = ("own_extrap_mean", "own_pinit_mean", "own_ref_mean", "own_pinit_p90")
        assert all(np.isfinite(r["mean_over_decks"][k]) for k in own)
    assert "| efficientnet_lite0 | tra |" in r["markdown"]
    # the per-query errors are the summary's own: per deck, their mean is the deck's mean
    pq = r["per_query"]
    deck = np.array(pq["deck"])
    n_queries = sum(e["n"] for e in r["decks"].values())
    assert len(pq["seq"]) == len(pq["order"]) == len(deck) == n_queries
    for name in ("stage1", "stage2", "extrap", "pinit"):
        err = np.array(pq["errors_m"][name])
        for d, e in r["decks"].items():
            assert err[deck == d].mean() == pytest.approx(e[f"{name}_mean"], abs=1e-3)
    # the coverage split is over the same frames: on the map and off it
    c, mapped = r["coverage"], np.array(pq["on_map"])
    assert c["n_on_map"] + c["n_off_map"] == n_queries and c["n_on_map"] == mapped.sum()
    stage2 = np.array(pq["errors_m"]["stage2"])
    for part, sel in (("on_map_mean", mapped), ("off_map_mean", ~mapped)):
        assert c[part]["stage2"] == (pytest.approx(stage2[sel].mean(), abs=1e-3) if sel.any()
                                     else None)
    if protocol == "separate-run":      # the whole survey maps the runs' routes, mostly
        assert c["n_on_map"] > 0


def test_an_inspection_run_is_walked_as_one_sequence_across_its_scenes(tiny_xhz):
    """The device carries its track from one deck of a run into the next, so separate-run
    walks a run's scenes as one sequence in timestamp order (per scene without timestamps)."""
    from dataclasses import replace

    from proteus_edge.model.evaluate import run_walk

    table = crop_table(XHZDataset.load(tiny_xhz / "runs" / "run1"), yaws=[0])
    seq, order = run_walk("run1", table)
    assert set(seq) == {"run1"}
    walked = table.scene[np.argsort(order, kind="stable")]
    # the fixture's run walks its decks one after the other, each in one stretch
    assert [scene for scene, _ in itertools.groupby(walked)] == ["008", "011", "012", "018"]
    seq, order = run_walk("run1", replace(table, time_ms=None))
    assert set(seq) == {f"run1/{s}" for s in np.unique(table.scene)}
    assert np.array_equal(order, table.index)


def test_eval_bad_input_is_one_clear_error(trained, tmp_path, capsys):
    data, _, cache, _ = trained
    assert cli(["eval", "--data", str(data), "--models", str(tmp_path / "none"),
                "--cache", str(cache)]) == 2
    assert "stage1.json is missing" in capsys.readouterr().err
    assert cli(["train", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "M")]) == 2
    assert cli(["eval", "--data", str(data), "--models", str(trained[1]), "--protocol",
                "separate-run", "--split", "val", "--cache", str(cache)]) == 2
    assert "--split is for xhz and closed-loop" in capsys.readouterr().err


def test_eval_on_the_val_split_queries_its_frames(trained):
    data, M, cache, out = trained
    path = out / "eval-val.json"
    assert cli(["eval", "--data", str(data), "--models", str(M), "--protocol", "closed-loop",
                "--split", "val", "--cache", str(cache), "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    assert r["split"] == "val" and "val split" in r["markdown"]
    table = crop_table(load_survey(data))
    val = (table.split == "val") & (table.yaw == 0)
    assert r["mean_over_decks"]["n"] == val.sum()
    assert sorted(zip(r["per_query"]["seq"], r["per_query"]["order"])) == \
        sorted(zip(table.scene[val].tolist(), table.index[val].tolist()))


def train_stage2_variant(trained, name: str, *flags: str):
    """Stage 2 alone, one epoch, on the shared stage 1 of `trained`, with extra train flags."""
    data, M, cache, out = trained
    assert cli(["train", "--data", str(data), "--out", str(out / name), "--stage", "2",
                "--stage1-from", str(M), *flags, "--epochs", "1", "--cache", str(cache)]) == 0
    return out / name


def test_ablation_shares_stage1_and_fills_the_ablation_table(trained):
    data, M, cache, out = trained
    M_loc = train_stage2_variant(trained, "M_loc", "--ablate", "loc")
    assert (M_loc / "stage1.pt").read_bytes() == (M / "stage1.pt").read_bytes()
    assert json.loads((M_loc / "stage2.json").read_text())["ablate"] == "loc"
    path = out / "eval-abl.json"
    assert cli(["eval", "--data", str(data), "--models", str(M), str(M_loc),
                "--cache", str(cache), "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    assert "| Full model |" in r["markdown"] and "| w/o Loc |" in r["markdown"]
    assert r["others"][0]["ablate"] == "loc"


def test_yaw_encoding_flag_reaches_the_models_folder_and_eval(trained):
    data, _, cache, out = trained
    M_sc = train_stage2_variant(trained, "M_sincos", "--yaw-encoding", "sincos")
    assert json.loads((M_sc / "stage2.json").read_text())["yaw_encoding"] == "sincos"
    assert load_stage2(M_sc).yaw_encoding == "sincos"
    path = out / "eval-sincos.json"
    assert cli(["eval", "--data", str(data), "--models", str(M_sc), "--cache", str(cache),
                "--json", str(path)]) == 0
    assert np.isfinite(json.loads(path.read_text())["mean_over_decks"]["stage2_mean"])


def test_lookalike_flag_reaches_training_and_the_models_folder(trained):
    M_la = train_stage2_variant(trained, "M_lookalike", "--r1-lookalike", "0.5")
    assert json.loads((M_la / "stage2.json").read_text())["train"]["r1_lookalike"] == 0.5
    report = json.loads((M_la / "train_report.json").read_text())
    assert report["stage2"]["cfg"]["r1_lookalike"] == 0.5
    M_off = train_stage2_variant(trained, "M_default")
    assert json.loads((M_off / "stage2.json").read_text())["train"]["r1_lookalike"] == 0.0


def test_spatial_grid_0_trains_the_papers_feature(trained, capsys):
    data, _, cache, out = trained
    assert cli(["train", "--data", str(data), "--out", str(out / "M_paper"), "--input-size",
                "64", "--mode", "pre", "--spatial-grid", "0", "--epochs", "1",
                "--cache", str(cache)]) == 0
    s1 = json.loads((out / "M_paper" / "stage1.json").read_text())
    assert s1["spatial_grid"] == 0 and s1["feature_dim"] == 2560
    assert json.loads((out / "M_paper" / "stage2.json").read_text())["feature_dim"] == 2560
    assert cli(["train", "--data", str(data), "--out", str(out / "M_bad"),
                "--spatial-grid", "-1", "--cache", str(cache)]) == 2
    assert "spatial grid -1" in capsys.readouterr().err
    # stage 2 alone keeps the folder's stage 1, so asking it for another grid is refused
    assert cli(["train", "--data", str(data), "--out", str(out / "M_paper"), "--stage", "2",
                "--spatial-grid", "2", "--epochs", "1", "--cache", str(cache)]) == 2
    assert "has spatial grid 0, and --stage 2 keeps it" in capsys.readouterr().err


def test_tracker_variants_bench_scores_as_eval_does(trained, tmp_path):
    """bench/tracker_variants.py prepares each protocol once and walks every variant: its
    default row is what `evaluate` reports, and a variant is walked with its own rules."""
    import subprocess
    import sys
    from pathlib import Path

    from proteus_edge.model.evaluate import evaluate

    bench = Path(__file__).resolve().parents[2] / "bench" / "tracker_variants.py"
    data, M, cache, _ = trained
    out = tmp_path / "variants.json"
    run = subprocess.run([sys.executable, str(bench), "--data",
                          str(data), "--models", str(M), "--cache", str(cache), "--variants",
                          'lost_all={"min_similarity": 1.5}', "--json", str(out)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    rows = {(r["variant"], r["protocol"]): r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {(v, p) for v in ("default", "lost_all")
                         for p in ("closed-loop", "separate-run")}
    ref = evaluate(data, M, "closed-loop", cache, split="val")
    assert rows["default", "closed-loop"]["deck_right_pct"] == ref["deck_right"]
    assert rows["default", "closed-loop"]["stage2_mean_m"] == \
        ref["mean_over_decks"]["stage2_mean"]
    # every frame lost: stage 2 never runs, so nothing goes out "ok"
    assert rows["lost_all", "separate-run"]["ok_share"] in (0.0, None)

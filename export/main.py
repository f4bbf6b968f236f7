"""`proteus-edge export`: models folder -> verified bundle for the edge.

    from proteus_edge.export.main import ExportConfig, export
    report = export(ExportConfig(models="models", data="vessel", out="bundle"))

Steps (each measured and written into the report and the manifest):
 1. stage 1 and stage 2 to ONNX fp32; parity torch vs ONNX (descriptor cosine, position diff)
 2. stage 1 to int8 (static QDQ, per-channel, calibrated on survey crops) or fp16
 3. the map: every survey crop's descriptor and feature computed with the *exported* stage 1 at
    the bundle's precision, so the map matches what the edge computes
 4. parity fp32 vs bundle precision: R@1/R@5 and stage-2 mean/p90 per deck (paper protocol);
    the export fails when a paired test over the test queries finds the bundle's stage 1
    worse than fp32 beyond noise and the tolerance, or stage 2's mean error grows past its own
 5. stage 2 to int8 too when that holds accuracy, else fp32 (the report says which and why)
 6. bundle: stage1.onnx, stage2.onnx, map.npz, calib.yaml, selftest/, manifest.json
    (+ signature, + a .tar)
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime
import torch
import yaml
from onnxruntime.transformers.float16 import convert_float_to_float16

from proteus_edge import __version__
from proteus_edge.calib.camera import load_calib
from proteus_edge.calib.shipframe import ShipFrame
from proteus_edge.core.bundle import (MAP_FEATURES_FILE, MAP_INDEX_FILE, pack_bundle,
                                      sign_bundle, write_manifest)
from proteus_edge.core.errors import UserError
from proteus_edge.core.map_search import build_map_index, write_index
from proteus_edge.core.ship import XHZ_DECKS, CoordNorm
from proteus_edge.core.xhz import XHZDataset
from proteus_edge.export import onnx_export as ox
from proteus_edge.export.onnx_models import (OnnxStage1, OnnxStage2Runner,
                                             encode_views_parallel, rgb01_batch)
from proteus_edge.export.quantize import QuantSettings, quantize_model, quiet_onnxruntime
from proteus_edge.export.validate import R1_ALPHA, paired_r1_test, validate_stage1_onnx
from proteus_edge.model import metrics
from proteus_edge.model.data import CropTable, crop_table, history_rows, load_survey, load_view
from proteus_edge.model.evaluate import score, survey_exits, survey_queries
from proteus_edge.model.stage1 import load_stage1, read_stage1_config
from proteus_edge.model.stage2 import load_stage2, read_stage2_config, view_offsets

PRECISIONS = ("int8", "fp16", "fp32")
STAGE2_INT8_PREFIXES = ("/phi", "/self_att", "/cross_att", "/att_mlp")
# The health check (deploy/selftest.py) fails a release whose localize p99 passes the budget,
# the 5 Hz frame period; the target is only reported: over it a robot still localizes every
# frame, and a rollback would leave it an older release or none (docs/experiments.md).
LATENCY_BUDGET_MS = 200.0
LATENCY_TARGET_MS = 50.0
STAGE2_CALIBRATION_TUPLES = 512
PATHS = ("models", "data", "out", "stage1_onnx", "camera", "sign", "tar")


@dataclass(frozen=True)
class ExportConfig:
    """Everything `proteus-edge export` takes, with its defaults."""
    models: Path                         # models folder from `proteus-edge train`
    data: Path                           # the survey: sim output or an XHZ dataset root
    out: Path                            # bundle directory to write
    precision: str = "int8"              # stage 1 in the bundle: int8, fp16 or fp32
    calib_images: int = 256              # survey crops for int8 calibration
    quant: QuantSettings = field(default_factory=QuantSettings)
    stage1_onnx: Path | None = None      # the user's own stage 1 (validated against the contract)
    camera: Path | None = None           # calib.yaml of a perspective camera
    mount_yaw: float = 0.0               # panoramic camera azimuth to the robot's forward axis
    sign: Path | None = None             # ed25519 private key to sign the manifest
    tar: Path | None = None              # also pack the bundle into this reproducible .tar
    release: int | None = None           # the manifest's release (None: core.bundle's default)
    tol_r1: float = 1.0                  # R@1 loss accepted even when real, points
    r1_alpha: float = R1_ALPHA           # the paired R@1 test's one-sided level
    tol_s2_pct: float = 5.0              # max stage-2 mean error increase, %
    threads: int = 2                     # ONNX Runtime threads

    def check(self) -> None:
        if self.precision not in PRECISIONS:
            raise UserError(f"--precision {self.precision}: choose one of "
                            f"{', '.join(PRECISIONS)}")
        if self.calib_images < 1:
            raise UserError("--calib-images must be at least 1")
        if not 0.0 < self.r1_alpha < 0.5:
            raise UserError(f"--r1-alpha {self.r1_alpha}: give a level between 0 and 0.5")
        if self.threads < 1:
            raise UserError("--threads must be at least 1")
        if self.release is not None and self.release < 0:
            raise UserError("--release must be a whole number, 0 or more")


class ExportToleranceError(UserError):
    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report


@dataclass
class Survey:
    """The models' configs and the survey the map is built from."""
    cfg1: dict
    cfg2: dict
    size: tuple[int, int]
    norm: CoordNorm
    views: tuple[int, ...]
    ds: XHZDataset
    table: CropTable


@dataclass
class Map:
    """Descriptors and features of every survey crop, as one stage 1 computes them."""
    desc: np.ndarray
    feat: np.ndarray


def export(config: ExportConfig, log=lambda s: None) -> dict:
    """Build and verify the bundle `config.out`; returns the report (parity, sizes, times).
    Raises ExportToleranceError (with the report) when the precision loses too much."""
    config.check()
    c = replace(config, **{k: Path(v) for k in PATHS if (v := getattr(config, k)) is not None})
    times, t0 = {}, time.monotonic()
    survey = load_inputs(c)
    report: dict = {"models": str(c.models), "data": str(c.data), "out": str(c.out),
                    "precision": c.precision, "quantization": c.quant.to_dict(),
                    "n_reference_crops": len(survey.table)}
    rng = np.random.default_rng(0)        # the calibration subsets, stage 1 then stage 2
    with tempfile.TemporaryDirectory(prefix="proteus-export-") as tmp:
        work = Path(tmp)
        log("stage 1 and stage 2 to ONNX")
        fp32 = export_stage1(c, survey, work, report)
        s2_fp32 = export_stage2(c, survey, work, report)
        times["onnx_export_s"] = time.monotonic() - t0

        t = time.monotonic()
        stage1 = quantize_stage1(c, survey, fp32, work, rng, report)
        times["quantize_s"] = time.monotonic() - t

        t = time.monotonic()
        map32 = encode_map(c, survey, fp32, "fp32")
        mapq = encode_map(c, survey, stage1, c.precision) if stage1 != fp32 else map32
        times["encode_s"] = time.monotonic() - t

        log(f"scoring fp32 and {c.precision} on the test split")
        scores = evaluate_parity(c, survey, map32, mapq, s2_fp32, report)
        stage2 = choose_stage2(c, survey, mapq, s2_fp32, scores[c.precision], work, rng, report)
        map_dtype = choose_map_dtype(survey, mapq, report)
        try:
            check_tolerance(c, report)
        except ExportToleranceError:
            times["total_s"] = time.monotonic() - t0
            report["times"] = times
            raise
        write_bundle(c, survey, stage1, stage2, mapq, map_dtype, scores, report)
    out = c.out
    report["bundle_bytes"] = {f.name: f.stat().st_size for f in sorted(out.iterdir())}
    report["map_bytes_per_1000_crops"] = sum(
        (out / f).stat().st_size for f in ("map.npz", MAP_FEATURES_FILE, MAP_INDEX_FILE)
    ) * 1000 / len(survey.table)
    report["signed"] = c.sign is not None
    if c.tar is not None:
        report["tar"] = str(pack_bundle(out, c.tar))
    times["total_s"] = time.monotonic() - t0
    report["times"] = times
    report["peak_rss_mb"] = {"export": peak_rss_mb(), "encode_workers": peak_rss_mb(True)}
    return report


def peak_rss_mb(workers: bool = False) -> float:
    """The peak resident memory so far of this process, or of its largest finished child
    process (the encoding workers); Linux reports ru_maxrss in KiB."""
    import resource

    who = resource.RUSAGE_CHILDREN if workers else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024


# ---------------------------------------------------------------------- 1. models and data
def load_inputs(c: ExportConfig) -> Survey:
    cfg1, cfg2 = read_stage1_config(c.models), read_stage2_config(c.models)
    ds = load_survey(c.data)
    return Survey(cfg1=cfg1, cfg2=cfg2, size=tuple(int(s) for s in cfg1["input_size"]),
                  norm=CoordNorm.from_dict(cfg2["coord_norm"]), views=view_offsets(cfg2),
                  ds=ds, table=crop_table(ds))


def export_stage1(c: ExportConfig, s: Survey, work: Path, report: dict) -> Path:
    """Stage 1 as fp32 ONNX: the user's file (checked against stage 2) or torch's export,
    compared with torch on a few survey crops."""
    fp32 = work / "stage1.fp32.onnx"
    picks = np.linspace(0, len(s.table) - 1, 8).astype(int)
    samples = rgb01_batch([load_view(s.ds, s.table.views[i], s.size[0]) for i in picks])
    if c.stage1_onnx is not None:
        report["user_stage1"] = validate_stage1_onnx(c.stage1_onnx, s.size, samples)
        # Stage 2 reads stage 1's feature output: it must have been trained on this model.
        user_dim, s2_dim = report["user_stage1"]["feature_dim"], int(s.cfg2["feature_dim"])
        if user_dim != s2_dim:
            raise UserError(
                f"{c.stage1_onnx}: its 'feature' output has {user_dim} values but the stage 2 "
                f"in {c.models} was trained on {s2_dim}-value features; train stage 2 on this "
                f"model's features (proteus-edge train --stage 2) before exporting it")
        shutil.copyfile(c.stage1_onnx, fp32)
        return fp32
    s1 = load_stage1(c.models)
    ox.export_stage1(s1, fp32, s.size)
    with torch.no_grad():
        td, _ = s1(torch.from_numpy(samples))
    od, _ = OnnxStage1(fp32, c.threads)(samples)
    report["parity_torch_onnx"] = {"descriptor_cos_min": float((td.numpy() * od).sum(1).min())}
    return fp32


def export_stage2(c: ExportConfig, s: Survey, work: Path, report: dict) -> Path:
    """Stage 2 as fp32 ONNX, its positions compared with torch's on an example batch."""
    s2 = load_stage2(c.models)
    dim = int(s.cfg2["feature_dim"])
    s2_fp32 = ox.export_stage2(s2, work / "stage2.fp32.onnx", dim)
    ex = ox.stage2_example(dim, 16)
    with torch.no_grad():
        tpos = s2(*ex)[0].numpy()
    opos = OnnxStage2Runner(s2_fp32, s.norm).sess.run(["position"], dict(zip(
        ox.STAGE2_INPUTS, [e.numpy() for e in ex])))[0]
    report.setdefault("parity_torch_onnx", {})["stage2_position_diff_m_max"] = \
        float(np.linalg.norm((tpos - opos) * s.norm.scale / 2, axis=1).max())
    return s2_fp32


# ---------------------------------------------------------------------- 2. precision
def quantize_stage1(c: ExportConfig, s: Survey, fp32: Path, work: Path, rng,
                    report: dict) -> Path:
    """Stage 1 at the bundle's precision: int8 calibrated on train-split crops, fp16, or the
    fp32 file itself."""
    if c.precision == "fp32":
        return fp32
    if c.precision == "fp16":
        path = work / "stage1.fp16.onnx"
        onnx.save(convert_float_to_float16(onnx.load(str(fp32)), keep_io_types=True), str(path))
        return path
    train_rows = np.flatnonzero(s.table.split == "train")
    n_cal = min(c.calib_images, len(train_rows))
    rows = np.sort(rng.choice(train_rows, n_cal, replace=False))
    calib = rgb01_batch([load_view(s.ds, s.table.views[r], s.size[0]) for r in rows])
    prepared = ox.prepare_for_quantization(fp32, work / "stage1.prep.onnx")
    report["calibration_images"] = n_cal
    return quantize_model(prepared, work / "stage1.int8.onnx", calib, c.quant,
                          description=f"stage 1 int8 calibration, {n_cal} crops")


# ---------------------------------------------------------------------- 3. the map
def encode_map(c: ExportConfig, s: Survey, stage1: Path, precision: str) -> Map:
    """Every survey crop through `stage1`: `c.threads` processes of one ONNX Runtime thread
    each, over chunks of the crop table."""
    with quiet_onnxruntime():    # an fp16 graph gets constant-folding notes from ORT
        desc, feat = encode_views_parallel(stage1, s.ds, s.table.views, s.size[0], c.threads,
                                           description=f"map, {precision} stage 1")
    return Map(desc, feat)


def choose_map_dtype(s: Survey, m: Map, report: dict):
    """float16 storage when it leaves pooled R@1 unchanged, else float32."""
    def pooled_r1(desc):
        q = survey_queries(s.table, desc, m.feat, "test", s.views)
        top = metrics.retrieve(q["q_desc"], q["db_desc"], k=1)[0]
        return metrics.recall_at(q["q_xy"], q["db_xy"], top, 1).mean() * 100

    r1_full = pooled_r1(m.desc)
    r1_half = pooled_r1(m.desc.astype(np.float16).astype(np.float32))
    map_dtype = np.float16 if r1_half == r1_full else np.float32
    report["map_storage"] = {"dtype": np.dtype(map_dtype).name, "r1_float32": r1_full,
                             "r1_float16": r1_half}
    return map_dtype


# ---------------------------------------------------------------------- 4.-5. parity
def _xhz_scores(table, desc, feats, runner, views) -> tuple[dict, dict]:
    """The paper's test protocol, scored by model/evaluate.py's code on these arrays: the
    summary and the per-query arrays."""
    return score("xhz", table, feats, runner, survey_queries(table, desc, feats, "test", views))


def _change(a: dict, b: dict) -> dict:
    """Per deck: R@1/R@5 change in points and stage-2 mean/p90 change (relative) from a to b."""
    out = {}
    for deck in list(a["decks"]) + ["mean_over_decks"]:
        ea = a["decks"][deck] if deck in a["decks"] else a["mean_over_decks"]
        eb = b["decks"][deck] if deck in b["decks"] else b["mean_over_decks"]
        out[deck] = {"r1_change": eb["r1"] - ea["r1"], "r5_change": eb["r5"] - ea["r5"],
                     "stage2_mean_change_pct": 100 * (eb["stage2_mean"] / ea["stage2_mean"] - 1),
                     "stage2_p90_change_pct": 100 * (eb["stage2_p90"] / ea["stage2_p90"] - 1)}
    return out


def evaluate_parity(c: ExportConfig, s: Survey, map32: Map, mapq: Map, s2_fp32: Path,
                    report: dict) -> dict:
    """fp32 vs the bundle's stage 1, both through the fp32 stage 2; returns both scores."""
    runner32 = OnnxStage2Runner(s2_fp32, s.norm, c.threads)
    score32, per32 = _xhz_scores(s.table, map32.desc, map32.feat, runner32, s.views)
    scoreq, perq = _xhz_scores(s.table, mapq.desc, mapq.feat, runner32, s.views)
    report["eval_fp32"], report[f"eval_{c.precision}"] = score32, scoreq
    change = _change(score32, scoreq)
    report["parity_precision"] = change
    # R@1 is judged query by query over every deck's test queries (one deck's are too few
    # to judge alone, docs/experiments.md), stage 2 on the mean over decks; the per-deck
    # changes are reported beside them.
    r1_test = paired_r1_test(per32["hit1"], perq["hit1"], c.r1_alpha, c.tol_r1)
    report["tolerance"] = {"r1_points": c.tol_r1, "stage2_mean_pct": c.tol_s2_pct,
                           "r1_test": r1_test,
                           "stage2_mean_change_pct":
                               change["mean_over_decks"]["stage2_mean_change_pct"]}
    return {"fp32": score32, c.precision: scoreq}


def choose_stage2(c: ExportConfig, s: Survey, mapq: Map, s2_fp32: Path, scoreq: dict,
                  work: Path, rng, report: dict) -> Path:
    """Stage 2 at int8 (the visual path only) when that holds its mean error, else fp32."""
    report["stage2_precision"] = "fp32"
    if c.precision != "int8":
        return s2_fp32
    # Calibration tuples as the paper trains: four adjacent frames of one yaw.
    t = s.table
    p1, p2, p3 = history_rows(t)
    rows = np.flatnonzero((t.split == "train") & (p1 >= 0) & (p2 >= 0) & (p3 >= 0))
    rows = np.sort(rng.choice(rows, min(STAGE2_CALIBRATION_TUPLES, len(rows)), replace=False))
    refs = [p1[rows], p2[rows], p3[rows]]
    cal2 = {"query_feature": mapq.feat[rows],
            "ref_features": np.stack([mapq.feat[r] for r in refs], 1),
            "ref_positions": s.norm.normalize(np.stack([t.xy[r] for r in refs], 1)),
            "azimuths": np.repeat(t.yaw[rows][:, None], 4, 1).astype(np.float32)}
    # Only the visual path (phi, attention, f_att MLP): 8-bit steps on positions or pair
    # descriptors would be decimetres to metres on a ship-sized normalization.
    s2_int8 = quantize_model(s2_fp32, work / "stage2.int8.onnx", cal2, replace(
        c.quant, method="minmax", only_prefixes=STAGE2_INT8_PREFIXES, exclude=(),
        float_first_convs=0), description=f"stage 2 int8 calibration, {len(rows)} tuples")
    score_s2q = _xhz_scores(t, mapq.desc, mapq.feat, OnnxStage2Runner(s2_int8, s.norm, c.threads),
                            s.views)[0]
    loss = 100 * (score_s2q["mean_over_decks"]["stage2_mean"]
                  / scoreq["mean_over_decks"]["stage2_mean"] - 1)
    report["stage2_int8_mean_change_pct"] = loss
    if loss <= c.tol_s2_pct / 2:   # leave most of the budget to stage 1
        report["stage2_precision"] = "int8"
        report["stage2_precision_why"] = f"int8 changes stage-2 mean error by {loss:+.2f} %"
        return s2_int8
    report["stage2_precision_why"] = (f"int8 would change stage-2 mean error by {loss:+.2f} % "
                                      f"(> {c.tol_s2_pct / 2:.1f} %); stage 2 is small, fp32 "
                                      f"costs little")
    return s2_fp32


def check_tolerance(c: ExportConfig, report: dict) -> None:
    tol = report["tolerance"]
    r1, loss_s2 = tol["r1_test"], tol["stage2_mean_change_pct"]
    if c.precision != "fp32" and (r1["verdict"] == "refuse" or loss_s2 > c.tol_s2_pct):
        report["failed"] = True
        lo, hi = r1["r1_change_interval"]
        raise ExportToleranceError(
            f"{c.precision} stage 1 changes R@1 by {r1['r1_change']:+.1f} points over "
            f"{r1['n']} test queries ({r1['b_fp32_only']} right only in fp32, "
            f"{r1['c_int8_only']} only in {c.precision}; McNemar p {r1['p_value']:.3g}, "
            f"{100 * r1['interval_level']:.0f} % interval {lo:+.1f}..{hi:+.1f}) and stage-2 "
            f"mean error by {loss_s2:+.1f} % over the decks (refused below p {c.r1_alpha:g} "
            f"with a loss over {c.tol_r1} points, or over {c.tol_s2_pct} %); try "
            f"--float-first-convs 1 --quant-method minmax (the 3-channel stem in float: more "
            f"exact, a little slower), or --precision fp32",
            report)


# ---------------------------------------------------------------------- 6. the bundle
def write_bundle(c: ExportConfig, s: Survey, stage1: Path, stage2: Path, mapq: Map, map_dtype,
                 scores: dict, report: dict) -> None:
    """Every bundle file, built beside `c.out` and renamed in (an old bundle there goes)."""
    stage = c.out.with_name(c.out.name + f".tmp{os.getpid()}")
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    try:
        shutil.copyfile(stage1, stage / "stage1.onnx")
        shutil.copyfile(stage2, stage / "stage2.onnx")
        index = _write_map(stage, s, mapq, map_dtype, report)
        selftest = _write_selftest_frames(stage, s.ds, s.table, s.size[0],
                                          panorama=c.camera is None)
        _write_calib(stage / "calib.yaml", c.camera,
                     ShipFrame(decks=XHZ_DECKS, norm=s.norm).to_dict(), c.mount_yaw)
        write_manifest(stage, _manifest_fields(c, s, mapq, map_dtype, selftest, scores, report,
                                               index))
        if c.sign is not None:
            sign_bundle(stage, c.sign)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if c.out.exists():
        old = c.out.with_name(c.out.name + f".old{os.getpid()}")
        os.replace(c.out, old)
        os.replace(stage, c.out)
        shutil.rmtree(old)
    else:
        c.out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(stage, c.out)


def _write_map(stage: Path, s: Survey, m: Map, dtype, report: dict) -> dict:
    """map.npz, the stage-2 features as an uncompressed .npy (the edge reads one row per
    frame) and the retrieval index over the crop descriptors as stored; returns the manifest's
    map index entry. The index build's time and peak memory go into the report."""
    t = s.table
    source_ids = np.array([f"{v.frame.scene}_{v.frame.frame}/yaw_{v.yaw}" for v in t.views])
    desc = m.desc.astype(dtype)
    partners = t.partners(s.views).astype(np.int32)
    with open(stage / "map.npz", "wb") as fh:
        np.savez(fh, descriptors=desc, positions=t.xy.astype(np.float32),
                 yaw=t.yaw.astype(np.int16),
                 deck=np.array([XHZ_DECKS.by_name(d).index for d in t.deck], np.int8),
                 source_ids=source_ids, view_partners=partners)
    np.save(stage / MAP_FEATURES_FILE, np.ascontiguousarray(m.feat.astype(dtype)))
    t0 = time.monotonic()
    index, layout = build_map_index(desc)
    write_index(index, stage / MAP_INDEX_FILE)
    report["map_index"] = {**layout, "build_s": time.monotonic() - t0,
                           "bytes": (stage / MAP_INDEX_FILE).stat().st_size,
                           "peak_rss_mb_after": peak_rss_mb()}
    return {"file": MAP_INDEX_FILE, **layout, "view_offsets_deg": list(s.views)}


def _manifest_fields(c: ExportConfig, s: Survey, m: Map, map_dtype, selftest: list[dict],
                     scores: dict, report: dict, index: dict) -> dict:
    h, w = s.size
    d_dim, f_dim = int(m.desc.shape[1]), int(m.feat.shape[1])
    confidence = c.models / "confidence.json"
    return {
        **({"release": c.release} if c.release is not None else {}),   # else write_manifest's
        "precision": c.precision, "stage2_precision": report["stage2_precision"],
        "contract": {
            "stage1": {"inputs": {"image": ["N", 3, h, w]}, "color": "RGB",
                       "range": [0.0, 1.0], "normalization": "in_graph",
                       "outputs": {"descriptor": ["N", d_dim], "feature": ["N", f_dim]}},
            "stage2": {"inputs": {"query_feature": ["N", f_dim],
                                  "ref_features": ["N", 3, f_dim],
                                  "ref_positions": ["N", 3, 2], "azimuths": ["N", 4]},
                       "outputs": {"position": ["N", 2], "p_init": ["N", 2],
                                   "weights": ["N", 3]},
                       "positions": "normalized (coord_norm)", "azimuth_unit": "deg"}},
        "crop": {"hfov_deg": 120.0, "width": w, "height": h},
        "coord_norm": s.norm.to_dict(), "decks": XHZ_DECKS.to_dict(),
        # where the survey walked from deck to deck (metres): the edge tracker's deck-exit
        # rule refuses a deck change far from them
        "deck_exits": {d: np.round(v, 3).tolist() for d, v in survey_exits(s.table).items()},
        "calibration": {"panorama_mount_yaw_deg": float(c.mount_yaw),
                        "camera": c.camera is not None},
        "map": {"n": len(s.table), "dtype": np.dtype(map_dtype).name,
                "descriptor_dim": d_dim, "feature_dim": f_dim,
                "features_file": MAP_FEATURES_FILE, "index": index},
        # panorama queries retrieve with these views (proteus_edge.core.views; map.npz
        # view_partners); a perspective camera has one view and uses the crop descriptors
        "retrieval": {"view_offsets_deg": list(s.views)},
        "latency_budget_ms": LATENCY_BUDGET_MS, "latency_target_ms": LATENCY_TARGET_MS,
        "selftest": selftest,
        # The calibrated confidence model of training (model/confidence.py), numpy-evaluable
        # on the device from stage 2's p_init and weights outputs.
        "confidence": json.loads(confidence.read_text()) if confidence.is_file() else None,
        "parity": {"torch_onnx": report["parity_torch_onnx"],
                   "precision": report["parity_precision"],
                   "r1_test": report["tolerance"]["r1_test"],
                   "fp32": scores["fp32"]["mean_over_decks"],
                   c.precision: scores[c.precision]["mean_over_decks"],
                   "stage2_precision": report["stage2_precision"]},
        "quantization": c.quant.to_dict() if c.precision == "int8" else None,
        "models": {"stage1": _portable_stage1_config(s.cfg1), "stage2": dict(s.cfg2)},
        "producer": _versions(),
    }


def _portable_stage1_config(cfg1: dict) -> dict:
    """Stage 1's config with its weights file named by file name and sha256: the builder's
    path means nothing on the robot and would make the bundle depend on where it was built."""
    source = cfg1.get("weights_source") or ""
    if source in ("", "random"):
        return dict(cfg1)
    path = Path(source)
    cfg = {**cfg1, "weights_source": path.name}
    if path.is_file():
        cfg["weights_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return cfg


def _versions() -> dict:
    return {"proteus_edge": __version__, "torch": torch.__version__.split("+")[0],
            "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}


def _write_calib(path: Path, camera: Path | None, ship_frame: dict, mount_yaw: float) -> None:
    doc = {"format": "proteus-edge-calib/1", "panorama": {"mount_yaw_deg": float(mount_yaw)},
           "ship_frame": ship_frame}
    if camera is not None:
        doc["camera"] = load_calib(camera)[0].to_dict()
    path.write_text("# proteus-edge calibration carried by the bundle\n"
                    + yaml.safe_dump(doc, sort_keys=True, default_flow_style=None))


def _write_selftest_frames(stage: Path, ds, table, size: int, n: int = 3,
                           panorama: bool = True) -> list[dict]:
    """A few consecutive recorded frames (test split) that `proteus-edge selftest` localizes on
    the robot after flashing: enough frames for stage 2's history to fill. For a 360° camera
    (`panorama`), where the survey has the frame's panorama, that file goes in as it was
    recorded ("kind": "pano"), so the health check runs the camera's path (every retrieval
    view, the crops cut on the device) and times it; for a perspective camera, or without the
    panorama, the yaw-0 crop ("kind": "crop", one view, as a perspective camera retrieves)."""
    rows = np.flatnonzero((table.split == "test") & (table.yaw == 0))
    for scene in dict.fromkeys(table.scene[rows]):
        seq = rows[table.scene[rows] == scene]
        if len(seq) >= n:
            break
    else:
        seq = rows
    (stage / "selftest").mkdir()
    frames = []
    for k, r in enumerate(seq[:n]):
        name = f"selftest/{k:03d}.jpg"
        recorded = ds.pano_path(table.views[r].frame)
        as_pano = panorama and recorded.is_file()
        if as_pano:
            shutil.copyfile(recorded, stage / name)
        else:
            rgb = load_view(ds, table.views[r], size)
            cv2.imwrite(str(stage / name), np.ascontiguousarray(rgb[:, :, ::-1]),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
        # the survey's panoramas are the map's own: their yaw 0 is the map's azimuth 0
        frames.append({"image": name, "kind": "pano" if as_pano else "crop",
                       "x": float(table.xy[r, 0]), "y": float(table.xy[r, 1]),
                       "deck": str(table.deck[r]), "azimuth_deg": 0.0,
                       "t_ms": int(table.views[r].frame.timestamp_ms)})
    return frames

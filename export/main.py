"""`proteus-edge export`: models folder -> verified bundle for the edge.

Steps (each measured and written into the report and the manifest):
 1. stage 1 and stage 2 to ONNX fp32; parity torch vs ONNX (descriptor cosine, position diff)
 2. stage 1 to int8 (static QDQ, per-channel, calibrated on survey crops) or fp16
 3. the map: every survey crop's descriptor and feature computed with the *exported* stage 1 at
    the bundle's precision, so the map matches what the edge computes
 4. parity fp32 vs bundle precision: R@1/R@5 and stage-2 mean/p90 per deck (paper protocol);
    the export fails when int8 loses more than the tolerance
 5. stage 2 to int8 too when that holds accuracy, else fp32 (the report says which and why)
 6. bundle: stage1.onnx, stage2.onnx, map.npz, calib.yaml, manifest.json (+ signature)
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from proteus_edge.core.errors import UserError
from proteus_edge.export.onnx_models import OnnxStage1, OnnxStage2Runner, rgb01_batch
from proteus_edge.export.quantize import QuantSettings, quantize_model

PRECISIONS = ("int8", "fp16", "fp32")
STAGE2_INT8_PREFIXES = ("/phi", "/self_att", "/cross_att", "/att_mlp")
# The health check (deploy/selftest.py) fails a release whose localize p99 passes the budget:
# the 5 Hz frame period, beyond which the loop drops frames. The edge issue's target, 50 ms on
# one core, is reported beside it: a robot over it still localizes every frame, and rolling it
# back would leave it with an older release or none (on an AVX2-only CPU without VNNI, where
# int8 is hardly faster than fp32, `proteus-edge selftest` on the demo bundle with its front +
# back views gave p50 49-50 ms, p99 53-57 ms on one core).
LATENCY_BUDGET_MS = 200.0
LATENCY_TARGET_MS = 50.0


def _versions() -> dict:
    import onnx
    import onnxruntime
    import torch

    from proteus_edge import __version__

    return {"proteus_edge": __version__, "torch": torch.__version__.split("+")[0],
            "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}


def _xhz_scores(table, desc, feats, runner, views) -> dict:
    """The paper's test protocol, scored by model/evaluate.py's code on these arrays."""
    from proteus_edge.model.evaluate import score, survey_queries

    return score("xhz", table, feats, runner, survey_queries(table, desc, feats, "test", views))[0]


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


def _write_calib(path: Path, camera: Path | None, ship_frame: dict, mount_yaw: float) -> None:
    import yaml

    doc = {"format": "proteus-edge-calib/1", "panorama": {"mount_yaw_deg": float(mount_yaw)},
           "ship_frame": ship_frame}
    if camera is not None:
        from proteus_edge.calib.camera import load_calib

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
    import cv2

    from proteus_edge.model.data import load_view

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


def export(models: Path, data: Path, out: Path, precision: str = "int8", calib_images: int = 256,
           sign: Path | None = None, stage1_onnx: Path | None = None,
           quant: QuantSettings = QuantSettings(), tol_r1: float = 1.0, tol_s2_pct: float = 5.0,
           threads: int = 2, camera: Path | None = None, mount_yaw: float = 0.0,
           log=lambda s: None) -> dict:
    import torch

    from proteus_edge.core.ship import CoordNorm, XHZ_DECKS
    from proteus_edge.calib.shipframe import ShipFrame
    from proteus_edge.export import onnx_export as ox
    from proteus_edge.core.bundle import sign_bundle, write_manifest
    from proteus_edge.export.validate import validate_stage1_onnx
    from proteus_edge.model.data import crop_table, load_survey, load_view
    from proteus_edge.model.evaluate import survey_exits
    from proteus_edge.model.stage1 import load_stage1, read_stage1_config
    from proteus_edge.model.stage2 import load_stage2, read_stage2_config, view_offsets

    if precision not in PRECISIONS:
        raise UserError(f"--precision {precision}: choose one of {', '.join(PRECISIONS)}")
    models, data, out = Path(models), Path(data), Path(out)
    times, t0 = {}, time.monotonic()
    cfg1, cfg2 = read_stage1_config(models), read_stage2_config(models)
    size = tuple(int(s) for s in cfg1["input_size"])
    norm = CoordNorm.from_dict(cfg2["coord_norm"])
    views = view_offsets(cfg2)
    ds = load_survey(data)
    table = crop_table(ds)
    work = Path(tempfile.mkdtemp(prefix="proteus-export-"))
    report: dict = {"models": str(models), "data": str(data), "out": str(out),
                    "precision": precision, "quantization": quant.to_dict(),
                    "n_reference_crops": len(table)}
    try:
        # 1. ONNX fp32 + parity with torch
        fp32 = work / "stage1.fp32.onnx"
        samples = rgb01_batch([load_view(ds, table.views[i], size[0])
                               for i in np.linspace(0, len(table) - 1, 8).astype(int)])
        if stage1_onnx is not None:
            report["user_stage1"] = validate_stage1_onnx(stage1_onnx, size, samples)
            # Stage 2 reads stage 1's feature output: it must have been trained on this model.
            user_dim, s2_dim = report["user_stage1"]["feature_dim"], int(cfg2["feature_dim"])
            if user_dim != s2_dim:
                raise UserError(
                    f"{stage1_onnx}: its 'feature' output has {user_dim} values but the stage 2 "
                    f"in {models} was trained on {s2_dim}-value features; train stage 2 on this "
                    f"model's features (proteus-edge train --stage 2) before exporting it")
            shutil.copyfile(stage1_onnx, fp32)
        else:
            s1 = load_stage1(models)
            ox.export_stage1(s1, fp32, size)
            with torch.no_grad():
                td, _ = s1(torch.from_numpy(samples))
            od, _ = OnnxStage1(fp32, threads)(samples)
            report["parity_torch_onnx"] = {"descriptor_cos_min": float((td.numpy() * od).sum(1).min())}
        s2 = load_stage2(models)
        s2_fp32 = ox.export_stage2(s2, work / "stage2.fp32.onnx", int(cfg2["feature_dim"]))
        ex = ox.stage2_example(int(cfg2["feature_dim"]), 16)
        with torch.no_grad():
            tpos = s2(*ex)[0].numpy()
        opos = OnnxStage2Runner(s2_fp32, norm).sess.run(["position"], dict(zip(
            ox.STAGE2_INPUTS, [e.numpy() for e in ex])))[0]
        report.setdefault("parity_torch_onnx", {})["stage2_position_diff_m_max"] = \
            float(np.linalg.norm((tpos - opos) * norm.scale / 2, axis=1).max())
        times["onnx_export_s"] = time.monotonic() - t0

        # 2. bundle-precision stage 1
        t = time.monotonic()
        rng = np.random.default_rng(0)
        train_rows = np.flatnonzero(table.split == "train")
        n_cal = min(calib_images, len(train_rows))
        if precision == "int8":
            rows = np.sort(rng.choice(train_rows, n_cal, replace=False))
            log(f"calibrating int8 on {n_cal} survey crops ({quant.method})")
            calib = rgb01_batch([load_view(ds, table.views[r], size[0]) for r in rows])
            prepared = ox.prepare_for_quantization(fp32, work / "stage1.prep.onnx")
            stage1_path = quantize_model(prepared, work / "stage1.int8.onnx", calib, quant)
            report["calibration_images"] = n_cal
        elif precision == "fp16":
            import onnx
            from onnxruntime.transformers.float16 import convert_float_to_float16

            stage1_path = work / "stage1.fp16.onnx"
            onnx.save(convert_float_to_float16(onnx.load(str(fp32)), keep_io_types=True),
                      str(stage1_path))
        else:
            stage1_path = fp32
        times["quantize_s"] = time.monotonic() - t

        # 3. encode every reference crop with fp32 and the bundle model
        t = time.monotonic()
        desc32, feat32 = OnnxStage1(fp32, threads).encode_views(ds, table.views, size[0],
                                                                description="map, fp32 stage 1")
        if stage1_path != fp32:
            descq, featq = OnnxStage1(stage1_path, threads).encode_views(
                ds, table.views, size[0], description=f"map, {precision} stage 1")
        else:
            descq, featq = desc32, feat32
        times["encode_s"] = time.monotonic() - t

        # 4. parity fp32 vs bundle precision (stage-2 fp32 in both)
        runner32 = OnnxStage2Runner(s2_fp32, norm, threads)
        score32 = _xhz_scores(table, desc32, feat32, runner32, views)
        scoreq = _xhz_scores(table, descq, featq, runner32, views)
        report["eval_fp32"], report[f"eval_{precision}"] = score32, scoreq
        change = _change(score32, scoreq)
        report["parity_precision"] = change
        # The tolerance holds on the figures averaged over decks: one deck has only ~50 test
        # queries on the demo vessel (one query = 2 points), too few to judge alone; the
        # per-deck changes are reported beside it.
        loss_r1 = -change["mean_over_decks"]["r1_change"]
        loss_s2 = change["mean_over_decks"]["stage2_mean_change_pct"]

        # 5. stage 2 at int8 when it holds accuracy
        stage2_path, report["stage2_precision"] = s2_fp32, "fp32"
        if precision == "int8":
            from proteus_edge.model.data import history_rows

            # Calibration tuples as the paper trains: four adjacent frames of one yaw.
            p1, p2, p3 = history_rows(table)
            rows = np.flatnonzero((table.split == "train") & (p1 >= 0) & (p2 >= 0) & (p3 >= 0))
            rows = np.sort(rng.choice(rows, min(512, len(rows)), replace=False))
            refs = [p1[rows], p2[rows], p3[rows]]
            cal2 = {"query_feature": featq[rows],
                    "ref_features": np.stack([featq[r] for r in refs], 1),
                    "ref_positions": norm.normalize(np.stack([table.xy[r] for r in refs], 1)),
                    "azimuths": np.repeat(table.yaw[rows][:, None], 4, 1).astype(np.float32)}
            # Only the visual path (phi, attention, f_att MLP): 8-bit steps on positions or
            # pair descriptors would be decimetres to metres on a ship-sized normalization.
            s2_int8 = quantize_model(s2_fp32, work / "stage2.int8.onnx", cal2, replace(
                quant, method="minmax", only_prefixes=STAGE2_INT8_PREFIXES, exclude=(),
                float_first_convs=0))
            score_s2q = _xhz_scores(table, descq, featq, OnnxStage2Runner(s2_int8, norm, threads),
                                    views)
            loss = 100 * (score_s2q["mean_over_decks"]["stage2_mean"]
                          / scoreq["mean_over_decks"]["stage2_mean"] - 1)
            report["stage2_int8_mean_change_pct"] = loss
            if loss <= tol_s2_pct / 2:   # leave most of the budget to stage 1
                stage2_path, report["stage2_precision"] = s2_int8, "int8"
                report["stage2_precision_why"] = f"int8 changes stage-2 mean error by {loss:+.2f} %"
            else:
                report["stage2_precision_why"] = (f"int8 would change stage-2 mean error by "
                                                  f"{loss:+.2f} % (> {tol_s2_pct / 2:.1f} %); "
                                                  f"stage 2 is small, fp32 costs little")

        # map storage: float16 when R@1 is unchanged (measured)
        from proteus_edge.model import metrics
        from proteus_edge.model.evaluate import survey_queries

        def pooled_r1(desc):
            Q = survey_queries(table, desc, featq, "test", views)
            top = metrics.retrieve(Q["q_desc"], Q["db_desc"], k=1)[0]
            return metrics.recall_at(Q["q_xy"], Q["db_xy"], top, 1).mean() * 100

        r1_full = pooled_r1(descq)
        r1_half = pooled_r1(descq.astype(np.float16).astype(np.float32))
        map_dtype = np.float16 if r1_half == r1_full else np.float32
        report["map_storage"] = {"dtype": np.dtype(map_dtype).name, "r1_float32": r1_full,
                                 "r1_float16": r1_half}

        tolerance = {"r1_points": tol_r1, "stage2_mean_pct": tol_s2_pct,
                     "r1_loss": loss_r1, "stage2_mean_change_pct": loss_s2}
        report["tolerance"] = tolerance
        if precision != "fp32" and (loss_r1 > tol_r1 or loss_s2 > tol_s2_pct):
            report["failed"] = True
            times["total_s"] = time.monotonic() - t0
            report["times"] = times
            raise ExportToleranceError(
                f"{precision} stage 1 loses {loss_r1:.1f} points of R@1 and changes stage-2 "
                f"mean error by {loss_s2:+.1f} % over the decks (tolerance {tol_r1} points, "
                f"{tol_s2_pct} %); try --float-first-convs 1 --quant-method minmax (the "
                f"3-channel stem in float: more exact, a little slower), or --precision fp32",
                report)

        # 6. the bundle, built beside its final place and renamed in
        stage = out.with_name(out.name + f".tmp{os.getpid()}")
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
        shutil.copyfile(stage1_path, stage / "stage1.onnx")
        shutil.copyfile(stage2_path, stage / "stage2.onnx")
        source_ids = np.array([f"{v.frame.scene}_{v.frame.frame}/yaw_{v.yaw}" for v in table.views])
        with open(stage / "map.npz", "wb") as fh:
            np.savez(fh, descriptors=descq.astype(map_dtype), features=featq.astype(map_dtype),
                     positions=table.xy.astype(np.float32), yaw=table.yaw.astype(np.int16),
                     deck=np.array([XHZ_DECKS.by_name(d).index for d in table.deck], np.int8),
                     source_ids=source_ids,
                     view_partners=table.partners(views).astype(np.int32))
        selftest = _write_selftest_frames(stage, ds, table, size[0], panorama=camera is None)
        _write_calib(stage / "calib.yaml", camera, ShipFrame(decks=XHZ_DECKS, norm=norm).to_dict(),
                     mount_yaw)
        fields = {
            "precision": precision, "stage2_precision": report["stage2_precision"],
            "contract": {
                "stage1": {"inputs": {"image": ["N", 3, size[0], size[1]]}, "color": "RGB",
                           "range": [0.0, 1.0], "normalization": "in_graph",
                           "outputs": {"descriptor": ["N", int(descq.shape[1])],
                                       "feature": ["N", int(featq.shape[1])]}},
                "stage2": {"inputs": {"query_feature": ["N", int(featq.shape[1])],
                                      "ref_features": ["N", 3, int(featq.shape[1])],
                                      "ref_positions": ["N", 3, 2], "azimuths": ["N", 4]},
                           "outputs": {"position": ["N", 2], "p_init": ["N", 2],
                                       "weights": ["N", 3]},
                           "positions": "normalized (coord_norm)", "azimuth_unit": "deg"}},
            "crop": {"hfov_deg": 120.0, "width": size[1], "height": size[0]},
            "coord_norm": norm.to_dict(), "decks": XHZ_DECKS.to_dict(),
            # where the survey walked from deck to deck (metres): the edge tracker's deck-exit
            # rule refuses a deck change far from them
            "deck_exits": {d: np.round(v, 3).tolist() for d, v in survey_exits(table).items()},
            "calibration": {"panorama_mount_yaw_deg": float(mount_yaw),
                            "camera": camera is not None},
            "map": {"n": len(table), "dtype": np.dtype(map_dtype).name,
                    "descriptor_dim": int(descq.shape[1]), "feature_dim": int(featq.shape[1])},
            # panorama queries retrieve with these views (proteus_edge.core.views; map.npz
            # view_partners); a perspective camera has one view and uses the crop descriptors
            "retrieval": {"view_offsets_deg": list(views)},
            "latency_budget_ms": LATENCY_BUDGET_MS, "latency_target_ms": LATENCY_TARGET_MS,
            "selftest": selftest,
            # The calibrated confidence model of training (model/confidence.py), numpy-evaluable
            # on the device from stage 2's p_init and weights outputs.
            "confidence": (json.loads((models / "confidence.json").read_text())
                           if (models / "confidence.json").is_file() else None),
            "parity": {"torch_onnx": report["parity_torch_onnx"], "precision": change,
                       "fp32": score32["mean_over_decks"],
                       precision: scoreq["mean_over_decks"],
                       "stage2_precision": report["stage2_precision"]},
            "quantization": quant.to_dict() if precision == "int8" else None,
            "models": {"stage1": cfg1, "stage2": {k: v for k, v in cfg2.items()}},
            "producer": _versions(),
        }
        write_manifest(stage, fields)
        if sign is not None:
            sign_bundle(stage, sign)
        if out.exists():
            old = out.with_name(out.name + f".old{os.getpid()}")
            os.replace(out, old)
            os.replace(stage, out)
            shutil.rmtree(old)
        else:
            out.parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage, out)
        report["bundle_bytes"] = {f.name: f.stat().st_size for f in sorted(out.iterdir())}
        report["map_bytes_per_1000_crops"] = (out / "map.npz").stat().st_size * 1000 / len(table)
        times["total_s"] = time.monotonic() - t0
        report["times"] = times
        report["signed"] = sign is not None
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)


class ExportToleranceError(UserError):
    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report

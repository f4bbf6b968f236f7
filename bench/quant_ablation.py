"""Stage-1 int8 quantization settings side by side: 1-thread latency at batch 1 against fp32
measured in the same run, descriptor cosine to fp32 on held-out crops, and R@1/R@5 and the
stage-2 mean change on the paper's test protocol, with the map encoded by each quantized model
(for the settings in --accuracy; the rest get latency and cosine only, which is cheap).

    python bench/quant_ablation.py --models .cache/models-demo-7 --data .cache/vessel-demo-7 \\
        --json bench/results/quant_ablation.json [--settings base,per_tensor,...] [--stage2]

Every setting is calibrated on the same survey crops as `proteus-edge export` (train split,
rng 0; --calib-seed N draws another subset of the same size, to measure the noise). Calibrations are shared between settings that differ only after calibration (weights,
reduce_range, excluded nodes) and kept under --cache with the map encodings, so a rerun
recomputes only what changed. Latency: all models timed in interleaved rounds so they see the
same machine load; the machine's load average is written beside the figures. Accuracy is scored
by export's own code (model.evaluate.score on the exported arrays, stage 2 fp32 ONNX).
`--stage2` also quantizes stage 2's visual path for the best stage-1 setting with a few
calibrations and reports the stage-2 mean change per deck."""
from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from proteus_edge.export.quantize import QuantSettings
from proteus_edge.core.report import progress, write_json

# Each setting spells out its calibration, so a change of QuantSettings' defaults does not
# change what the names below measure.
MINMAX = QuantSettings(method="minmax", float_first_convs=0)
PERCENTILE = replace(MINMAX, method="percentile", percentile=99.999)
SETTINGS = {
    "default": QuantSettings(),
    "minmax_pc": MINMAX,
    "per_tensor": replace(MINMAX, per_channel=False),
    "reduce_range": replace(MINMAX, reduce_range=True),
    "percentile": PERCENTILE,
    "percentile_9999": replace(PERCENTILE, percentile=99.99),
    "entropy": replace(MINMAX, method="entropy", calib_bins=512),
    "entropy_2048": replace(MINMAX, method="entropy", calib_bins=2048),
    "s8s8": replace(MINMAX, activation="s8", activation_symmetric=True),
    "qoperator": replace(MINMAX, quant_format="qoperator"),
    "float_stem": replace(MINMAX, float_first_convs=1),
    "float_stem_dw0": replace(MINMAX, float_first_convs=2),
    "float_head": replace(MINMAX, exclude=("/backbone/conv_head/",)),
    "percentile_float_stem": replace(PERCENTILE, float_first_convs=1),
    "percentile_9999_float_stem": replace(PERCENTILE, percentile=99.99, float_first_convs=1),
    # int8 stem without the input fold / channel pad (ORT's im2col path for 3 channels)
    "int8_stem_unfolded": replace(MINMAX, fold_input=False),
    # the tail after the last Conv quantized like the rest (the default before float_tail)
    "quantized_tail": replace(MINMAX, float_tail=False),
    "float_stem_quantized_tail": replace(MINMAX, float_first_convs=1, float_tail=False),
}
STAGE2_SETTINGS = {
    "minmax": QuantSettings(method="minmax"),
    # percentile is left out: ORT's histogram merge fails on stage 2 ("Too many bins": a tensor
    # whose first batch is near-constant gets a tiny bin width that later batches overflow).
    "minmax_per_tensor": QuantSettings(method="minmax", per_channel=False),
    "minmax_phi_only": QuantSettings(method="minmax", only_prefixes=("/phi",)),
}


def cached_crops(ds, table, size: int, cache: Path) -> np.ndarray:
    """Every reference crop as uint8 [M, H, W, 3] in a memory-mapped file: each setting
    encodes all of them, and cutting/decoding dominates otherwise."""
    key = hashlib.sha1(f"{ds.root}|{len(table)}|{size}".encode()).hexdigest()[:12]
    path, done = cache / f"crops-{key}.u8", cache / f"crops-{key}.done"
    shape = (len(table), size, size, 3)
    if not done.is_file():
        from proteus_edge.model.data import load_view

        cache.mkdir(parents=True, exist_ok=True)
        mm = np.lib.format.open_memmap(path, "w+", np.uint8, shape)
        for i in progress(range(len(table)), len(table), "caching crops"):
            mm[i] = load_view(ds, table.views[i], size)
        mm.flush()
        del mm
        done.touch()
    return np.load(path, mmap_mode="r")


def encode(path: Path, crops: np.ndarray, threads: int, description: str, batch: int = 16):
    from proteus_edge.export.onnx_models import OnnxStage1

    model = OnnxStage1(path, threads)
    descs, feats = [], []
    starts = range(0, len(crops), batch)
    for s in progress(starts, len(starts), description):
        x = np.ascontiguousarray(crops[s:s + batch].transpose(0, 3, 1, 2), np.float32) / 255.0
        d, f = model(x)
        descs.append(d), feats.append(f)
    return np.concatenate(descs), np.concatenate(feats)


def encode_cached(path: Path, crops: np.ndarray, threads: int, description: str, cache: Path):
    """`encode`, kept under the cache by the model file's hash (a rerun re-encodes nothing)."""
    key = hashlib.sha1(path.read_bytes()).hexdigest()[:16]
    hit = cache / f"enc-{key}-{len(crops)}.npz"
    if hit.is_file():
        z = np.load(hit)
        return z["desc"], z["feat"]
    d, f = encode(path, crops, threads, description)
    np.savez(hit, desc=d, feat=f)
    return d, f


def time_models(paths: dict[str, Path], x: np.ndarray, rounds: int, runs: int) -> dict:
    """Median 1-thread latency per model; rounds interleave the models so load hits all."""
    from proteus_edge.export.quantize import session

    sessions = {k: session(p, 1) for k, p in paths.items()}
    for s in sessions.values():
        for _ in range(5):
            s.run(None, {"image": x})
    times = {k: [] for k in paths}
    for _ in progress(range(rounds), rounds, "latency rounds"):
        for k, s in sessions.items():
            for _ in range(runs):
                t0 = time.perf_counter()
                s.run(None, {"image": x})
                times[k].append((time.perf_counter() - t0) * 1e3)
    return {k: float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--data", type=Path, default=Path(".cache/vessel-demo-7"))
    ap.add_argument("--settings", default=",".join(SETTINGS),
                    help=f"comma list of {', '.join(SETTINGS)}")
    ap.add_argument("--accuracy", default=None,
                    help="comma list of settings whose full map is encoded for R@1/R@5 and the "
                         "stage-2 change (default: all; the others get latency and cosine)")
    ap.add_argument("--calib-images", type=int, default=256)
    ap.add_argument("--calib-seed", type=int, default=0,
                    help="rng seed of the calibration subset (0: the crops export uses); other "
                         "seeds measure how much the figures move with the subset alone")
    ap.add_argument("--heldout", type=int, default=256, help="val crops for the cosine")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--runs", type=int, default=20, help="timed runs per model per round")
    ap.add_argument("--threads", type=int, default=2, help="threads for encoding the map")
    ap.add_argument("--stage2", action="store_true", help="also ablate stage-2 int8")
    ap.add_argument("--stage2-base", default=None,
                    help="stage-1 setting whose features stage 2 is calibrated and scored on "
                         "(default: the fastest setting within 1 point of R@1)")
    ap.add_argument("--cache", type=Path, default=Path(".cache/quant-ablation"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    names = [s for s in args.settings.split(",") if s]
    accuracy = names if args.accuracy is None else [s for s in args.accuracy.split(",") if s]
    unknown = [s for s in names + accuracy if s not in SETTINGS]
    if unknown:
        sys.exit(f"quant_ablation: unknown settings {unknown}; choose from {list(SETTINGS)}")

    from proteus_edge.core.ship import CoordNorm
    from proteus_edge.export import onnx_export as ox
    from proteus_edge.export.main import STAGE2_INT8_PREFIXES, _change, _xhz_scores
    from proteus_edge.export.onnx_models import OnnxStage2Runner
    from proteus_edge.export.quantize import calibrate, quantize_model
    from proteus_edge.model.data import crop_table, load_survey
    from proteus_edge.model.stage1 import load_stage1, read_stage1_config
    from proteus_edge.model.stage2 import load_stage2, read_stage2_config

    load_start = os.getloadavg()
    cfg1, cfg2 = read_stage1_config(args.models), read_stage2_config(args.models)
    size = int(cfg1["input_size"][0])
    norm = CoordNorm.from_dict(cfg2["coord_norm"])
    ds = load_survey(args.data)
    table = crop_table(ds)
    crops = cached_crops(ds, table, size, args.cache)
    # The same calibration crops as export (export/main.py step 2).
    rng = np.random.default_rng(args.calib_seed)
    train_rows = np.flatnonzero(table.split == "train")
    cal_rows = np.sort(rng.choice(train_rows, min(args.calib_images, len(train_rows)), replace=False))
    calib = np.ascontiguousarray(crops[cal_rows].transpose(0, 3, 1, 2), np.float32) / 255.0
    val_rows = np.flatnonzero(table.split == "val")
    held = np.sort(np.random.default_rng(1).choice(val_rows, min(args.heldout, len(val_rows)),
                                                   replace=False))
    result: dict = {"models": str(args.models), "data": str(args.data), "input": size,
                    "calibration_images": len(cal_rows),
                    "calibration_seed": args.calib_seed, "heldout_crops": len(held),
                    "n_queries": None, "rounds": args.rounds, "runs_per_round": args.runs,
                    "settings": {k: SETTINGS[k].to_dict() for k in names}}
    with tempfile.TemporaryDirectory(prefix="quant-ablation-") as tmp:
        tmp = Path(tmp)
        fp32 = ox.export_stage1(load_stage1(args.models), tmp / "stage1.fp32.onnx", (size, size))
        prep = ox.prepare_for_quantization(fp32, tmp / "stage1.prep.onnx")
        s2_fp32 = ox.export_stage2(load_stage2(args.models), tmp / "stage2.fp32.onnx",
                                   int(cfg2["feature_dim"]))
        runner32 = OnnxStage2Runner(s2_fp32, norm, args.threads)

        paths, calib_s = {"fp32": fp32}, {}
        prep_key = hashlib.sha1(prep.read_bytes()).hexdigest()[:12]
        for name in progress(names, len(names), "quantizing"):
            st = SETTINGS[name]
            # Ranges depend only on the calibration itself (method, bins, symmetry).
            # (the percentile in the name of every method: the names of existing caches)
            pct = st.percentile if st.method == "percentile" else 99.999
            ckey = f"{st.method}-{st.calib_bins}-{pct}-{st.activation_symmetric}"
            seed = f"-seed{args.calib_seed}" if args.calib_seed else ""
            ranges = args.cache / f"ranges-{prep_key}-{len(cal_rows)}{seed}-{ckey}.json"
            if not ranges.is_file():
                t = time.monotonic()
                calibrate(prep, calib, st, ranges)
                calib_s[ckey] = time.monotonic() - t
            paths[name] = quantize_model(prep, tmp / f"stage1.{name}.onnx", None, st,
                                         ranges=ranges)
        result["calibration_s"] = calib_s
        x = calib[:1]
        ms = time_models(paths, x, args.rounds, args.runs)
        result["load_average_during_latency"] = os.getloadavg()

        full = ["fp32"] + [n for n in names if n in accuracy]
        enc = {name: encode_cached(paths[name], crops, args.threads, f"map, {name}",
                                   args.cache) for name in full}
        # Settings left out of --accuracy: the cosine on the held-out crops only (cheap).
        held_enc = {name: enc[name] if name in enc else
                    encode(paths[name], crops[held], args.threads, f"held-out, {name}")
                    for name in ["fp32"] + names}
        score32 = _xhz_scores(table, *enc["fp32"], runner32)
        result["n_queries"] = score32["mean_over_decks"]["n"]
        rows = {}
        d32, f32 = enc["fp32"][0][held], enc["fp32"][1][held]
        for name in ["fp32"] + names:
            hd, hf = held_enc[name]
            if name in enc:
                hd, hf = hd[held], hf[held]
            fcos = (hf * f32).sum(1) / (np.linalg.norm(hf, axis=1) * np.linalg.norm(f32, axis=1))
            rows[name] = {
                "ms_1t": ms[name], "speedup_1t": ms["fp32"] / ms[name],
                "mb": paths[name].stat().st_size / 2**20,
                "desc_cos_mean": float((hd * d32).sum(1).mean()),
                "desc_cos_min": float((hd * d32).sum(1).min()),
                "feat_cos_mean": float(fcos.mean())}
            if name not in enc:
                continue
            d, f = enc[name]
            sc = score32 if name == "fp32" else _xhz_scores(table, d, f, runner32)
            ch = _change(score32, sc)
            m = sc["mean_over_decks"]
            rows[name] |= {
                "r1": m["r1"], "r5": m["r5"], "r1_change": ch["mean_over_decks"]["r1_change"],
                "r5_change": ch["mean_over_decks"]["r5_change"],
                "stage2_mean": m["stage2_mean"],
                "stage2_mean_change_pct": ch["mean_over_decks"]["stage2_mean_change_pct"],
                "stage2_mean_change_pct_per_deck": {k: v["stage2_mean_change_pct"]
                                                    for k, v in ch.items()
                                                    if k != "mean_over_decks"},
                "r1_change_per_deck": {k: v["r1_change"] for k, v in ch.items()
                                       if k != "mean_over_decks"}}
        result["rows"] = rows

        if args.stage2:
            ok = [n for n in names if rows[n].get("r1_change", -99) >= -1.0]
            base = args.stage2_base or max(ok or names, key=lambda n: rows[n]["speedup_1t"])
            dq, fq = enc[base]
            scoreq = _xhz_scores(table, dq, fq, runner32)
            cal2 = _stage2_calibration(table, fq, norm)
            s2 = {"stage1_setting": base}
            for name, st in STAGE2_SETTINGS.items():
                st = replace(st, only_prefixes=st.only_prefixes or STAGE2_INT8_PREFIXES)
                p = quantize_model(s2_fp32, tmp / f"stage2.{name}.onnx", cal2, st)
                sc = _xhz_scores(table, dq, fq, OnnxStage2Runner(p, norm, args.threads))
                ch = _change(scoreq, sc)
                s2[name] = {"settings": st.to_dict(),
                            "stage2_mean_change_pct": ch["mean_over_decks"]["stage2_mean_change_pct"],
                            "per_deck": {k: v["stage2_mean_change_pct"] for k, v in ch.items()}}
            result["stage2_int8"] = s2
    result["load_average_start"] = load_start
    result["load_average_end"] = os.getloadavg()
    print(f"{'setting':24s} {'ms 1t':>7s} {'speedup':>7s} {'R@1':>6s} {'R@5':>6s} "
          f"{'cos':>7s} {'s2 %':>6s}")
    for name, r in result["rows"].items():
        acc = (f"{r['r1']:6.1f} {r['r5']:6.1f}" if "r1" in r else f"{'-':>6s} {'-':>6s}")
        s2 = f"{r['stage2_mean_change_pct']:+6.1f}" if "r1" in r else f"{'-':>6s}"
        print(f"{name:24s} {r['ms_1t']:7.2f} {r['speedup_1t']:7.2f} {acc} "
              f"{r['desc_cos_mean']:7.4f} {s2}")
    if "stage2_int8" in result:
        for name, r in result["stage2_int8"].items():
            if isinstance(r, dict):
                print(f"stage-2 int8 {name:18s} mean change {r['stage2_mean_change_pct']:+.2f} %")
    print(f"load average start {load_start}, end {result['load_average_end']}")
    write_json(args.json, result)
    return 0


def _stage2_calibration(table, featq, norm) -> dict:
    """Stage-2 calibration tuples built like export's (export/main.py step 5)."""
    from proteus_edge.model.data import history_rows

    rng = np.random.default_rng(0)
    p1, p2, p3 = history_rows(table)
    rows = np.flatnonzero((table.split == "train") & (p1 >= 0) & (p2 >= 0) & (p3 >= 0))
    rows = np.sort(rng.choice(rows, min(512, len(rows)), replace=False))
    refs = [p1[rows], p2[rows], p3[rows]]
    return {"query_feature": featq[rows], "ref_features": np.stack([featq[r] for r in refs], 1),
            "ref_positions": norm.normalize(np.stack([table.xy[r] for r in refs], 1)),
            "azimuths": np.repeat(table.yaw[rows][:, None], 4, 1).astype(np.float32)}


if __name__ == "__main__":
    sys.exit(main())

"""`proteus-edge train`: stage 1 (pre or tra) then stage 2, writing the models folder M.

    M/stage1.pt, M/stage1.json   (model.stage1)
    M/stage2.pt, M/stage2.json   (model.stage2; includes coord_norm, the CoordNorm fitted on
                                  every survey position, used in training and for inference)
    M/train_report.json          what was done, timings, per-epoch losses and val metrics

`--stage 2` reuses M/stage1.* (so one stage-1 model serves several stage-2 variants, e.g. the
ablations). Frozen activations are cached under `--cache` (default .cache/model).
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.core.ship import CoordNorm
from proteus_edge.core.views import SINGLE
from proteus_edge.model import confidence
from proteus_edge.model.data import crop_table, load_survey
from proteus_edge.model.encode import DEFAULT_CACHE, descriptors_features, survey_features
from proteus_edge.model.evaluate import evaluate
from proteus_edge.model.stage1 import read_stage1_config, save_stage1
from proteus_edge.model.stage2 import read_stage2_config, save_stage2, view_offsets
from proteus_edge.model.train_stage1 import train_stage1
from proteus_edge.model.train_stage2 import PAPER_SCHEDULE, train_stage2


def fit_confidence(data, models_dir, cache_dir) -> dict:
    """Fit M/confidence.json on the val split walked in closed loop (as the device runs): with
    M's retrieval views, and, where those are several, again with the boresight crop alone
    (the "single_view" entry: perspective cameras and --single-view)."""
    def fit_on(views):
        pq = evaluate(data, models_dir, "closed-loop", cache_dir, split="val",
                      views=views)["_per_query"]
        keep = ~pq["coarse"]
        correct = pq["err"]["stage2"][keep] <= confidence.THRESHOLD_M
        if keep.sum() < confidence.MIN_FIT_ESTIMATES or correct.all() or not correct.any():
            return None, {"fitted": False, "why": "too few val estimates or only one outcome"}
        return confidence.fit(pq["cues"][keep], correct), \
            {"fitted": True, "n": int(keep.sum()), "val_rate": float(correct.mean())}

    model, report = fit_on(None)
    if model is None:
        return report
    if tuple(view_offsets(read_stage2_config(models_dir))) != SINGLE:
        single, report["single_view"] = fit_on(SINGLE)
        if single is not None:
            model["single_view"] = single
    confidence.save(model, models_dir)
    return report


def copy_stage1(src_dir, out) -> None:
    """Share one trained stage 1 between models folders (stage-2 variants, ablations)."""
    for name in ("stage1.pt", "stage1.json"):
        src = Path(src_dir) / name
        if not src.is_file():
            raise UserError(f"{src} is missing: --stage1-from needs a trained models folder")
        shutil.copyfile(src, Path(out) / name)


def main(data, out, stage="all", stage1_cfg=None, stage2_cfg=None, weights=None,
         cache_dir=DEFAULT_CACHE, json_path=None, paper_schedule=False, stage1_from=None,
         log=print) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if stage1_from is not None:     # share one stage 1 between stage-2 variants (ablations)
        copy_stage1(stage1_from, out)
    t0 = time.time()
    ds = load_survey(data)
    table = crop_table(ds)
    report = {"data": str(data), "models": str(out), "stage": stage,
              "n_survey_frames": len(ds.frames()), "n_survey_crops": len(table)}
    previous = out / "train_report.json"
    if stage == "2" and previous.is_file():
        report["stage1"] = json.loads(previous.read_text()).get("stage1")
    if stage in ("1", "all"):
        model, split, acts, r1 = train_stage1(ds, table, stage1_cfg or {}, cache_dir, weights, log)
        save_stage1(model, out)
        cfg = json.loads((out / "stage1.json").read_text())
        cfg["trainable_blocks"] = split.trainable_blocks     # where the cache splits the net
        (out / "stage1.json").write_text(json.dumps(cfg, indent=2) + "\n")
        desc, feats = descriptors_features(split, acts)
        report["stage1"] = r1
    if stage in ("2", "all"):
        if stage == "2":
            if not (out / "stage1.json").is_file():
                raise UserError(f"{out}/stage1.json is missing: run --stage 1 (or all) first")
            have = int(read_stage1_config(out).get("spatial_grid", 0))
            want = (stage1_cfg or {}).get("spatial_grid", have)
            if int(want) != have:     # the grid is part of stage 1's feature output
                raise UserError(f"--spatial-grid {want}: the stage 1 in {out} has spatial grid "
                                f"{have}, and --stage 2 keeps it; train stage 1 again "
                                f"(--stage all or 1) to change the feature")
            desc, feats = survey_features(out, ds, table, cache_dir)
        norm = CoordNorm.fit(np.array([[f.x, f.y] for f in ds.frames()]))
        cfg2 = dict(stage2_cfg or {})
        if paper_schedule:
            cfg2 |= PAPER_SCHEDULE
        model2, r2 = train_stage2(table, desc, feats, norm, cfg2, log)
        save_stage2(model2, out, norm.to_dict(),
                    {"view_offsets": [int(v) for v in r2["cfg"]["view_offsets"]],
                     "train": {k: r2["cfg"][k] for k in ("r1_source", "r1_lookalike",
                                                         "history_noise", "epochs", "lr",
                                                         "batch")}})
        report["stage2"] = r2
        report["confidence"] = fit_confidence(data, out, cache_dir)
    report["total_s"] = round(time.time() - t0, 1)
    write_json(out / "train_report.json", report)
    write_json(json_path, report)
    return report

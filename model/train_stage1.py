"""Stage-1 training: `pre` (pretrained backbone as it is) and `tra` (fine-tuned on the survey).

Both modes first set the aggregator's projection to D = 512 without labels (PCA of the pooled
features of the survey's train crops; NetVLAD also gets PCA channel reduction and k-means
centroids) — the 512-d projection has to come from somewhere, and the paper's BoQ `pre` also
fits its projection on XHZ. `pre` stops there: backbone weights untouched.

`tra` fine-tunes by metric learning on cached frozen activations (encode.SplitStage1): the last
`trainable_blocks` blocks + conv_head + aggregator train, the rest is frozen and cached once.
- positives: within 0.5 m, same deck, overlapping yaw (<= 60 deg apart); the hardest one
  (lowest similarity) of each anchor;
- negatives: farther than `neg_radius` or on another deck; the `n_neg` most similar ones, mined
  over the whole train split each epoch (cross-deck look-alikes come out of this mining);
- anchors: augmented crops (kornia remap from the panorama at a jittered yaw + photometric
  augmentation), positives/negatives clean;
- triplet margin loss on cosine similarity; AdamW; best epoch by val R@1 (val protocol of the
  paper: yaw-0 queries vs the other yaws of val), epoch 0 = before fine-tuning included, so
  fine-tuning never ships a worse model than it started from.
Both modes end by fitting the spatial grid's scale (stage1.Stage1Model) on the train crops.
"""
from __future__ import annotations

import contextlib
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from proteus_edge.core.allocator import keep_freed_memory
from proteus_edge.model.aggregation import NetVLAD, init_linear_pca
from proteus_edge.model.data import CropTable, positives_mask
from proteus_edge.model.encode import SplitStage1, cached_activations, descriptors_features
from proteus_edge.model.metrics import recall_at, retrieve
from proteus_edge.model.stage1 import Stage1Model
from proteus_edge.core.report import progress

STAGE1_DEFAULTS = {
    "backbone": "efficientnet_lite0", "aggregator": "gem", "dim": 512, "mode": "tra",
    "epochs": 3, "trainable_blocks": 0, "batch": 32, "lr": 3e-4, "weight_decay": 1e-4,
    "margin": 0.1, "n_neg": 4, "neg_radius": 2.0, "anchors_per_epoch": 2000,
    "augment": True, "anchor_pool": 2000, "seed": 0, "spatial_grid": 2,
}


@contextlib.contextmanager
def phase(times: dict, name: str):
    """Add the wall and CPU seconds of the block to times[name] (the machine is shared, so
    CPU seconds and the load average say more than wall time alone)."""
    w, c = time.perf_counter(), time.process_time()
    yield
    entry = times.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0})
    entry["wall_s"] = round(entry["wall_s"] + time.perf_counter() - w, 2)
    entry["cpu_s"] = round(entry["cpu_s"] + time.process_time() - c, 2)
    entry["load_avg_1m"] = round(os.getloadavg()[0], 2)


@torch.no_grad()
def init_aggregator(split: SplitStage1, acts: torch.Tensor, sample: int = 3000, seed: int = 0):
    """Unsupervised projection init (PCA) from the frozen activations of train crops."""
    g = torch.Generator().manual_seed(seed)
    sel = torch.randperm(len(acts), generator=g)[:sample]
    local = split.tail(acts[sel].float())
    local = local.flatten(2) if split.model.kind == "cnn" else local[:, split.model.backbone.num_prefix_tokens:].transpose(1, 2)
    agg = split.model.aggregator
    if isinstance(agg, NetVLAD):
        pts = local.transpose(1, 2).reshape(-1, local.shape[1])
        pts = pts[torch.randperm(len(pts), generator=g)[:20000]]
        init_linear_pca(agg.reduce, pts)
        agg.init_from_features(pts)
    init_linear_pca(agg.proj, agg.pre(local))


def step_descriptors(split: SplitStage1, anchor_acts: torch.Tensor, train_acts: torch.Tensor,
                     p_idx: np.ndarray, n_idx: np.ndarray):
    """Descriptors of a step's anchors [B, D], positives [B, D] and negatives [B, n_neg, D].
    Hard negatives (and positives) repeat within a batch, so each distinct train row goes
    through the tail once and is gathered back: the same loss and gradients (the tail is in
    eval mode, rows are independent) for a fraction of the work."""
    rows = np.concatenate([p_idx, n_idx.reshape(-1)])
    uniq, inverse = np.unique(rows, return_inverse=True)
    d, _ = split.from_acts(torch.cat([anchor_acts, train_acts[uniq]]))
    b = len(anchor_acts)
    gathered = d[b:][torch.from_numpy(inverse.reshape(-1))]
    return d[:b], gathered[:len(p_idx)], gathered[len(p_idx):].view(b, n_idx.shape[1], -1)


def val_recall(split: SplitStage1, acts_all: torch.Tensor, table: CropTable) -> float:
    """R@1 (%) of the paper's val protocol: yaw-0 val queries vs the other yaws of val."""
    q = np.flatnonzero((table.split == "val") & (table.yaw == 0))
    db = np.flatnonzero((table.split == "val") & (table.yaw != 0))
    if not len(q) or not len(db):
        return float("nan")
    d, _ = descriptors_features(split, acts_all[np.concatenate([q, db])])
    top, _ = retrieve(d[:len(q)], d[len(q):], k=1)
    return 100.0 * float(recall_at(table.xy[q], table.xy[db], top, 1).mean())


def train_stage1(ds, table: CropTable, cfg: dict, cache_dir, weights=None,
                 log=print) -> tuple[Stage1Model, SplitStage1, torch.Tensor, dict]:
    """Returns the model, its split view, the clean frozen activations of every row of
    `table` (the whole survey) and a report."""
    cfg = STAGE1_DEFAULTS | cfg
    keep_freed_memory()
    torch.manual_seed(cfg["seed"])
    model = Stage1Model(cfg["backbone"], cfg["aggregator"], cfg["dim"], weights=weights,
                        input_size=cfg.get("input_size"), timm_kwargs=cfg.get("timm_kwargs"),
                        spatial_grid=cfg["spatial_grid"])
    model.eval()
    size = model.spec.input_size
    split = SplitStage1(model, cfg["trainable_blocks"] if model.kind == "cnn" else 0)
    times: dict = {}
    with phase(times, "frozen_pass"):
        acts = cached_activations(split, ds, table, size, cache_dir, log=log,
                                  description="stage 1: frozen pass")
    train = np.flatnonzero(table.split == "train")
    with phase(times, "init_aggregator"):
        init_aggregator(split, acts[train], seed=cfg["seed"])
    with phase(times, "val"):
        r1_before = val_recall(split, acts, table)
    report = {"mode": cfg["mode"], "backbone": model.spec.name, "aggregator": cfg["aggregator"],
              "input_size": size, "trainable_blocks": split.trainable_blocks,
              "frozen_pass_s": times["frozen_pass"]["wall_s"], "val_r1_by_epoch": [r1_before],
              "times": times}
    log(f"stage 1 ({cfg['mode']}): val R@1 before fine-tuning {report['val_r1_by_epoch'][0]:.1f} %")
    if cfg["mode"] == "tra" and cfg["epochs"] > 0:
        t1 = time.time()
        report |= finetune(split, ds, table, acts, train, cfg, cache_dir, size, report, log, times)
        report["finetune_s"] = round(time.time() - t1, 1)
    model.mode = cfg["mode"]
    report["spatial_grid"], report["grid_scale"] = model.spatial_grid, fit_grid_scale(split, acts[train])
    return model, split, acts, report


@torch.no_grad()
def fit_grid_scale(split: SplitStage1, acts: torch.Tensor) -> float | None:
    """Scale the spatial grid so its mean norm over `acts` equals the pooled feature's."""
    model = split.model
    if not model.spatial_grid:
        return None
    model.grid_scale.fill_(1.0)
    _, feats = descriptors_features(split, acts)
    pooled = 2 * model.backbone.num_features
    pooled_norm = float(np.linalg.norm(feats[:, :pooled], axis=1).mean())
    grid_norm = float(np.linalg.norm(feats[:, pooled:], axis=1).mean())
    model.grid_scale.fill_(pooled_norm / max(grid_norm, 1e-12))
    return float(model.grid_scale)


def finetune(split, ds, table, acts, train, cfg, cache_dir, size, report, log, times) -> dict:
    rng = np.random.default_rng(cfg["seed"])
    model = split.model
    sub = CropTable([table.views[i] for i in train], table.xy[train], table.deck[train],
                    table.yaw[train], table.scene[train], table.index[train], table.split[train])
    train_acts = acts[train]
    pos = positives_mask(sub.xy, sub.deck, sub.yaw, sub.xy, sub.deck, sub.yaw)
    np.fill_diagonal(pos, False)
    dist = np.linalg.norm(sub.xy[:, None] - sub.xy[None], axis=-1)
    neg_ok = (dist > cfg["neg_radius"]) | (sub.deck[:, None] != sub.deck[None])
    # Anchors come from a fixed pool whose augmented crops are cached once (the augmented
    # frozen pass is the expensive part on a CPU).
    has_pos = np.sort(rng.permutation(np.flatnonzero(pos.any(1) & neg_ok.any(1)))[:cfg["anchor_pool"]])
    anchors_acts = torch.zeros((len(sub),) + tuple(train_acts.shape[1:]), dtype=train_acts.dtype)
    if cfg["augment"]:
        pool = CropTable([sub.views[i] for i in has_pos], sub.xy[has_pos], sub.deck[has_pos],
                         sub.yaw[has_pos], sub.scene[has_pos], sub.index[has_pos], sub.split[has_pos])
        with phase(times, "augmented_pass"):
            anchors_acts[has_pos] = cached_activations(split, ds, pool, size, cache_dir, augmented=True,
                                                       seed=cfg["seed"], log=log,
                                                       description="stage 1: augmented pass")
    else:
        anchors_acts = train_acts
    params = split.trainable_parameters()
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    best = (report["val_r1_by_epoch"][0], {k: v.clone() for k, v in model.state_dict().items()}, 0)
    losses = []
    rows_seen = [0, 0]      # positive/negative rows drawn, distinct ones run through the tail
    steps_per_epoch = int(np.ceil(min(cfg["anchors_per_epoch"], len(has_pos)) / cfg["batch"]))
    total = steps_per_epoch * cfg["epochs"]
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / max(1, total // 10)) * 0.5 * (1 + np.cos(np.pi * s / total)))
    for epoch in range(1, cfg["epochs"] + 1):
        with phase(times, "mining"):
            desc, _ = descriptors_features(split, train_acts)       # mining with current model
            sim = desc @ desc.T
        anchors = rng.permutation(has_pos)[:cfg["anchors_per_epoch"]]
        epoch_loss = []
        batches = range(0, len(anchors), cfg["batch"])
        with phase(times, "steps"):
            for s in progress(batches, total=len(batches), description=f"stage 1 fine-tune epoch {epoch}"):
                a = anchors[s:s + cfg["batch"]]
                p_idx = np.array([np.flatnonzero(pos[i])[np.argmin(sim[i, pos[i]])] for i in a])
                n_idx = np.stack([np.flatnonzero(neg_ok[i])[np.argsort(-sim[i, neg_ok[i]])[:cfg["n_neg"]]]
                                  if neg_ok[i].sum() >= cfg["n_neg"] else
                                  rng.choice(np.flatnonzero(neg_ok[i]), cfg["n_neg"]) for i in a])
                da, dp, dn = step_descriptors(split, anchors_acts[a], train_acts, p_idx, n_idx)
                rows_seen[0] += p_idx.size + n_idx.size
                rows_seen[1] += len(np.unique(np.concatenate([p_idx, n_idx.ravel()])))
                s_ap = (da * dp).sum(-1, keepdim=True)
                s_an = (da.unsqueeze(1) * dn).sum(-1)
                loss = F.relu(cfg["margin"] - s_ap + s_an).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                epoch_loss.append(float(loss.detach()))
        losses.append(float(np.mean(epoch_loss)))
        with phase(times, "val"):
            r1 = val_recall(split, acts, table)
        report["val_r1_by_epoch"].append(r1)
        log(f"stage 1 epoch {epoch}: loss {losses[-1]:.4f}, val R@1 {r1:.1f} %")
        if r1 >= best[0]:
            best = (r1, {k: v.clone() for k, v in model.state_dict().items()}, epoch)
    model.load_state_dict(best[1])
    for p in model.parameters():
        p.requires_grad_(False)
    return {"loss_by_epoch": losses, "best_epoch": best[2], "best_val_r1": best[0],
            "steps": total, "distinct_row_fraction": round(rows_seen[1] / max(1, rows_seen[0]), 3)}

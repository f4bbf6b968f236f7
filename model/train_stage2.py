"""Stage-2 training (paper, "Implementation Details"): tuples of the same deck and yaw,
temporally adjacent, the latest frame the query; loss of stage2.stage2_loss; AdamW, cosine
schedule with warm-up, min lr 1e-7, batch 16. Features come from the (frozen) stage-1 module.

Tuple roles (matching inference, where r1 is retrieved and r2, r3 are the two previous frames):
    query = frame t, r2 = frame t-1, r3 = frame t-2 (same scene, same yaw)
    r1 source:
      "tuple"      frame t-3 (the paper's 4-frame tuple)
      "retrieval"  drawn from the real stage-1 top-K of the query crop over the survey's train
                   crops (the query crop itself excluded), wrong ones included (beyond paper)
      "mixed"      either, 50/50 per sample
      "tracker"    the best of the stage-1 top-K on the query's deck (what core/tracker.py hands
                   stage 2 on the device), a uniform top-K pick (wrong ones) with
                   probability `r1_random` (beyond paper)
History noise (beyond paper, `history_noise` metres): p_r2, p_r3 moved by a common Gaussian offset
plus jitter, scaled per tuple up to `history_noise`, because on the device those are the
system's own estimates, not ground truth.
The best epoch is chosen by the stage-2 mean error on the val split walked in closed loop, as the
device runs (`select_on`, default "closed-loop"), or on val tuples with the paper's true history
("true-history": yaw-0 val queries, r1 = stage-1 top-1 over the survey minus the query crop);
both are reported per epoch.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from proteus_edge.core.ship import CoordNorm
from proteus_edge.core.errors import UserError
from proteus_edge.model.data import CropTable, history_rows
from proteus_edge.model.evaluate import closed_loop_val_error, rollout_errors
from proteus_edge.model.metrics import retrieve
from proteus_edge.model.stage2 import Stage2Model, stage2_loss
from proteus_edge.core.report import progress
from proteus_edge.core.views import DEFAULT_OFFSETS, place_descriptors

STAGE2_DEFAULTS = {
    "epochs": 12, "batch": 16, "lr": 3e-4, "weight_decay": 1e-4, "warmup_frac": 0.1,
    "min_lr": 1e-7, "dim": 768, "heads": 8, "tau": 10.0, "ablate": None,
    "lambda_abs": 1.0, "lambda_geo": 0.2, "lambda_cons": 0.3, "rho": 0.1,
    # history noise (metres, beyond paper): on the device the history is its own estimates;
    # the noise trades some of the true-history protocol for a closed loop that does not drift
    # (docs/experiments.md, "Closed loop")
    "r1_source": "retrieval", "topk": 5, "r1_random": 0.2, "history_noise": 2.0, "seed": 0,
    # the per-frame jitter of that noise, as a share of its scale (0: the offset alone, so the
    # history's own step stays exact; measured in docs/experiments.md)
    "history_jitter": 0.0,
    # the best epoch by the val split walked as on the device ("closed-loop") or with the
    # paper's true history ("true-history")
    "select_on": "closed-loop",
    # history errors: "noise" (the synthetic offsets above) or "rollout": from epoch 2 on, a
    # `rollout_share` of tuples get the errors the model itself made walking the train split in
    # closed loop the epoch before (DAgger-style; beyond paper), the rest the synthetic noise.
    # Share 0.8 lowers val and test over the noise alone; at 1.0 the synthetic noise is gone
    # after the first epoch and the walk drifts (docs/experiments.md, "Closed loop").
    "history": "rollout", "rollout_share": 0.8,
    # CPU default: an epoch is a random subset of this many tuples (bounded time on 2 cores);
    # None = every tuple every epoch, as the paper.
    "tuples_per_epoch": 1600,
    # retrieval views (proteus_edge.core.views): the place descriptors stage 2 is trained and
    # evaluated with, and the edge retrieves with
    "view_offsets": DEFAULT_OFFSETS,
    # "metres": stage2.Stage2Model's unit_m = coord_norm scale / 2 (lengths enter and leave the
    # network in metres, so a 0.25 m step is not 0.003 units); "normalized": the plain network
    # (docs/experiments.md, "Lengths in metres").
    "lengths_in": "metres",
    # azimuths into psi_yaw: "degrees" (the paper's, /180) or "sincos" (stage2.Stage2Model: 359
    # and 1 degrees are neighbours, for a camera whose heading sweeps through north). Not the
    # default: no better than degrees over 6 seeds (docs/experiments.md, "How should the
    # azimuths enter?").
    "yaw_encoding": "degrees",
    # positions into psi_pair and psi_reg: "world" (the paper's ship coordinates) or "local"
    # (stage2.Stage2Model: coordinates in the local frame delta_local is read in), so "one
    # more step" is a linear map (docs/experiments.md, "In which frame ...").
    "geo_frame": "local",
    # look-alike r1 (beyond paper, off by default): a share of the retrieval r1s is replaced by
    # the most similar train crop on the query's deck `lookalike_m` metres away, as stage 1's
    # wrong top-1s are at test time (0.5-12 m along the deck); in training r1 is nearly always
    # right (the query's own walk is in the database). Measured in docs/experiments.md.
    "r1_lookalike": 0.0, "lookalike_m": [1.0, 12.0],
}
LOOKALIKE_SEARCH = 60      # a look-alike r1 is sought among a query's best this many crops
PAPER_SCHEDULE = {"epochs": 300, "lr": 2e-5, "warmup_frac": 0.1, "tuples_per_epoch": None}


def check_share(flag: str, value: float) -> None:
    """A share option must lie in [0, 1]; the error names the flag."""
    if not 0.0 <= value <= 1.0:
        raise UserError(f"{flag} {value}: give a share in [0, 1]")


def retrieval_topk(desc: np.ndarray, queries: np.ndarray, db: np.ndarray, k: int) -> np.ndarray:
    """Top-k database rows for each query row, the query row itself excluded."""
    top, _ = retrieve(desc[queries], desc[db], k=k + 1)
    rows = db[top]
    out = np.empty((len(queries), k), np.int64)
    for n, (q, r) in enumerate(zip(queries, rows)):
        out[n] = r[r != q][:k]
    return out


class TupleSampler:
    def __init__(self, table: CropTable, desc: np.ndarray, norm: CoordNorm, cfg: dict,
                 split: str = "train"):
        self.table, self.norm, self.cfg = table, norm, cfg
        p1, p2, p3 = history_rows(table)
        need_t3 = cfg["r1_source"] == "tuple"
        ok = (table.split == split) & (p1 >= 0) & (p2 >= 0) & ((p3 >= 0) if need_t3 else True)
        self.q = np.flatnonzero(ok)
        self.r2, self.r3, self.r_t3 = p1[self.q], p2[self.q], p3[self.q]
        self.topk = None
        db = np.flatnonzero(table.split == "train")     # the database r1s are retrieved from
        if cfg["r1_source"] in ("retrieval", "mixed", "tracker"):
            self.topk = retrieval_topk(desc, self.q, db, cfg["topk"])
        # per query: its look-alike row, -1 where none (None: the option is off)
        self.lookalike = self._lookalikes(desc, db) if cfg["r1_lookalike"] else None
        if cfg["r1_source"] == "tracker":
            # the tracker's pick: the best reference on the (held) deck, else the top-1
            on = table.deck[self.topk] == table.deck[self.q][:, None]
            self.on_deck = self.topk[np.arange(len(self.q)), np.where(on.any(1), on.argmax(1), 0)]

    def _lookalikes(self, desc: np.ndarray, db: np.ndarray) -> np.ndarray:
        """The most similar database crop on each query's deck `lookalike_m` away, searched
        among its LOOKALIKE_SEARCH best."""
        cfg, table = self.cfg, self.table
        check_share("--r1-lookalike", cfg["r1_lookalike"])
        if cfg["r1_source"] != "retrieval":     # r1() returns before the swap for the others
            raise UserError(f"--r1-lookalike replaces retrieval r1s: it needs --r1-source "
                            f"retrieval, not {cfg['r1_source']}")
        wide = retrieval_topk(desc, self.q, db, min(LOOKALIKE_SEARCH, len(db) - 1))
        d = np.linalg.norm(table.xy[wide] - table.xy[self.q][:, None], axis=-1)
        lo, hi = cfg["lookalike_m"]
        ok = (table.deck[wide] == table.deck[self.q][:, None]) & (d >= lo) & (d <= hi)
        return np.where(ok.any(1), wide[np.arange(len(self.q)), ok.argmax(1)], -1)

    def __len__(self) -> int:
        return len(self.q)

    def r1(self, rng: np.random.Generator, sel: np.ndarray) -> np.ndarray:
        src = self.cfg["r1_source"]
        tuple_r1 = np.where(self.r_t3[sel] >= 0, self.r_t3[sel], self.r2[sel])
        if src == "tuple":
            return tuple_r1
        # drawn for every retrieval source (the tracker's and the others' random streams stay
        # as they were measured)
        uniform = self.topk[sel, rng.integers(0, self.topk.shape[1], len(sel))]
        if src == "tracker":
            return np.where(rng.random(len(sel)) < self.cfg["r1_random"], uniform,
                            self.on_deck[sel])
        # top-1 half of the time, else uniform among the top-K: wrong retrievals included
        pick = np.where(rng.random(len(sel)) < 0.5, 0, rng.integers(0, self.topk.shape[1], len(sel)))
        retr = self.topk[sel, pick]
        if src == "mixed":
            return np.where(rng.random(len(sel)) < 0.5, tuple_r1, retr)
        if self.lookalike is not None:  # drawn only when on: the default stream is unchanged
            la = self.lookalike[sel]
            use = (rng.random(len(sel)) < self.cfg["r1_lookalike"]) & (la >= 0)
            retr = np.where(use, la, retr)
        return retr


def make_batch(table, feats, norm, q, r1, r2, r3, noise_m=0.0, rng=None, hist_err=None,
               jitter_sd=0.0):
    xy = table.xy
    true_hist = hist = np.stack([xy[r2], xy[r3]], axis=1)
    if noise_m > 0:
        # A closed-loop history is the system's own estimates: off by a common offset that
        # varies slowly (both frames alike), plus a little jitter (`jitter_sd` of the offset's
        # scale, per frame). Each tuple draws its own scale in [0, noise_m], so clean and
        # badly-off histories are both seen.
        scale = rng.uniform(0, noise_m, (len(hist), 1, 1))
        offset = rng.normal(0, 1, (len(hist), 1, 2))
        jitter = rng.normal(0, jitter_sd, hist.shape)
        hist = hist + scale * (offset + jitter)
    if hist_err is not None:    # the model's own closed-loop errors where given (not NaN)
        own = np.isfinite(hist_err).all(axis=(1, 2))
        hist = np.where(own[:, None, None], true_hist + np.nan_to_num(hist_err), hist)
    pos = np.concatenate([xy[r1][:, None], hist], axis=1)
    az = np.stack([table.yaw[q], table.yaw[r1], table.yaw[r2], table.yaw[r3]], 1)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    return (t(feats[q]), t(np.stack([feats[r1], feats[r2], feats[r3]], 1)),
            t(norm.normalize(pos)), t(az), t(norm.normalize(xy[q])))


def val_tuples(table: CropTable, desc: np.ndarray):
    p1, p2, _ = history_rows(table)
    q = np.flatnonzero((table.split == "val") & (table.yaw == 0) & (p1 >= 0) & (p2 >= 0))
    if not len(q):
        return None
    db = np.flatnonzero(table.split != "test")
    r1 = retrieval_topk(desc, q, db, 1)[:, 0]
    return q, r1, p1[q], p2[q]


@torch.no_grad()
def predict(model, table, feats, norm, q, r1, r2, r3, batch=256) -> np.ndarray:
    model.eval()
    out = []
    for s in range(0, len(q), batch):
        fq, fr, pr, az, _ = make_batch(table, feats, norm, q[s:s + batch], r1[s:s + batch],
                                       r2[s:s + batch], r3[s:s + batch])
        out.append(model(fq, fr, pr, az)[0].numpy())
    return norm.denormalize(np.concatenate(out))


def train_stage2(table: CropTable, desc: np.ndarray, feats: np.ndarray, norm: CoordNorm,
                 cfg: dict, log=print) -> tuple[Stage2Model, dict]:
    cfg = STAGE2_DEFAULTS | {k: v for k, v in cfg.items() if v is not None or k in ("ablate", "tuples_per_epoch")}
    check_share("--rollout-share", cfg["rollout_share"])
    if cfg["history_jitter"] < 0:
        raise UserError(f"--history-jitter {cfg['history_jitter']}: give a share of 0 or more")
    rng = np.random.default_rng(cfg["seed"])
    torch.manual_seed(cfg["seed"])
    unit_m = norm.scale / 2.0 if cfg["lengths_in"] == "metres" else 1.0
    model = Stage2Model(feats.shape[1], cfg["dim"], cfg["heads"], cfg["tau"], cfg["ablate"],
                        unit_m=unit_m, yaw_encoding=cfg["yaw_encoding"],
                        geo_frame=cfg["geo_frame"])
    views = tuple(cfg["view_offsets"])
    crop_desc, desc = desc, place_descriptors(desc, table.partners(views))   # retrieval
    sampler = TupleSampler(table, desc, norm, cfg)
    if not len(sampler):
        raise UserError("no stage-2 training tuples: each scene needs at least 4 train frames")
    val = val_tuples(table, desc)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    per_epoch = min(len(sampler), cfg["tuples_per_epoch"] or len(sampler))
    steps_per_epoch = math.ceil(per_epoch / cfg["batch"])
    total = steps_per_epoch * cfg["epochs"]
    warm = max(1, int(cfg["warmup_frac"] * total))
    floor = cfg["min_lr"] / cfg["lr"]

    def lr_at(step):   # linear warm-up, then cosine down to min_lr
        if step < warm:
            return (step + 1) / warm
        prog = (step - warm) / max(1, total - warm)
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * prog))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    report = {"cfg": cfg, "tuples": len(sampler), "loss_by_epoch": [], "val_mean_m_by_epoch": [],
              "val_true_history_mean_m_by_epoch": []}
    best = (float("inf"), None, 0)
    train_rows = np.flatnonzero(table.split == "train")
    own_err = None          # per table row: the last rollout's error (history="rollout")
    t0 = time.time()
    for epoch in range(1, cfg["epochs"] + 1):
        if cfg["history"] == "rollout" and epoch > 1:
            own_err = np.full((len(table), 2), np.nan)
            own_err[train_rows] = rollout_errors(model, norm, table, desc, feats, train_rows)
            e = np.linalg.norm(own_err[train_rows], axis=1)
            log(f"stage 2 rollout on train: mean error {e.mean():.2f} m, p90 "
                f"{np.quantile(e, 0.9):.2f} m")
        model.train()
        order = rng.permutation(len(sampler))[:per_epoch]
        losses = []
        for s in progress(range(0, len(order), cfg["batch"]), total=steps_per_epoch,
                          description=f"stage 2 epoch {epoch}/{cfg['epochs']}"):
            sel = order[s:s + cfg["batch"]]
            r1 = sampler.r1(rng, sel)
            hist_err = None
            if own_err is not None:
                hist_err = np.stack([own_err[sampler.r2[sel]], own_err[sampler.r3[sel]]], 1)
                hist_err[rng.random(len(sel)) >= cfg["rollout_share"]] = np.nan
            fq, fr, pr, az, gt = make_batch(table, feats, norm, sampler.q[sel], r1,
                                            sampler.r2[sel], sampler.r3[sel],
                                            cfg["history_noise"], rng, hist_err,
                                            cfg["history_jitter"])
            pred, _, _ = model(fq, fr, pr, az)
            loss, _ = stage2_loss(pred, gt, pr, cfg["lambda_abs"], cfg["lambda_geo"],
                                  cfg["lambda_cons"], cfg["rho"])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss.detach()))
        report["loss_by_epoch"].append(float(np.mean(losses)))
        if val is not None:
            q, r1, r2, r3 = val
            err = np.linalg.norm(predict(model, table, feats, norm, q, r1, r2, r3)
                                 - table.xy[q], axis=1)
            v = v_true = float(err.mean())
            if cfg["select_on"] == "closed-loop":
                v = closed_loop_val_error(model, norm, table, crop_desc, feats, views)
            report["val_true_history_mean_m_by_epoch"].append(v_true)
        else:
            v = v_true = report["loss_by_epoch"][-1]
        report["val_mean_m_by_epoch"].append(v)
        log(f"stage 2 epoch {epoch}: loss {report['loss_by_epoch'][-1]:.4f}, val mean {v:.3f} m "
            f"({cfg['select_on']}; true history {v_true:.3f} m)")
        if v <= best[0]:
            best = (v, {k: t.clone() for k, t in model.state_dict().items()}, epoch)
    model.load_state_dict(best[1])
    report |= {"best_epoch": best[2], "best_val_mean_m": best[0],
               "train_s": round(time.time() - t0, 1)}
    return model.eval(), report

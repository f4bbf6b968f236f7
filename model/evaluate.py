"""`proteus-edge eval`: the paper's protocol and the device-like ones, with honest baselines.

Protocols (queries are yaw-0 crops; r2, r3 are the query's two previous frames):
- `xhz` (paper): survey test split; database = the other yaws of test + every crop of
  train/val; previous-frame positions are ground truth.
- `closed-loop`: same queries and database, but each test segment is walked in order and the
  previous-frame positions are the system's own estimates; before two estimates exist the
  output is the stage-1 position (coarse), as on the device.
- `separate-run`: database = every survey crop; queries = the frames of each inspection run
  (DIR/runs/<run>/…), closed loop as above, each run walked as one sequence in timestamp order
  across its scenes, as the device walks it.
Reported beside stage 1 and stage 2 under every protocol: constant-velocity extrapolation
from the same two previous positions the network gets (no image), and p_init (the
similarity-weighted centroid). Closed-loop protocols also report error over time (first vs last
quarter of every sequence). Metric code is torch-free (model.metrics).

Retrieval compares place descriptors (proteus_edge.core.views: the query crop and the crops at the
models folder's view offsets, front and back by default); a database crop's other views count
only where they are database crops themselves, so no query image leaks into the database.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from proteus_edge.core import policy
from proteus_edge.core.errors import UserError
from proteus_edge.core.ship import CoordNorm, deck_exits
from proteus_edge.core.tracker import Tracker, TrackerConfig
from proteus_edge.core.views import SINGLE, check_offsets, place_descriptors
from proteus_edge.core.xhz import XHZDataset
from proteus_edge.model import confidence, metrics
from proteus_edge.model.data import crop_table, history_rows, load_survey, run_roots
from proteus_edge.model.encode import DEFAULT_CACHE, survey_features
from proteus_edge.model.stage1 import read_stage1_config
from proteus_edge.model.stage2 import load_stage2, read_stage2_config, view_offsets

PROTOCOLS = ("xhz", "closed-loop", "separate-run")


class Stage2Runner:
    """Stage 2 in metres: takes metre positions, normalizes with M's CoordNorm, denormalizes."""

    def __init__(self, models_dir):
        self.model = load_stage2(models_dir)
        self.cfg = read_stage2_config(models_dir)
        self.norm = CoordNorm.from_dict(self.cfg["coord_norm"])

    @classmethod
    def from_model(cls, model, norm: CoordNorm) -> "Stage2Runner":
        """A model still in training (the closed-loop validation of train_stage2)."""
        runner = cls.__new__(cls)
        runner.model, runner.norm, runner.cfg = model, norm, {}
        return runner

    @torch.no_grad()
    def __call__(self, fq, fr, pr_m, az, batch: int = 512):
        pos, pin, ws = [], [], []
        for s in range(0, len(fq), batch):
            t = lambda a: torch.as_tensor(np.asarray(a[s:s + batch]), dtype=torch.float32)
            p, pi, w = self.model(t(fq), t(fr), t(self.norm.normalize(pr_m)), t(az))
            pos.append(p.numpy()), pin.append(pi.numpy()), ws.append(w.numpy())
        if not pos:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3))
        return (self.norm.denormalize(np.concatenate(pos)),
                self.norm.denormalize(np.concatenate(pin)), np.concatenate(ws))


def closed_loop_val_error(model, norm, table, desc, feats, views=SINGLE) -> float:
    """Mean stage-2 error of the val split walked in closed loop (the device's setting)."""
    Q = survey_queries(table, desc, feats, "val", views)
    if not len(Q["q"]):
        return float("nan")
    model.eval()
    summary, _ = score("closed-loop", table, feats, Stage2Runner.from_model(model, norm), Q,
                       own_track_baselines=False)
    return float(summary["mean_over_decks"]["stage2_mean"])


def rollout_errors(model, norm, table, desc, feats, rows, tracker_config=None) -> np.ndarray:
    """`rows` (crops of one split, every yaw; `desc` the retrieval descriptors, place
    descriptors when training with several views) walked in closed loop with the device's tracker
    (without the deck-exit rule and the whole-map held-deck reference: the database here is the
    same rows minus the query crop itself, searched top-K only), each (scene, yaw) in frame order:
    the estimate's error vector (estimate - truth, metres) per row. Stage-2 training feeds
    these back as history errors (its own mistakes, DAgger-style)."""
    top, sims = metrics.retrieve(desc[rows], desc[rows], k=6)
    first = np.argsort(top == np.arange(len(rows))[:, None], axis=1, kind="stable")[:, :5]
    top, sims = np.take_along_axis(top, first, 1), np.take_along_axis(sims, first, 1)
    yaw = table.yaw[rows]
    seq = np.char.add(np.char.add(table.scene[rows].astype(str), "/"), yaw.astype(str))
    model.eval()
    cl = closed_loop(Stage2Runner.from_model(model, norm), feats[rows], yaw, seq,
                     table.index[rows], top, sims, table.xy[rows], table.deck[rows], feats[rows],
                     yaw, tracker_config)
    return cl["est"] - table.xy[rows]


def _errors(est: dict[str, np.ndarray], gt: np.ndarray) -> dict[str, np.ndarray]:
    return {k: np.linalg.norm(v - gt, axis=1) for k, v in est.items()}


def closed_loop(runner, q_feat, q_yaw, seq, order, top, sims, db_xy, db_deck, db_feat, db_yaw,
                tracker_config=None, exits=None, deck_best=None, true_xy=None):
    """Walk every sequence in order as the device does: the tracker (core/tracker.py) picks the
    reference and keeps the history (the system's own estimates); sequences step in lockstep so
    stage 2 runs batched. Before a track holds two estimates the output is the reference's position (coarse);
    a lost frame (the tracker's rule) gives the reference's position and drops the track.
    `exits` ({deck: [n, 2]}) turns on the tracker's deck-exit rule; `deck_best` (the output of
    metrics.best_per_group over the database decks) gives it each deck's best reference, as the
    device's whole-map search does. `true_xy` (the queries' true positions) makes those the
    history the tracker keeps: the paper's true history with the device's choice of reference,
    so the closed loop can be set beside it like for like.
    """
    n = len(q_feat)
    est = db_xy[top[:, 0]].copy()
    pinit, extrap, r1_xy = est.copy(), est.copy(), est.copy()
    coarse, consistent, lost = np.ones(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    doubt = np.zeros(n, bool)
    deck = db_deck[top[:, 0]].copy()
    ref = top[:, 0].copy()
    hist = np.stack([est, est], 1)
    wts = np.full((n, 3), 1.0)
    seqs = [np.flatnonzero(seq == s)[np.argsort(order[seq == s], kind="stable")]
            for s in np.unique(seq)]
    trackers = [Tracker(db_xy, db_deck, tracker_config, exits) for _ in seqs]
    column = {} if deck_best is None else {g: j for j, g in enumerate(deck_best[0])}

    def best_on(i):     # query i's best reference on a deck, precomputed by best_per_group
        return lambda d: (deck_best[1][i, column[d]], deck_best[2][i, column[d]]) \
            if d in column else (None, None)

    for t in range(max(len(s) for s in seqs)):
        live = [(s[t], tr) for s, tr in zip(seqs, trackers) if len(s) > t]
        run = []
        for i, tr in live:
            top_i, sims_i = top[i], sims[i]
            if deck_best is not None:
                top_i, sims_i = tr.with_held_deck(top_i, sims_i, best_on(i))
            sel = tr.select(top_i, sims_i)
            est[i] = pinit[i] = extrap[i] = r1_xy[i] = db_xy[sel.ref]
            ref[i] = sel.ref
            consistent[i], deck[i], doubt[i] = sel.consistent, sel.deck, sel.deck_doubt
            lost[i] = tr.lost(sel, top_i, sims_i)[0]
            if sel.history is not None and not lost[i]:
                run.append((i, tr, sel))
        if run:
            idx = np.array([i for i, _, _ in run])
            refs = np.array([sel.ref for _, _, sel in run])
            h = [sel.history for _, _, sel in run]
            fr = np.stack([np.stack([db_feat[r], a[0][0], a[1][0]]) for r, a in zip(refs, h)])
            pr = np.stack([np.stack([db_xy[r], a[0][1], a[1][1]]) for r, a in zip(refs, h)])
            az = np.array([[q_yaw[i], db_yaw[r], a[0][2], a[1][2]]
                           for i, r, a in zip(idx, refs, h)], np.float32)
            pos, pin, w = runner(q_feat[idx], fr, pr, az)
            est[idx], pinit[idx], wts[idx], hist[idx] = pos, pin, w, pr[:, 1:]
            extrap[idx] = 2 * pr[:, 1] - pr[:, 2]
            coarse[idx] = False
        for i, tr in live:     # a lost frame drops the track, as on the device
            tr.update(q_feat[i], est[i] if true_xy is None else true_xy[i], float(q_yaw[i]),
                      keep=not lost[i])
    return {"est": est, "pinit": pinit, "extrap": extrap, "coarse": coarse, "wts": wts,
            "hist": hist, "consistent": consistent, "r1_xy": r1_xy, "deck": deck, "lost": lost,
            "doubt": doubt, "ref": ref}


def evaluate(data, models_dir, protocol: str = "xhz", cache_dir=DEFAULT_CACHE,
             split: str = "test", views=None, tracker_config=None) -> dict:
    """One models folder under one protocol. `split` (xhz/closed-loop): the survey split whose
    yaw-0 crops are the queries ("val" is used to fit the confidence). `views`: the retrieval
    views (None: the models folder's; SINGLE: the boresight crop alone, as `--single-view`).
    `tracker_config`: the closed-loop tracker's rules (None: core/tracker.py's defaults)."""
    return score_prepared(prepare(data, models_dir, protocol, cache_dir, split, views),
                          tracker_config)


@dataclasses.dataclass
class Prepared:
    """A protocol's queries and database with the models that score them: what `evaluate`
    computes before the walk, so tracker variants can be scored on it one after another."""
    protocol: str
    table: object
    feats: np.ndarray
    runner: Stage2Runner
    queries: dict
    views: tuple
    calibration: object
    meta: dict


def prepare(data, models_dir, protocol: str = "xhz", cache_dir=DEFAULT_CACHE,
            split: str = "test", views=None) -> Prepared:
    """`evaluate`'s arguments (less the tracker) -> the arrays it scores."""
    if protocol not in PROTOCOLS:
        raise UserError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    if split not in ("test", "val"):
        raise UserError(f"unknown split {split!r}; choose test or val")
    if protocol == "separate-run" and split != "test":
        raise UserError("separate-run queries the inspection runs, not a survey split: "
                        "--split is for xhz and closed-loop")
    ds = load_survey(data)
    table = crop_table(ds)
    desc, feats = survey_features(models_dir, ds, table, cache_dir)
    runner = Stage2Runner(models_dir)
    views = view_offsets(runner.cfg) if views is None else check_offsets(views)
    s1 = read_stage1_config(models_dir)
    out = {"protocol": protocol, "split": split if protocol != "separate-run" else None,
           "models": str(models_dir), "backbone": s1["backbone"],
           "aggregator": s1["aggregator"], "mode": s1["mode"], "ablate": runner.cfg.get("ablate"),
           "view_offsets": list(views)}

    if protocol in ("xhz", "closed-loop"):
        queries = survey_queries(table, desc, feats, split, views)
    else:
        runs = run_roots(data)
        if not runs:
            raise UserError(f"{data}/runs/ holds no inspection run: separate-run needs one")
        parts = []
        for name, root in runs.items():
            rds = XHZDataset.load(root)
            # the query crop (yaw 0) and its other views
            rtable = crop_table(rds, yaws=sorted({v % 360 for v in views}))
            rdesc, rfeat = survey_features(models_dir, rds, rtable, cache_dir)
            rdesc = place_descriptors(rdesc, rtable.partners(views))
            query = rtable.yaw == 0
            parts.append((name, rtable.subset(query), rdesc[query], rfeat[query]))
        walks = [run_walk(name, t) for name, t, _, _ in parts]
        queries = {
            "q": None, "db_xy": table.xy, "db_feat": feats, "db_yaw": table.yaw,
            "db_desc": place_descriptors(desc, table.partners(views)),
            "db_deck": table.deck,
            "q_xy": np.concatenate([p[1].xy for p in parts]),
            "q_feat": np.concatenate([p[3] for p in parts]),
            "q_desc": np.concatenate([p[2] for p in parts]),
            "q_deck": np.concatenate([p[1].deck for p in parts]),
            "q_yaw": np.concatenate([p[1].yaw for p in parts]),
            "seq": np.concatenate([seq for seq, _ in walks]),
            "order": np.concatenate([order for _, order in walks]),
            "exits": survey_exits(table)}
        out["runs"] = list(runs)
    return Prepared(protocol, table, feats, runner, queries, tuple(views),
                    confidence.load(models_dir), out)


def score_prepared(prep: Prepared, tracker_config=None) -> dict:
    """The report of one prepared protocol walked with `tracker_config`."""
    protocol, views = prep.protocol, prep.views
    summary, per = score(protocol, prep.table, prep.feats, prep.runner, prep.queries,
                         tracker_config)
    out = dict(prep.meta) | summary
    x = policy.cues(per["sims"], per["r1_xy"], per["hist"], per["est"], per["pinit"],
                    per["wts"])
    conf_model = policy.confidence_model(prep.calibration, len(views) > 1)
    if conf_model is not None:
        model_conf = policy.predict(conf_model, x)
        # as the device states it: capped where the tracker's deck is in doubt
        conf = policy.stated_confidence(model_conf, per["doubt"],
                                        TrackerConfig.doubt_confidence)
        ok2 = per["err"]["stage2"] <= conf_model["threshold_m"]
        out["confidence"] = {"threshold_m": conf_model["threshold_m"],
                             "mean_confidence": float(conf.mean()),
                             "observed_rate": float(ok2.mean()),
                             "reliability": metrics.reliability(conf, ok2)}
        if protocol != "xhz":
            # the frames the device would send with status "ok": stage 2 ran (not coarse, not
            # lost) and the device's rule (core/policy.py)
            agree = further_views_agree(prep.queries, per["ref"], len(views))
            apart = policy.deck_told_apart(*reference_and_other_deck(prep.queries, per["ref"]))
            ok = ~per["coarse"] & ~per["lost"] & policy.sent_as_ok(
                per["consistent"], per["doubt"], model_conf, policy.OK_CONFIDENCE, agree, apart)
            err = per["err"]["stage2"][ok]
            out["status_ok"] = {"n": int(ok.sum()), "share": float(ok.mean()),
                                "mean_m": float(err.mean()) if len(err) else None,
                                "p90_m": float(np.quantile(err, 0.9)) if len(err) else None,
                                "max_m": float(err.max()) if len(err) else None}
            # an "ok" frame on the wrong deck is the worst a robot can be told
            out["status_ok"]["n_wrong_deck"] = int((ok & per["wrong_deck"]).sum())
    out["_per_query"] = {k: per[k] for k in ("deck", "seq", "order", "err", "sims", "hit1",
                                             "coarse", "doubt", "on_map")} | {"cues": x}
    return out


def reference_and_other_deck(Q: dict, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """([N] the cosine of each query and its chosen database row `ref`, [N] the best cosine of
    a database row on another deck than ref's, -inf where there is none), as the device's
    place search gives them (core/policy.py `deck_told_apart`). A survey query's own panorama
    is left out."""
    q = metrics.l2_normalize(Q["q_desc"])
    db = metrics.l2_normalize(Q["db_desc"])
    sims = q @ db.T
    ref_sim = sims[np.arange(len(ref)), ref]
    if "q_frame" in Q:
        sims[Q["q_frame"][:, None] == Q["db_frame"][None, :]] = -np.inf
    sims[Q["db_deck"][None, :] == Q["db_deck"][ref][:, None]] = -np.inf
    return ref_sim, sims.max(axis=1)


def further_views_agree(Q: dict, ref: np.ndarray, n_views: int) -> np.ndarray:
    """[N] bool: the device's views' agreement (core/policy.py `views_agree`) for each query
    and its chosen database row `ref`: every further view, searched on its own against the
    database's crops, finds its best one on the reference's deck within VIEWS_AGREE_M of it.
    A survey query's own panorama is left out of that search (the protocol's database holds its
    other crops, and the view behind is one of them). All True with one view."""
    n = len(Q["q_desc"])
    if n_views < 2:
        return np.ones(n, bool)
    d = Q["q_desc"].shape[1] // n_views
    # each database row's own crop (the place descriptor's first part), made unit again: a row
    # whose partner is missing would otherwise weigh √V times more than one that has it
    crops = Q["db_desc"][:, :d]
    crops = crops / np.maximum(np.linalg.norm(crops, axis=1, keepdims=True), 1e-12)
    own = Q["q_frame"][:, None] == Q["db_frame"][None, :] if "q_frame" in Q else None
    best = []
    for v in range(1, n_views):
        view = Q["q_desc"][:, v * d:(v + 1) * d]
        sims = view @ crops.T
        if own is not None:
            sims[own] = -np.inf
        row = sims.argmax(axis=1)
        row[np.linalg.norm(view, axis=1) == 0] = -1          # a missing view agrees with nothing
        best.append(row)
    best = np.stack(best, axis=1)                            # [N, V-1]
    rows = np.maximum(best, 0)
    return (best >= 0).all(axis=1) & policy.views_agree(
        Q["db_xy"][rows], Q["db_deck"][rows], Q["db_xy"][ref], Q["db_deck"][ref])


def survey_queries(table, desc, feats, split: str = "test", views=SINGLE) -> dict:
    """Queries (yaw-0 crops of `split`) and database of the paper's protocol on the survey:
    test: the other yaws of test + every crop of train/val; val: train + the other yaws of val.
    `desc` are crop descriptors; retrieval compares place descriptors of `views` (the
    database's from database crops only)."""
    q = np.flatnonzero((table.split == split) & (table.yaw == 0))
    if split == "test":
        in_db = (table.yaw != 0) | (table.split != "test")
    else:
        in_db = (table.split == "train") | ((table.split == split) & (table.yaw != 0))
    db = np.flatnonzero(in_db)
    partners = table.partners(views)
    frame = table.frame_ids()
    return {"q": q, "q_frame": frame[q], "db_frame": frame[db], "q_xy": table.xy[q],
            "q_feat": feats[q], "q_deck": table.deck[q], "q_yaw": table.yaw[q],
            "q_desc": place_descriptors(desc, partners[q]), "seq": table.scene[q],
            "order": table.index[q], "db_xy": table.xy[db],
            "db_mapped": whole_panoramas(table, in_db)[db],
            "db_feat": feats[db], "db_yaw": table.yaw[db], "db_deck": table.deck[db],
            "db_desc": place_descriptors(desc, partners[db], in_db),
            "exits": survey_exits(table)}


def whole_panoramas(table, in_db: np.ndarray) -> np.ndarray:
    """Per crop row: every crop of its panorama is in the database (`in_db`)."""
    _, inverse = np.unique(table.frame_ids(), return_inverse=True)
    missing = np.bincount(inverse, weights=~in_db, minlength=inverse.max() + 1)
    return missing[inverse] == 0


def run_walk(name: str, table) -> tuple[np.ndarray, np.ndarray]:
    """(sequence, order) of an inspection run's frames. A run is one walk: the device's tracker
    carries its track and deck from one scene (deck) of the run into the next, so the eval walks
    it as one sequence in timestamp order when the frames carry timestamps; without them, each
    scene is a sequence of its own, in frame order."""
    if table.time_ms is None:
        return np.char.add(f"{name}/", table.scene.astype(str)), table.index
    return np.full(len(table.xy), name), table.time_ms


def survey_exits(table):
    """Where the survey walked from deck to deck (the tracker's deck-exit rule); None when
    the table carries no timestamps."""
    return None if table.time_ms is None else \
        deck_exits(table.xy, table.deck, table.time_ms, table.scene)


class PinitOutput:
    """Baseline system: stage 2's similarity-weighted centroid p_init as the output."""

    def __init__(self, runner):
        self.runner = runner

    def __call__(self, fq, fr, pr_m, az):
        _, p_init, w = self.runner(fq, fr, pr_m, az)
        return p_init, p_init, w


def extrapolation_output(fq, fr, pr_m, az):
    """Baseline system: constant velocity from the two previous estimates (no image)."""
    return 2 * pr_m[:, 1] - pr_m[:, 2], pr_m.mean(axis=1), np.full((len(pr_m), 3), 1 / 3)


def reference_output(fq, fr, pr_m, az):
    """Baseline system: the tracker's reference r1 as the output (stage 1 + tracker)."""
    return pr_m[:, 0], pr_m.mean(axis=1), np.full((len(pr_m), 3), 1 / 3)


def score(protocol: str, table, feats, runner, Q: dict, tracker_config=None,
          own_track_baselines: bool = True, true_history: bool = False) -> tuple[dict, dict]:
    """Retrieval, stage 2 and the baselines on precomputed arrays (torch models or the exported
    ONNX ones alike): `runner(fq, fr, pr_m, az) -> (pos, p_init, weights)` in metres.
    In closed-loop and separate-run the baselines come twice: `extrap` and `pinit` computed on
    stage 2's own track (one step: what this frame would be given stage 2's history), and, with
    `own_track_baselines`, `own_extrap`, `own_pinit` and `own_ref` (the tracker's reference),
    each a whole system walking the loop on its own estimates, as a device running it would.
    `true_history` (closed-loop): the tracker keeps the true positions as the history
    (closed_loop's `true_xy`). Returns the per-deck summary and the per-query arrays."""
    q, q_xy, q_feat, q_deck, q_yaw = Q["q"], Q["q_xy"], Q["q_feat"], Q["q_deck"], Q["q_yaw"]
    seq, order = Q["seq"], Q["order"]
    db_xy, db_feat, db_yaw = Q["db_xy"], Q["db_feat"], Q["db_yaw"]
    top, sims = metrics.retrieve(Q["q_desc"], Q["db_desc"], k=5)
    hit1 = metrics.recall_at(q_xy, db_xy, top, 1)
    hit5 = metrics.recall_at(q_xy, db_xy, top, 5)
    t1 = top[:, 0]
    stage1_xy = db_xy[t1]
    if protocol == "xhz":
        p1, p2, _ = history_rows(table)
        h1, h2 = p1[q], p2[q]
        ok = (h1 >= 0) & (h2 >= 0)
        est, pinit, extrap = stage1_xy.copy(), stage1_xy.copy(), stage1_xy.copy()
        fr = np.stack([db_feat[t1[ok]], feats[h1[ok]], feats[h2[ok]]], 1)
        pr = np.stack([stage1_xy[ok], table.xy[h1[ok]], table.xy[h2[ok]]], 1)
        az = np.stack([q_yaw[ok], db_yaw[t1[ok]], table.yaw[h1[ok]], table.yaw[h2[ok]]], 1)
        wts, hist = np.ones((len(q), 3)), np.stack([stage1_xy, stage1_xy], 1)
        est[ok], pinit[ok], wts[ok] = runner(q_feat[ok], fr, pr, az)
        hist[ok] = pr[:, 1:]
        extrap[ok] = 2 * table.xy[h1[ok]] - table.xy[h2[ok]]
        coarse, consistent, r1_xy, ref = ~ok, ok, stage1_xy, t1
        doubt, lost = np.zeros(len(q), bool), np.zeros(len(q), bool)    # no tracker
    else:
        deck_best = metrics.best_per_group(Q["q_desc"], Q["db_desc"], Q["db_deck"])
        walk = lambda system: closed_loop(system, q_feat, q_yaw, seq, order, top, sims, db_xy,
                                          Q["db_deck"], db_feat, db_yaw, tracker_config,
                                          Q.get("exits"), deck_best,
                                          q_xy if true_history else None)
        cl = walk(runner)
        est, pinit, extrap, coarse, wts, hist, consistent, r1_xy, doubt, lost, ref = (
            cl[k] for k in ("est", "pinit", "extrap", "coarse", "wts", "hist", "consistent",
                            "r1_xy", "doubt", "lost", "ref"))
    estimates = {"stage1": stage1_xy, "stage2": est, "extrap": extrap, "pinit": pinit}
    if protocol != "xhz" and own_track_baselines:
        for name, system in (("own_extrap", extrapolation_output),
                             ("own_pinit", PinitOutput(runner)), ("own_ref", reference_output)):
            estimates[name] = walk(system)["est"]
    errs = _errors(estimates, q_xy)
    summary = metrics.summarize(q_deck, hit1, hit5, errs)
    # frames where the survey mapped the place (separate-run: the whole survey is the map)
    whole = Q.get("db_mapped", np.ones(len(db_xy), bool))
    mapped = metrics.on_map(q_xy, q_deck, db_xy[whole], Q["db_deck"][whole])
    summary["coverage"] = metrics.coverage(mapped, errs)
    summary["n_coarse"] = int(coarse.sum())
    summary["n_confirmed"] = int((consistent & ~coarse).sum())   # stage 2 on an agreeing track
    wrong_deck = np.zeros(len(q_xy), bool)      # xhz: no tracker, no deck decided
    if protocol != "xhz":
        wrong_deck = cl["deck"] != q_deck
        summary["deck_right"] = round(100.0 * float((cl["deck"] == q_deck).mean()), 2)
        summary["n_wrong_deck"] = int(wrong_deck.sum())
        summary["n_lost"] = int(cl["lost"].sum())
        summary["n_deck_doubt"] = int(cl["doubt"].sum())
        summary["over_time"] = {k: metrics.quarter_errors(order, seq, errs[k]) for k in errs}
    per = {"deck": q_deck, "seq": seq, "order": order, "err": errs, "sims": sims, "hit1": hit1,
           "coarse": coarse, "r1_xy": r1_xy, "hist": hist, "est": est, "pinit": pinit,
           "wts": wts, "doubt": doubt, "consistent": consistent, "lost": lost,
           "on_map": mapped, "wrong_deck": wrong_deck, "ref": ref}
    return summary, per


def per_query_errors(per: dict) -> dict:
    """The main report's queries, one entry each (sequence, order along it, deck) with every
    error in metres: what a paired comparison across protocols or systems needs
    (model.targets' intervals), and what a plot of one walk needs."""
    return {"seq": [str(s) for s in per["seq"]], "order": [int(o) for o in per["order"]],
            "deck": [str(d) for d in per["deck"]], "on_map": [bool(m) for m in per["on_map"]],
            "errors_m": {k: [round(float(e), 4) for e in v] for k, v in per["err"].items()}}


def evaluate_many(data, models_dirs: list, protocol: str, cache_dir=DEFAULT_CACHE,
                  views=None, split: str = "test") -> dict:
    """The first models folder is the main result; the others (e.g. ablations, other
    backbones) add rows to the paper-layout tables. `views` and `split` as for `evaluate`."""
    reports = [evaluate(data, m, protocol, cache_dir, split, views) for m in models_dirs]
    main = {k: v for k, v in reports[0].items() if k != "_per_query"}
    main["per_query"] = per_query_errors(reports[0]["_per_query"])
    rows = [(r["backbone"] + (f"/{r['aggregator']}" if r["aggregator"] != "gem" else ""),
             r["mode"], r["decks"]) for r in reports if not r["ablate"]]
    names = {None: "Full model", "geo": "w/o Geo", "loc": "w/o Loc", "azi": "w/o Azi"}
    abl = [(names[r["ablate"]], r["decks"]) for r in reports]
    md = ["## Localization (" + protocol + ("" if split == "test" else f", {split} split") + ")",
          "", metrics.paper_table(rows, "mean"), metrics.paper_table(rows, "p90"),
          metrics.coverage_markdown(main.get("coverage")), ""]
    if any(r["ablate"] for r in reports):
        md += ["## Ablation", "", metrics.ablation_table(abl, "p90"),
               metrics.ablation_table(abl, "mean")]
    if "confidence" in main:
        md += ["## Confidence reliability (P(stage-2 error <= "
               f"{main['confidence']['threshold_m']} m))", "",
               "| bin | n | stated | observed |", "|---|---|---|---|"]
        md += [f"| {b['lo']:.1f}–{b['hi']:.1f} | {b['n']} | {b['confidence']:.2f} | "
               f"{b['accuracy']:.2f} |" for b in main["confidence"]["reliability"]["bins"]]
        md += ["", f"ECE {main['confidence']['reliability']['ece']:.3f}", ""]
    if main.get("status_ok", {}).get("n"):
        ok = main["status_ok"]
        md += [f"Frames the device would send as \"ok\": {ok['n']} ({100 * ok['share']:.1f} %), "
               f"stage-2 error mean {ok['mean_m']:.2f} m, p90 {ok['p90_m']:.2f} m, "
               f"max {ok['max_m']:.2f} m", ""]
    main["markdown"] = "\n".join(md)
    if len(reports) > 1:
        main["others"] = [{k: v for k, v in r.items() if k not in ("_per_query",)}
                          for r in reports[1:]]
    return main

"""Stage-2 training inputs beyond the paper: the tracker-like r1, look-alike r1s, the model's
own closed-loop history errors (rollout) and the synthetic history noise."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from proteus_edge.core.ship import CoordNorm
from proteus_edge.core.errors import UserError
from proteus_edge.model.data import CropTable
from proteus_edge.model.evaluate import rollout_errors
from proteus_edge.model.stage2 import Stage2Model
from proteus_edge.model.train_stage2 import (STAGE2_DEFAULTS, TupleSampler, make_batch,
                                              train_stage2)

F = 16


def walk_table(frames=12, yaws=(0, 60), decks=("L1", "L2"), deck_shift=0.0) -> CropTable:
    """Two scenes (one per deck) walking the same corridor: look-alikes across decks."""
    rows = [(f"s{d}", i, y, d, (0.3 * i + k * deck_shift, 0.0)) for k, d in enumerate(decks)
            for i in range(frames) for y in yaws]
    s, i, y, d, xy = zip(*rows)
    return CropTable(views=[None] * len(rows), xy=np.array(xy, np.float64), deck=np.array(d),
                     yaw=np.array(y, np.int64), scene=np.array(s), index=np.array(i, np.int64),
                     split=np.array(["train"] * len(rows)))


def test_tracker_r1_is_the_best_reference_on_the_query_deck():
    table = walk_table()
    rng = np.random.default_rng(0)
    # descriptors that make the other deck's twin the top-1 for every crop
    base = rng.normal(size=(12 * 2, 8))
    desc = np.concatenate([base, base + 1e-3])
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    cfg = STAGE2_DEFAULTS | {"r1_source": "tracker", "r1_random": 0.0, "topk": 3}
    sampler = TupleSampler(table, desc, None, cfg)
    top_deck = table.deck[sampler.topk[:, 0]]
    assert (top_deck != table.deck[sampler.q]).mean() > 0.9      # top-1 is the look-alike
    r1 = sampler.r1(rng, np.arange(len(sampler)))
    assert (table.deck[r1] == table.deck[sampler.q]).all()
    assert (r1 != sampler.q).all()
    # with r1_random = 1 every pick is a uniform top-K entry, wrong decks included
    sampler.cfg = cfg | {"r1_random": 1.0}
    r1 = sampler.r1(rng, np.arange(len(sampler)))
    assert np.isin(r1, sampler.topk).all()
    assert (table.deck[r1] != table.deck[sampler.q]).any()


def test_history_errors_replace_the_noise_where_given():
    table = walk_table()
    feats = np.random.default_rng(1).normal(size=(len(table), F)).astype(np.float32)
    norm = CoordNorm.fit(table.xy)
    q, r1, r2, r3 = np.array([4, 6]), np.array([0, 2]), np.array([2, 4]), np.array([0, 2])
    err = np.array([[[1.0, -2.0], [0.5, 0.5]], [[np.nan, np.nan], [np.nan, np.nan]]])
    _, _, pr, _, _ = make_batch(table, feats, norm, q, r1, r2, r3, noise_m=3.0,
                                rng=np.random.default_rng(2), hist_err=err)
    hist = norm.denormalize(pr[:, 1:].numpy().reshape(-1, 2)).reshape(2, 2, 2)
    true = np.stack([table.xy[r2], table.xy[r3]], 1)
    assert np.allclose(hist[0], true[0] + err[0], atol=1e-4)     # its own errors, exactly
    assert not np.allclose(hist[1], true[1], atol=1e-3)          # synthetic noise instead


def test_rollout_errors_walk_each_scene_and_yaw_without_the_query_itself():
    table = walk_table(frames=8, yaws=(0,), deck_shift=0.1)    # every position unique
    rng = np.random.default_rng(3)
    feats = rng.normal(size=(len(table), F)).astype(np.float32)
    desc = feats / np.linalg.norm(feats, axis=1, keepdims=True)
    norm = CoordNorm.fit(table.xy)
    torch.manual_seed(0)
    model = Stage2Model(F, dim=32, heads=4)
    rows = np.arange(len(table))
    err = rollout_errors(model, norm, table, desc, feats, rows)
    assert err.shape == (len(table), 2) and np.isfinite(err).all()
    # the first frame of every (scene, yaw) is the coarse retrieved position: never the query
    # crop itself (error 0 would be a leak), some other row's position
    first = np.flatnonzero(table.index == 0)
    assert len(first) == 2 and (np.linalg.norm(err[first], axis=1) > 0.05).all()
    est_first = table.xy[first] + err[first]
    assert all(np.isclose(np.linalg.norm(table.xy - e, axis=1), 0, atol=1e-6).any()
               for e in est_first)


def test_lookalike_r1_is_a_same_deck_place_metres_away_and_off_by_default():
    table = walk_table(frames=40)
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(len(table), 8))
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    base = TupleSampler(table, desc, None, dict(STAGE2_DEFAULTS))
    assert base.lookalike is None                     # off: no look-alike, no extra draws
    cfg = STAGE2_DEFAULTS | {"r1_lookalike": 1.0, "lookalike_m": [1.0, 6.0]}
    sampler = TupleSampler(table, desc, None, cfg)
    has = sampler.lookalike >= 0
    assert has.mean() > 0.9
    la = sampler.lookalike[has]
    d = np.linalg.norm(table.xy[la] - table.xy[sampler.q[has]], axis=1)
    assert (table.deck[la] == table.deck[sampler.q[has]]).all() and (d >= 1.0).all() \
        and (d <= 6.0).all()
    # share 1: every query with a look-alike gets it as r1; the others keep a retrieval
    r1 = sampler.r1(np.random.default_rng(3), np.arange(len(sampler)))
    assert (r1[has] == la).all() and np.isin(r1[~has], sampler.topk).all()
    # share 0.3: the same draws as share 0 up to the look-alike's, then about 30 % of the picks
    # become the look-alike and the rest stay the retrieval's
    sel = np.tile(np.flatnonzero(has), 20)
    sampler.cfg = cfg | {"r1_lookalike": 0.0}
    retr = sampler.r1(np.random.default_rng(4), sel)
    sampler.cfg = cfg | {"r1_lookalike": 0.3}
    mixed = sampler.r1(np.random.default_rng(4), sel)
    changed = mixed != retr
    assert (mixed[changed] == sampler.lookalike[sel][changed]).all()
    differs = retr != sampler.lookalike[sel]          # where a swap can show at all
    assert 0.25 < changed[differs].mean() < 0.35


@pytest.mark.parametrize("cfg, message", [
    ({"r1_lookalike": 1.5}, "share in \\[0, 1\\]"), ({"r1_lookalike": -0.1}, "share in"),
    ({"r1_lookalike": 0.2, "r1_source": "tracker"}, "needs --r1-source retrieval, not tracker"),
    ({"rollout_share": 1.2}, "--rollout-share 1.2: give a share in \\[0, 1\\]"),
    ({"history_jitter": -0.1}, "--history-jitter -0.1: give a share of 0 or more")])
def test_a_share_out_of_range_or_a_lookalike_without_retrieval_r1_is_refused(cfg, message):
    table = walk_table()
    feats = np.zeros((len(table), F), np.float32)
    with pytest.raises(UserError, match=message):
        train_stage2(table, np.eye(len(table)), feats, CoordNorm.fit(table.xy), cfg)


def test_history_noise_moves_both_frames_alike_up_to_the_jitter():
    table = walk_table()
    feats = np.zeros((len(table), F), np.float32)
    norm = CoordNorm.fit(table.xy)
    q, r1, r2, r3 = np.arange(8, 16), np.arange(0, 8), np.arange(6, 14), np.arange(4, 12)
    true_step = table.xy[r2] - table.xy[r3]

    def history(jitter_sd):
        _, _, pr, _, _ = make_batch(table, feats, norm, q, r1, r2, r3, noise_m=2.0,
                                    rng=np.random.default_rng(7), jitter_sd=jitter_sd)
        return norm.denormalize(pr[:, 1:].numpy().reshape(-1, 2)).reshape(len(q), 2, 2)

    still = history(0.0)
    assert np.abs(still[:, 0] - table.xy[r2]).max() > 0.05           # moved...
    assert np.allclose(still[:, 0] - still[:, 1], true_step, atol=1e-4)   # ...by one offset
    shaken = history(0.25)
    step_err = np.linalg.norm(shaken[:, 0] - shaken[:, 1] - true_step, axis=1)
    assert step_err.max() > 0.05
    # the same draws: the per-frame part grows in proportion to jitter_sd, the offset stays
    assert np.allclose(history(0.5) - still, 2 * (shaken - still), atol=1e-3)

"""The closed-loop tracker (core/tracker.py): re-ranking by the track, a wrong start dropped,
a contradicted start discarded, the history cleared on a deck switch. Pure numpy, no models."""
from __future__ import annotations

import numpy as np

from proteus_edge.core.tracker import Tracker, TrackerConfig

# map: a corridor on deck 1 (x = 0..19 m, y = 0) and its look-alike on deck 2 (y = 50)
POS = np.array([(float(x), 0.0) for x in range(20)] + [(float(x), 50.0) for x in range(20)])
DECK = np.array([1] * 20 + [2] * 20)
FEAT = np.zeros(4, np.float32)


def step(tr: Tracker, top, sims=None):
    top = np.asarray(top)
    sims = np.asarray(sims if sims is not None else np.linspace(0.9, 0.8, len(top)))
    pred = tr.predicted()
    sel = tr.select(top, sims)
    # stand-in for stage 2 (keeps the test about the tracker): the reference's position when it
    # agrees with the track, the track's prediction when it does not (as the network does)
    agree = sel.consistent or sel.history is None
    tr.update(FEAT, POS[sel.ref] if agree else pred, 0.0)
    return sel


def test_walking_track_runs_stage2_and_reranks_by_prediction():
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=3.0, sim_slack=0.05, rerank=True))
    assert step(tr, [0]).history is None              # coarse until two estimates exist
    assert step(tr, [1]).history is None
    sel = step(tr, [2])
    assert sel.consistent and len(sel.history) == 2
    assert np.allclose(sel.history[0][1], POS[1]) and np.allclose(sel.history[1][1], POS[0])
    # the best match is a look-alike 12 m ahead; the 2nd (0.02 lower) is where the track goes
    sel = step(tr, [15, 3], [0.90, 0.88])
    assert sel.ref == 3 and sel.consistent
    # outside the similarity slack the track does not override retrieval
    sel = step(tr, [16, 4], [0.90, 0.70])
    assert sel.ref == 16 and not sel.consistent and sel.history is not None   # coasting


def test_a_wrong_start_is_dropped_after_reset_frames():
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=3.0, reset_frames=3))
    for i in (10, 11, 12):                             # a confident but wrong start at x = 10..12
        step(tr, [i])
    sels = [step(tr, [i]) for i in (0, 1, 2)]          # retrieval now agrees elsewhere
    assert [s.consistent for s in sels] == [False, False, False]
    assert sels[2].track_reset and sels[2].history is None
    # the reset frame starts the new track: one more coarse frame, then stage 2 on it
    sels = [step(tr, [i]) for i in (3, 4)]
    assert sels[0].history is None
    assert sels[1].consistent and np.allclose(sels[1].history[1][1], POS[2])


def test_a_contradicted_start_is_discarded():
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=3.0))
    step(tr, [0])
    assert step(tr, [10]).history is None              # 10 m away: the first one is dropped
    assert len(tr.history) == 1 and np.allclose(tr.history[0][1], POS[10])
    assert step(tr, [11]).history is None              # 10 and 11 agree: the track starts
    assert step(tr, [12]).history is not None


def test_deck_switch_clears_the_history_and_on_deck_reference_is_used():
    tr = Tracker(POS, DECK, TrackerConfig(deck_switch_frames=3, gate_m=3.0))
    for i in range(3):
        step(tr, [i])
    # one look-alike frame from deck 2 on top: the held deck's best reference is used
    sel = step(tr, [23, 3], [0.9, 0.89])
    assert sel.deck == 1 and sel.ref == 3 and not sel.deck_switched
    assert step(tr, [4]).deck == 1                     # the odd vote is forgotten
    sels = [step(tr, [24 + k]) for k in range(3)]
    assert [s.deck for s in sels] == [1, 1, 2]
    assert sels[-1].deck_switched and sels[-1].history is None
    assert len(tr.history) == 1 and np.allclose(tr.history[0][1], POS[26])


def test_lost_frame_drops_the_track():
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=3.0))
    for i in range(3):
        step(tr, [i])
    tr.update(FEAT, POS[3], 0.0, keep=False)
    assert len(tr.history) == 0 and tr.select(np.array([4]), np.array([0.9])).history is None


def test_look_alikes_on_another_deck_do_not_flip_a_confirmed_track():
    tr = Tracker(POS, DECK, TrackerConfig(deck_switch_frames=3, sim_slack=0.05, hold_deck=True))
    for i in range(3):
        step(tr, [i])
    # five frames in a row whose best match is the same corridor one deck up, with the
    # track's own place close behind: the deck holds and the track goes on
    sels = [step(tr, [23 + k, 3 + k], [0.90, 0.87]) for k in range(5)]
    assert all(s.deck == 1 and s.consistent and s.ref == 3 + k for k, s in enumerate(sels))
    # the same frames without the track's place on the list do switch the deck
    sels = [step(tr, [30 + k, 15], [0.90, 0.70]) for k in range(3)]
    assert sels[-1].deck_switched and sels[-1].deck == 2


def test_lost_rule_margin_deck_and_similarity():
    tr = Tracker(POS, DECK, TrackerConfig(deck_switch_frames=3))
    sel = tr.select(np.array([2, 3]), np.array([0.9, 0.89]))      # one place: full margin
    lost, conf = tr.lost(sel, np.array([2, 3]), np.array([0.9, 0.89]))
    assert not lost and np.isclose(conf, 0.9)
    # a tie with another place (12 m away) gives half the similarity: not lost
    top, sims = np.array([2, 14]), np.array([0.9, 0.9])
    lost, conf = tr.lost(tr.select(top, sims), top, sims)
    assert not lost and np.isclose(conf, 0.45)
    # the held deck (1) only third, the other deck clearly better: the held-deck reference is
    # strongly contradicted -> lost
    top, sims = np.array([22, 23, 2]), np.array([0.95, 0.94, 0.80])
    sel = tr.select(top, sims)
    assert sel.ref == 2 and sel.deck == 1
    assert tr.lost(sel, top, sims) == (True, 0.0)
    # no reference on the held deck at all -> lost
    top, sims = np.array([22, 23]), np.array([0.95, 0.94])
    sel = tr.select(top, sims)
    assert not sel.on_deck and tr.lost(sel, top, sims)[0]
    # a weak match is lost whatever the margin
    weak = Tracker(POS, DECK, TrackerConfig(min_similarity=0.5))
    top, sims = np.array([5]), np.array([0.3])
    assert weak.lost(weak.select(top, sims), top, sims)[0]


# the stairs of the test map: at x = 19 on both decks
EXITS = {1: np.array([[19.0, 0.0]]), 2: np.array([[19.0, 50.0]])}


def test_deck_exit_rule_holds_the_deck_far_from_the_stairs():
    cfg = TrackerConfig(deck_switch_frames=3, gate_m=3.0, exit_radius_m=3.0,
                        established_frames=3, max_speed_mps=2.5)
    tr = Tracker(POS, DECK, cfg, EXITS)
    for i in range(6):                                  # an established track at x = 0..5
        step(tr, [i])
    assert tr.confirmed >= 3 and tr.deck_locked()
    # the look-alike deck takes the top for five frames, 14 m from the stairs: the deck holds
    sels = [step(tr, [26 + k, 6 + k], [0.9, 0.85]) for k in range(5)]
    assert all(s.deck == 1 and not s.deck_switched for s in sels)
    # the same tracker without exits switches after three votes
    free = Tracker(POS, DECK, cfg)
    for i in range(6):
        step(free, [i])
    sels = [step(free, [26 + k, 6 + k], [0.9, 0.85]) for k in range(3)]
    assert sels[-1].deck_switched and sels[-1].deck == 2


def test_deck_exit_rule_lets_the_deck_change_on_the_stairs():
    cfg = TrackerConfig(deck_switch_frames=3, gate_m=3.0, exit_radius_m=3.0,
                        established_frames=3)
    tr = Tracker(POS, DECK, cfg, EXITS)
    for i in range(12, 18):                             # walking up to the stairs at x = 19
        step(tr, [i])
    assert not tr.deck_locked()                         # 2 m from the exit
    sels = [step(tr, [38, 39, 37][k:k + 1]) for k in range(3)]
    assert sels[-1].deck_switched and sels[-1].deck == 2
    assert tr.confirmed == 0                            # the new deck is not established yet


def test_deck_exit_rule_unlocks_after_enough_unconfirmed_frames():
    cfg = TrackerConfig(deck_switch_frames=3, gate_m=3.0, exit_radius_m=3.0,
                        established_frames=3, max_speed_mps=5.0)
    tr = Tracker(POS, DECK, cfg, EXITS)
    for i in range(6):                                  # confirmed up to x = 5, 14 m to go
        step(tr, [i])
    for _ in range(10):                                 # 3 + 10 x 1 m < 14 m: still held
        sel = tr.select(np.array([30]), np.array([0.9]))
        tr.update(FEAT, POS[sel.ref], 0.0, keep=False)
    assert tr.held_deck == 1 and tr.deck_locked()
    tr = Tracker(POS, DECK, cfg, EXITS)
    for i in range(6):
        step(tr, [i])
    for _ in range(12):                                 # lost frames: no confirmation
        sel = tr.select(np.array([30]), np.array([0.9]))
        tr.update(FEAT, POS[sel.ref], 0.0, keep=False)
    assert tr.held_deck == 1
    assert np.isclose(tr.since_confirmed_s, 2.4) and not tr.deck_locked()  # 3 + 12 x 1 m > 14 m
    for _ in range(3):
        sel = tr.select(np.array([30]), np.array([0.9]))
        tr.update(FEAT, POS[sel.ref], 0.0, keep=False)
    assert tr.held_deck == 2


def test_held_deck_best_joins_the_list():
    tr = Tracker(POS, DECK, TrackerConfig(), EXITS)
    top, sims = np.array([22, 23]), np.array([0.95, 0.94], np.float32)
    assert tr.with_held_deck(top, sims, lambda d: (2, 0.9))[0].tolist() == [22, 23]  # no deck
    step(tr, [0])
    t2, s2 = tr.with_held_deck(top, sims, lambda d: (2, 0.9) if d == 1 else (None, None))
    assert t2.tolist() == [22, 23, 2] and np.isclose(s2[-1], 0.9)
    sel = tr.select(t2, s2)
    assert sel.deck == 1 and sel.ref == 2 and sel.on_deck
    # the held deck already on the list: unchanged
    t3, _ = tr.with_held_deck(np.array([22, 3]), sims, lambda d: (2, 0.9))
    assert t3.tolist() == [22, 3]


def test_an_estimate_out_of_walking_reach_is_no_confirmation():
    cfg = TrackerConfig(gate_m=3.0, established_frames=3, max_speed_mps=1.0)
    tr = Tracker(POS, DECK, cfg, EXITS)
    for i in range(6):
        step(tr, [i])
    n = tr.confirmed
    # the frame agrees with the track, but the estimate lands 10 m from the last confirmed
    # one, 0.2 s later: the track coasted onto a look-alike, no confirmation
    assert tr.select(np.array([6]), np.array([0.9])).consistent
    tr.update(FEAT, POS[15], 0.0)
    assert tr.confirmed == n and np.allclose(tr.last_confirmed, POS[5])
    assert np.isclose(tr.since_confirmed_s, 0.2)
    # the same jump after a 10 s gap in the frames is walkable: confirmed
    tr = Tracker(POS, DECK, cfg, EXITS)
    for i in range(6):
        step(tr, [i])
    assert tr.select(np.array([6]), np.array([0.9])).consistent
    tr.update(FEAT, POS[15], 0.0, dt_s=10.0)
    assert tr.confirmed == n + 1 and np.allclose(tr.last_confirmed, POS[15])


def test_deck_in_doubt_while_a_recent_top1_names_another_deck():
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=3.0, deck_switch_frames=4, doubt_frames=3))
    assert [step(tr, [i]).deck_doubt for i in (0, 1, 2)] == [False, False, False]
    # a stairwell: the top-1 alternates between the deck and its look-alike (rows 20+ on deck 2)
    sels = [step(tr, top) for top in ([23, 3], [4], [5], [6], [27, 7], [8])]
    assert [s.deck for s in sels] == [1] * 6                    # the deck does not flip ...
    # ... but it is in doubt for as long as the look-alike's vote is among the last 3
    assert [s.deck_doubt for s in sels] == [True, True, True, False, True, True]
    assert sels[3].consistent and sels[3].history is not None
    tr.hint(1)                                                   # the controller says the deck
    assert not step(tr, [9]).deck_doubt


def test_a_look_alike_deck_whose_top1_names_the_other_deck_now_and_then_stays_in_doubt():
    # the track holds deck 2, a look-alike of where the robot is (deck 1); every sixth top-1
    # names deck 1, never 4 frames in a row, so the deck does not flip back
    tr = Tracker(POS, DECK)
    sels = [step(tr, [i] if k % 6 == 5 else [20 + i]) for k, i in enumerate(range(1, 19))]
    assert {s.deck for s in sels} == {2}
    # the default window of votes sees deck 1's vote on every frame after its first: none "ok"
    assert all(s.deck_doubt for s in sels[5:])
    # a window of 4 votes lets 4 of those 13 frames through
    short = Tracker(POS, DECK, TrackerConfig(doubt_frames=4))
    doubt = [step(short, [i] if k % 6 == 5 else [20 + i]).deck_doubt
             for k, i in enumerate(range(1, 19))]
    assert doubt[5:].count(False) == 4


def test_reference_gate_keeps_the_track_through_a_look_alike_module_for_a_few_frames():
    # the corridor's modules repeat every 3 m: the best reference now and then jumps one
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=5.0, ref_gate_m=1.0, ref_gate_frames=2))
    for i in (0, 1, 2):
        step(tr, [i])
    assert np.allclose(tr.predicted(), POS[3])
    sel = step(tr, [6, 3, 4])                  # the best is 3 m ahead; x = 3 agrees with the track
    assert sel.ref == 3 and sel.consistent
    sel = step(tr, [7, 4], [0.90, 0.89])
    assert sel.ref == 4                        # the second frame in a row: still gated
    sel = step(tr, [8, 5], [0.90, 0.89])
    assert sel.ref == 8                        # the third: the ranking stands again
    # a best reference near the prediction is never overruled, and without a close agreeing
    # candidate the ranking stands
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=5.0, ref_gate_m=1.0))
    for i in (0, 1, 2):
        step(tr, [i])
    assert step(tr, [3, 4], [0.90, 0.89]).ref == 3
    assert step(tr, [7, 8], [0.90, 0.89]).ref == 7   # 3 m and 4 m from x = 4: none to prefer
    # off (ref_gate_m 0): the best reference
    tr = Tracker(POS, DECK, TrackerConfig(gate_m=5.0, ref_gate_m=0.0))
    for i in (0, 1, 2):
        step(tr, [i])
    assert step(tr, [6, 3], [0.90, 0.89]).ref == 6


def test_reference_gate_holds_off_while_retrieval_keeps_contradicting_the_track():
    def walk(tr, x, top):
        """One frame at x metres: the tracker picks from `top` (near ties), and the track
        follows the truth (a stage 2 that got it right), so only the gate's choice is tested."""
        sel = tr.select(np.asarray(top), np.asarray([0.90, 0.89][:len(top)]))
        tr.update(FEAT, POS[x], 0.0)
        return sel.ref

    def refs(hold):
        tr = Tracker(POS, DECK, TrackerConfig(gate_m=5.0, ref_gate_m=1.0, ref_gate_frames=1,
                                              ref_gate_hold=hold))
        for x in (0, 1, 2):
            walk(tr, x, [x])
        return [walk(tr, x, top) for x, top in
                ((3, [6, 3]), (4, [7, 4]), (5, [8, 5]), (6, [6, 7]), (7, [10, 7]))]

    # x = 3: one flip bridged; x = 4: the ranking stands; x = 5: with the hold still the
    # ranking (the retrieval has contradicted the track twice running); x = 6: the best agrees
    # again, which reopens the gate, so x = 7's flip is bridged
    assert refs(hold=True) == [3, 7, 8, 6, 7]
    # without the hold the gate alternates with the ranking while the contradiction lasts
    assert refs(hold=False) == [3, 7, 5, 6, 7]

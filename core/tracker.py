"""The closed-loop track: which map reference and which history stage 2 gets each frame.

On the device the two previous positions stage 2 fuses are its own earlier estimates. Fed
blindly, one wrong start (a look-alike corridor on another deck) is followed for a whole run:
the network learned from true histories that the track is right. The tracker keeps the history
honest, with rules a robotics engineer can read and tune (numpy only; the edge runtime and
`proteus-edge eval` run this same code, so the closed-loop figures are the device's):

- deck: the top-1 reference votes; the deck changes after `deck_switch_frames` consecutive votes
  for the same other deck (one odd frame does not flip it); a change clears the history.
  (`hold_deck`, off by default: a frame whose list still holds the track's place on the held
  deck votes for the held deck.)
- deck exits (where the survey walked from deck to deck: calib.ship.deck_exits): a deck held
  by an established track (`established_frames` confirmed estimates) does not change while the
  last confirmed estimate lies farther from every exit of the deck than `exit_radius_m` plus
  the walk at `max_speed_mps` since: a robot changes deck on the stairs. An estimate the
  robot could not have walked to from the last confirmed one is no confirmation. The caller
  adds the held deck's best map reference to a list that has none (`with_held_deck`), so a
  look-alike deck that takes the whole top-K leaves the frame on the held deck (lost when the
  look-alike is clearly better) instead of throwing it onto the other deck.
- reference: the best top-K reference on the held deck. (`rerank`, off by default: among those
  within `sim_slack` of the best, the one nearest the track's constant-velocity prediction.)
  The reference gate (`ref_gate_m`, on by default): when the best one lies
  farther than `ref_gate_m` from the prediction, the best-ranked agreeing reference within
  `ref_gate_m` of it is taken instead, for at most `ref_gate_frames` frames in a row; then the
  ranking stands (`ref_gate_hold`: until the best agrees with the prediction again), so a
  track that went wrong is pulled back by retrieval.
- consistency: no top-K reference on the held deck within `gate_m` of the prediction and within
  `sim_slack` of the best similarity -> the frame disagrees with the track ("coasting": stage 2 still
  runs on the best reference, the estimate is flagged as not confirmed); after `reset_frames`
  disagreeing frames in a row the track is dropped and restarts from retrieval.
- start: a new track needs two consecutive coarse (retrieved) positions within `gate_m` of each
  other before stage 2 runs on them; otherwise the older one is discarded.
- lost: the chosen reference's cosine below `min_similarity`, or its retrieval confidence (the
  margin over the best top-K reference of another place) below `lost_confidence`, or no top-K
  reference on the held deck: no stage 2, and the track is dropped (`lost`).
- deck in doubt: while any of the last `doubt_frames` top-1 references (this frame's
  included) lay on another deck than the decided one, the selection says so (`deck_doubt`);
  the caller then reports the frame as not "ok" and its confidence at most
  `doubt_confidence`. A stairwell looks the same on every deck, and there the estimate is
  self-consistent on the wrong deck: the confidence fitted on the survey's val walk (whose
  deck is always right) cannot see it.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np


@dataclass
class TrackerConfig:
    # Consecutive frames voting for another deck before it flips: at 3 an inspection run flips
    # to a look-alike deck, more frames only delay a real change (4 frames are 0.8 s at 5 Hz);
    # 8, better on six development vessels, was worse on the held-out ones. Measured in
    # docs/experiments.md ("The tracker's deck rules", "How many votes flip the deck?").
    deck_switch_frames: int = 4
    gate_m: float = 5.0             # a reference this far from the prediction disagrees
    sim_slack: float = 0.05         # similarity below the best that re-ranking may still pick
    reset_frames: int = 5           # disagreeing frames in a row before the track restarts
    # Off by default (docs/experiments.md): re-ranking by the track feeds stage 2 a reference
    # that confirms its own history, and holding the deck on look-alikes also holds a track
    # that started on the wrong deck.
    rerank: bool = False            # pick the agreeing reference nearest the prediction
    hold_deck: bool = False         # a look-alike whose list holds the track's place: no vote
    place_radius_m: float = 3.0     # references closer than this to the top-1 are "the same place"
    margin_full: float = 0.05       # similarity margin at which the confidence saturates
    min_similarity: float = 0.2     # chosen reference's cosine below this: lost
    lost_confidence: float = 0.05   # retrieval confidence below this: lost (strongly contradicted)
    # The deck-exit rule (needs the exits). 1.5 m/s bounds a walker's sustained speed on the
    # survey; each part of the rule measured in docs/experiments.md ("The tracker's deck rules").
    exit_radius_m: float = 3.0      # a deck change is possible this close to an exit
    established_frames: int = 5     # confirmed estimates on a deck before the rule holds it
    max_speed_mps: float = 1.5      # sustained walking speed bound, for reachability
    frame_period_s: float = 0.2     # time per frame when the caller gives none (5 Hz)
    # The deck-doubt rule: by a stairwell, which looks the same on every deck, an estimate can be
    # self-consistent on the wrong deck; the rule keeps such frames from going out as "ok"
    # (measured in docs/experiments.md, "The tracker's deck rules"). 12 votes (2.4 s at 5 Hz),
    # not 4: on a look-alike deck the top-1 names the right deck now and then, seldom within 4
    # frames ("A longer window of deck doubt").
    doubt_frames: int = 12          # recent top-1 votes that must all name the decided deck
    doubt_confidence: float = 0.5   # the confidence cap while the deck is in doubt
    # The reference gate (0: off). The top-K references are near ties (top-1 to top-5 cosine
    # 0.002 apart, median, demo vessel), so which of them ranks first is close to chance, and
    # in a corridor of identical door modules it is now and then a module or three away.
    # When the best reference lies farther than `ref_gate_m` from the track's prediction, an
    # agreeing one within `ref_gate_m` of it is taken for at most `ref_gate_frames` frames;
    # then the ranking stands, and with `ref_gate_hold` the gate stays shut until the best
    # reference agrees with the prediction again, so a retrieval that keeps contradicting the
    # track wins every frame (a track that is off, or off the map, is not held there). One
    # frame, not two: where the track is the one that is off, two frames of fighting a right
    # retrieval cost val; the variants measured in docs/experiments.md ("The reference gate").
    ref_gate_m: float = 0.5         # best reference this far from the prediction: look for another
    ref_gate_frames: int = 1        # frames in a row the gate may overrule the ranking
    ref_gate_hold: bool = True      # after it, no gate until the best agrees with the track


class DeckVote:
    """The deck changes only after `switch_frames` consecutive frames vote for the same other
    deck; one odd frame does not flip it."""

    def __init__(self, switch_frames: int = 3):
        self.switch_frames = max(1, int(switch_frames))
        self.current: int | None = None
        self._candidate: int | None = None
        self._count = 0

    def update(self, vote: int) -> tuple[int, bool]:
        """Feed this frame's vote; returns (decided deck, switched now)."""
        if self.current is None:
            self.current = vote
            return vote, False
        if vote == self.current:
            self._candidate, self._count = None, 0
            return self.current, False
        if vote == self._candidate:
            self._count += 1
        else:
            self._candidate, self._count = vote, 1
        if self._count >= self.switch_frames:
            self.current, self._candidate, self._count = vote, None, 0
            return self.current, True
        return self.current, False

    def hint(self, deck: int | None) -> None:
        """A deck given from outside (controller's deck hint): taken at once."""
        self.current, self._candidate, self._count = deck, None, 0


@dataclass
class Selection:
    ref: int                  # the map reference stage 2 gets as r1
    deck: int | str           # the decided deck (as the map's deck array holds it)
    deck_switched: bool
    on_deck: bool             # some top-K reference lies on the decided deck
    consistent: bool          # the reference agrees with the track (False: coasting or no track)
    history: list | None      # [(feature, position_m, azimuth) at t-1, t-2] or None: no stage 2
    track_reset: bool = False
    deck_doubt: bool = False  # a recent top-1 named another deck (the deck-doubt rule)


class Tracker:
    def __init__(self, positions: np.ndarray, deck_index: np.ndarray,
                 config: TrackerConfig | None = None, exits: dict | None = None):
        """`exits`: {deck: [n, 2] metres} where the decks connect, as `deck_index` names the
        decks (None: no deck-exit rule)."""
        self.positions = np.asarray(positions, np.float64)
        self.deck_index = np.asarray(deck_index)
        self.config = config or TrackerConfig()
        self.exits = None if exits is None else \
            {d: np.asarray(v, np.float64).reshape(-1, 2) for d, v in exits.items()}
        self.deck_vote = DeckVote(self.config.deck_switch_frames)
        self.history: collections.deque = collections.deque(maxlen=2)   # (feat, pos_m, az)
        # the latest top-1 references' decks (the deck-doubt rule)
        self.votes: collections.deque = collections.deque(
            maxlen=max(1, self.config.doubt_frames))
        self.misses = 0             # disagreeing frames in a row
        self.gated = 0              # frames in a row the reference gate overruled the ranking
        self.gate_closed = False    # ref_gate_hold: the ranking was forced, the gate waits
        self._forget_deck()

    def _forget_deck(self) -> None:
        self.confirmed = 0          # confirmed estimates since the deck was decided
        self.last_confirmed = None  # the latest confirmed position on the held deck
        self.since_confirmed_s = 0.0    # seconds since it
        self._consistent = False    # this frame's selection agrees with the track

    def reset(self) -> None:
        self.history.clear()
        self.misses = 0
        self.gated = 0
        self.gate_closed = False

    def hint(self, deck: int | None) -> None:
        self.deck_vote.hint(deck)
        self.votes.clear()
        self.reset()
        self._forget_deck()

    @property
    def held_deck(self):
        return self.deck_vote.current

    def with_held_deck(self, top: np.ndarray, top_sims: np.ndarray, best_on) -> tuple:
        """The list with the held deck's best map reference appended when none of `top` lies
        on it; `best_on(deck) -> (row, similarity)` searches the whole map. (The deck after
        `select` is the held one or the top-1's, so the list then always has a candidate.)"""
        held = self.held_deck
        if held is None or (self.deck_index[top] == held).any():
            return top, top_sims
        row, sim = best_on(held)
        if row is None:
            return top, top_sims
        return np.append(top, row), np.append(top_sims, np.float32(sim))

    def deck_locked(self) -> bool:
        """The deck-exit rule: the held deck cannot change now."""
        cfg = self.config
        held = self.held_deck
        if self.exits is None or held is None or self.last_confirmed is None or \
                self.confirmed < cfg.established_frames:
            return False
        exits = self.exits.get(held)
        if exits is None or not len(exits):
            return False        # where this deck connects is unknown: no rule
        dist = float(np.min(np.hypot(*(exits - self.last_confirmed).T)))
        return dist > cfg.exit_radius_m + cfg.max_speed_mps * self.since_confirmed_s

    def _reachable(self, position_m: np.ndarray, dt_s: float) -> bool:
        """Could the robot walk from the last confirmed estimate to here by now (`gate_m` plus
        the walk at `max_speed_mps`)? A track that coasted onto a look-alike agrees with itself
        there, but it is no confirmation of where the robot is."""
        if self.last_confirmed is None:
            return True
        reach = self.config.gate_m + self.config.max_speed_mps * (self.since_confirmed_s + dt_s)
        return float(np.hypot(*(position_m - self.last_confirmed))) <= reach

    def predicted(self) -> np.ndarray | None:
        if len(self.history) < 2:
            return None
        p1, p2 = self.history[-1][1], self.history[-2][1]
        return 2.0 * p1 - p2

    def select(self, top: np.ndarray, top_sims: np.ndarray) -> Selection:
        """`top`: map rows sorted by similarity (best first), `top_sims` their cosines."""
        vote = self.deck_index[top[0]].item()
        self.votes.append(vote)
        sel = self._select(top, top_sims, vote)
        sel.deck_doubt = any(v != sel.deck for v in self.votes)
        return sel

    def _select(self, top: np.ndarray, top_sims: np.ndarray, vote) -> Selection:
        """`vote`: the top-1's deck, which the rules below may overrule."""
        cfg = self.config
        pred = self.predicted()
        held = self.deck_vote.current
        best = float(top_sims[0])
        if cfg.hold_deck and pred is not None and vote != held and \
                self._near(top, top_sims, best, pred, held).any():
            vote = held     # a look-alike on another deck, but the track's place is on the list
        if vote != held and self.deck_locked():
            vote = held     # far from the stairs: the other deck is a look-alike
        deck, switched = self.deck_vote.update(vote)
        if switched:
            self.reset()            # the history's positions belong to the other deck
            self._forget_deck()
        self._consistent = False
        on = self.deck_index[top] == deck
        cands, sims = top[on], top_sims[on]
        if not len(cands):
            return Selection(int(top[0]), deck, switched, False, False, None)
        if switched:
            pred = None
        if pred is None:
            ref = int(cands[0])
            if self.history and np.linalg.norm(self.positions[ref] - self.history[-1][1]) > \
                    cfg.gate_m:
                self.history.clear()    # a start that this frame contradicts
            return Selection(ref, deck, switched, True, False, None)
        near = self._near(cands, sims, best, pred, deck)
        if near.any():
            self.misses = 0
            self._consistent = True
            ref = int(cands[0])
            if cfg.rerank:
                agree = cands[near]
                ref = int(agree[np.argmin(np.linalg.norm(self.positions[agree] - pred, axis=1))])
            elif cfg.ref_gate_m > 0:
                ref = self._gate(cands, near, pred)
            return Selection(ref, deck, switched, True, True, list(reversed(self.history)))
        self.misses += 1
        if self.misses >= cfg.reset_frames:
            self.reset()
            return Selection(int(cands[0]), deck, switched, True, False, None, track_reset=True)
        return Selection(int(cands[0]), deck, switched, True, False,
                         list(reversed(self.history)))

    def _gate(self, cands: np.ndarray, near: np.ndarray, pred: np.ndarray) -> int:
        """The reference gate: `cands` best first, `near` those that agree with the track."""
        cfg = self.config
        d = np.linalg.norm(self.positions[cands] - pred, axis=1)
        if d[0] <= cfg.ref_gate_m:
            self.gated, self.gate_closed = 0, False     # retrieval agrees with the track
            return int(cands[0])
        if self.gated >= cfg.ref_gate_frames or self.gate_closed:
            self.gated = 0          # the ranking stands
            self.gate_closed = cfg.ref_gate_hold
            return int(cands[0])
        close = np.flatnonzero(near & (d <= cfg.ref_gate_m))
        if not len(close):
            return int(cands[0])
        self.gated += 1
        return int(cands[close[0]])

    def retrieval_confidence(self, sel: Selection, top: np.ndarray, top_sims: np.ndarray,
                             ref_sim: float) -> float:
        """The margin of the chosen reference's similarity (`ref_sim`) over the best top-K
        reference of another place (farther than `place_radius_m`, or on another deck). Margin
        0 (a tie between two places) gives half the similarity, +margin_full or more the
        similarity itself, -margin_full or less (another place clearly better) zero; 0 when no
        top-K reference lies on the held deck."""
        if not sel.on_deck:
            return 0.0
        cfg = self.config
        d = np.hypot(*(self.positions[top] - self.positions[sel.ref]).T)
        other = (d > cfg.place_radius_m) | (self.deck_index[top] != self.deck_index[sel.ref])
        margin = ref_sim - float(top_sims[other][0]) if other.any() else cfg.margin_full
        return float(np.clip(0.5 + 0.5 * margin / cfg.margin_full, 0.0, 1.0) *
                     np.clip(ref_sim, 0.0, 1.0))

    def lost(self, sel: Selection, top: np.ndarray, top_sims: np.ndarray) -> tuple[bool, float]:
        """(lost, retrieval confidence) for this frame's selection."""
        ref_sim = float(top_sims[np.flatnonzero(top == sel.ref)[0]])
        conf = self.retrieval_confidence(sel, top, top_sims, ref_sim)
        return ref_sim < self.config.min_similarity or conf < self.config.lost_confidence, conf

    def _near(self, refs, sims, best: float, pred, deck) -> np.ndarray:
        """Which of `refs` (similarities `sims`) are on `deck`, within the gate of the
        prediction and within the similarity slack of `best` (the best of the whole list)."""
        cfg = self.config
        d = np.linalg.norm(self.positions[refs] - pred, axis=1)
        return (self.deck_index[refs] == deck) & (d <= cfg.gate_m) & \
            (sims >= best - cfg.sim_slack)

    def update(self, feature: np.ndarray, position_m: np.ndarray, azimuth: float,
               keep: bool = True, dt_s: float | None = None) -> None:
        """Record this frame's estimate; `keep=False` (lost) drops the track. `dt_s`: time
        since the previous frame (None: `frame_period_s`)."""
        position_m = np.asarray(position_m, np.float64)
        dt_s = self.config.frame_period_s if dt_s is None else max(0.0, float(dt_s))
        if keep and self._consistent and self._reachable(position_m, dt_s):
            self.confirmed += 1
            self.last_confirmed = position_m.copy()
            self.since_confirmed_s = 0.0
        else:
            self.since_confirmed_s += dt_s
        self._consistent = False
        if not keep:
            self.reset()
            return
        self.history.append((np.array(feature, np.float32, copy=True), position_m.copy(),
                             float(azimuth)))

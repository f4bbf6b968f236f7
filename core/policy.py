"""What a frame whose stage 2 ran is sent as: its calibrated confidence and whether it is "ok".

The edge runtime (edge/localizer.py, one frame at a time) and `proteus-edge eval` (model/,
arrays of frames) run this same code, so the eval's figures are the device's:

- the confidence: P(stage-2 error <= threshold) from the logistic model fitted on the survey's
  val walk (model/confidence.py fits it; the models folder's confidence.json, the manifest's
  "confidence"), on cues the device has at run time (`FEATURES`, computed by `cues`);
- the model for a frame: the top level for estimates retrieved with several panorama views,
  the "single_view" entry for the boresight crop alone (`confidence_model`);
- the deck-doubt rule (core/tracker.py): while the deck is in doubt the confidence is capped
  (`stated_confidence`) and the frame is never "ok" (`sent_as_ok`);
- the views' agreement (`views_agree`): a panorama is retrieved by its views together, and a
  track one door module off can be retrieved that way too, while the view behind, searched on
  its own, still finds the place it is at. A frame is "ok" only where every further view's own
  best map crop lies on the reference's deck within `VIEWS_AGREE_M` of it;
- the deck told apart (`deck_told_apart`): the decks of a ship look alike (one plan, the same
  stairwell), and a track on the wrong one agrees with itself frame after frame. A frame is "ok"
  only where the reference's place beats the best place of every other deck by `DECK_MARGIN`.
"""
from __future__ import annotations

import numpy as np

FEATURES = ("sim_top1", "margin", "log_r1_hist_dist", "log_est_pinit_dist", "w_max")
OK_CONFIDENCE = 0.2     # stage 2 ran but the confidence is below this: sent as "coarse"
# A further view's own best crop farther than this from the reference: not "ok". Chosen on the
# development vessels (docs/experiments.md, "Is ok within 1 m?").
VIEWS_AGREE_M = 0.5
# The reference's cosine over the best of every other deck's map places, below which the deck
# is not told apart: not "ok". The smallest of 0.0005 / 0.001 / 0.002 with no "ok" frame on a
# wrong deck on the development vessels (docs/experiments.md, "Is the deck told apart?").
DECK_MARGIN = 0.001


def cues(sims: np.ndarray, r1_xy, hist_xy, est_xy, pinit_xy, weights) -> np.ndarray:
    """sims [N,K] (top-K similarities, best first), r1_xy [N,2], hist_xy [N,2,2], est/pinit
    [N,2], weights [N,3] -> [N, len(FEATURES)]. With one similarity the margin is 0."""
    sims = np.asarray(sims, np.float64)
    margin = sims[:, 0] - sims[:, 1] if sims.shape[1] > 1 else np.zeros(len(sims))
    spread = np.linalg.norm(np.asarray(r1_xy) - np.asarray(hist_xy).mean(axis=1), axis=1)
    moved = np.linalg.norm(np.asarray(est_xy) - np.asarray(pinit_xy), axis=1)
    return np.stack([sims[:, 0], margin, np.log(spread + 0.05), np.log(moved + 0.05),
                     np.asarray(weights).max(axis=1)], axis=1)


def predict(model: dict, x: np.ndarray) -> np.ndarray:
    """The logistic model's P(error <= threshold) for cues `x` [N, len(FEATURES)]."""
    z = (x - np.asarray(model["mean"])) / np.asarray(model["std"])
    return 1 / (1 + np.exp(-np.clip(z @ np.asarray(model["weights"]) + model["bias"], -30, 30)))


def confidence_model(calibration, several_views: bool) -> dict | None:
    """The confidence model for estimates retrieved with several views (the top level of
    `calibration`) or with the boresight crop alone (its "single_view" entry when it has one,
    else the top level); None when there is none."""
    valid = lambda m: isinstance(m, dict) and "weights" in m
    if not valid(calibration):
        return None
    single = calibration.get("single_view")
    return single if not several_views and valid(single) else calibration


def stated_confidence(confidence, deck_doubt, cap: float):
    """The confidence as sent: at most `cap` while the deck is in doubt. Scalars or arrays."""
    return np.where(deck_doubt, np.minimum(confidence, cap), confidence)


def views_agree(view_xy, view_deck, ref_xy, ref_deck, radius_m: float = VIEWS_AGREE_M):
    """Whether every further view's own best map crop (positions `view_xy` [..., V-1, 2], decks
    `view_deck` [..., V-1]) lies on the reference's deck `ref_deck` [...] within `radius_m` of
    the reference's position `ref_xy` [..., 2]. One frame or arrays of frames."""
    d = np.linalg.norm(np.asarray(view_xy, np.float64) -
                       np.asarray(ref_xy, np.float64)[..., None, :], axis=-1)
    same_deck = np.asarray(view_deck) == np.asarray(ref_deck)[..., None]
    return np.all((d <= radius_m) & same_deck, axis=-1)


def deck_told_apart(ref_sim, other_deck_sim, margin: float = DECK_MARGIN):
    """Whether the reference's similarity `ref_sim` beats `other_deck_sim`, the best similarity
    of a map place on any other deck, by `margin`. Scalars or arrays."""
    return np.asarray(ref_sim, np.float64) - np.asarray(other_deck_sim, np.float64) >= margin


def sent_as_ok(consistent, deck_doubt, confidence, ok_confidence: float, agree=True,
               apart=True):
    """The "ok" status of a frame whose stage 2 ran: the track agrees with the reference, the
    deck is not in doubt, the views agree (`views_agree`; True for a single crop, which has no
    further view), the deck is told apart (`deck_told_apart`), whatever the model says
    otherwise, and the confidence reaches `ok_confidence`. Scalars or arrays."""
    ok = np.logical_and(consistent, np.logical_not(deck_doubt))
    ok = np.logical_and(ok, np.logical_and(agree, apart))
    return np.logical_and(ok, np.asarray(confidence) >= ok_confidence)

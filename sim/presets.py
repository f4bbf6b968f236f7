"""Named generation presets (plain dicts, as hloc does): vessel size, image sizes, run lengths.

- tiny: for tests — a short vessel, every scene present, every 8th 5 Hz frame rendered, small
  images; generates in well under a minute on two cores.
- demo: >= 1,200 survey panoramas (1024x512) over the four decks plus two inspection runs
  recorded at 2048x1024 as a real 360° camera would give; ~10 minutes on two cores.
- xhz: about the paper's Version-1 scale (~3,100 survey panoramas): a longer vessel, a survey
  that passes every corridor twice and laps the engine room twice, three full inspection runs
  across all decks (~1,300 panoramas each at 2048x1024: about an hour on two cores).
"""
from __future__ import annotations

import copy

from proteus_edge.core.errors import UserError

PRESETS: dict[str, dict] = {
    "tiny": {
        "vessel": {"modules": 4, "engine_length": 16.0, "open_deck_length": 7.0},
        "survey_size": (512, 256),
        "replay_size": (512, 256),
        "crop_size": 128,
        "frame_stride": 8,          # render every 8th 5 Hz sample (timestamps stay true)
        "survey_cabins": 1,
        "survey_passes": 1,
        "engine_laps": 1,           # laps of the engine-room loop in the survey
        "inspections": ["inspect_01", "inspect_02"],
        "inspect_scale": 0.5,       # fraction of the full inspection routes walked
    },
    "demo": {
        "vessel": {"modules": 5, "engine_length": 24.0, "open_deck_length": 7.0},
        "survey_size": (1024, 512),
        "replay_size": (2048, 1024),
        "crop_size": 320,
        "frame_stride": 1,
        "survey_cabins": 1,
        "survey_cabin_decks": ["L1"],
        "survey_passes": 1,
        "engine_laps": 1,
        "inspections": ["inspect_01", "inspect_02"],
        "inspect_scale": 0.2,
    },
    "xhz": {
        "vessel": {"modules": 8, "engine_length": 30.0, "open_deck_length": 9.0},
        "survey_size": (1024, 512),
        "replay_size": (2048, 1024),
        "crop_size": 320,
        "frame_stride": 1,
        "survey_cabins": 1,
        "survey_passes": 2,
        "engine_laps": 2,
        "inspections": ["inspect_01", "inspect_02", "inspect_03"],
        "inspect_scale": 1.0,
    },
}


def get(name: str) -> dict:
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}")
    cfg = copy.deepcopy(PRESETS[name])
    cfg["name"] = name
    return cfg

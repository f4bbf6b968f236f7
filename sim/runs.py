"""The runs of a generation: one survey (mapping) run and inspection runs at other times.

Runs differ as real runs do: time of day (sun height and direction, day or night on the open
deck), lamp intensity and colour temperature, lamps that are off (single ones and whole
sections), camera exposure, gain limit, noise, exposure time (motion blur), JPEG quality,
white-balance error, a few moved objects (a cart, cabin doors open or closed), the walker
(camera height, speed) and routes offset laterally from the survey's.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from proteus_edge.sim.camera import SensorSettings
from proteus_edge.sim.render import Lighting
from proteus_edge.sim.routes import Pose, WalkStyle, plan, walk
from proteus_edge.sim.vessel import LIVING, MODULE, Vessel

EPOCH_MS = 1_747_042_200_000        # 2025-05-12 09:30:00 UTC: the survey's start


@dataclass
class RunSpec:
    name: str
    kind: str                          # "survey" | "inspect"
    index: int                         # seeds this run's per-frame Generators
    start_ms: int
    time_of_day: str
    size: tuple[int, int]              # capture (and MCAP) panorama size
    daylight: bool
    sun_elevation_deg: float
    sun_azimuth_deg: float
    lamp_gain: float
    lamp_tint: tuple
    lamps_off: list[int]
    sensor: SensorSettings
    style: WalkStyle
    doors: dict[str, str]
    carts: list[dict]
    steps: list
    poses: list[Pose] = field(default_factory=list, repr=False)

    def lighting(self, vessel: Vessel) -> Lighting:
        on = np.ones(len(vessel.lamps), bool)
        on[self.lamps_off] = False
        el, az = np.radians(self.sun_elevation_deg), np.radians(self.sun_azimuth_deg)
        sun = (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el)))
        return Lighting(lamp_on=on, lamp_gain=self.lamp_gain, lamp_tint=self.lamp_tint,
                        daylight=self.daylight, sun_dir=sun,
                        sun_power=6.0 * min(1.0, max(0.15, np.sin(el) * 2.0)) if self.daylight else 0.0,
                        sky_power=1.0 if self.daylight else 1.0, cloudiness=0.35, seed=vessel.seed)

    def conditions(self) -> dict:
        """What vessel.json records about this run."""
        return {"kind": self.kind, "start_ms": self.start_ms, "time_of_day": self.time_of_day,
                "capture_size": list(self.size), "daylight": self.daylight,
                "sun_elevation_deg": round(self.sun_elevation_deg, 1),
                "sun_azimuth_deg": round(self.sun_azimuth_deg, 1),
                "lamp_gain": self.lamp_gain, "lamp_tint": list(self.lamp_tint),
                "lamps_off": len(self.lamps_off), "sensor": asdict(self.sensor),
                "walk": asdict(self.style),
                "doors_open": sorted(d for d, s in self.doors.items() if s == "open"),
                "carts": self.carts, "route": [list(map(str, s)) for s in self.steps],
                "frames": len(self.poses)}


def _cabin_choice(vessel: Vessel, n: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    """n cabins spread along the corridor (the same on every deck: identical layouts)."""
    m = vessel.params.modules
    ks = sorted(set(int(round(x)) for x in np.linspace(0.5, m - 1.5, n)))
    return [(k, int(rng.choice([-1, 1]))) for k in ks]


def survey_steps(vessel: Vessel, cfg: dict, rng: np.random.Generator) -> list:
    Lc = vessel.Lc
    steps: list = [("start", "L0")] + [("engine_loop", {})] * cfg["engine_laps"] + [("stairs", "L0", True)]
    for lvl in LIVING:
        for p in range(cfg["survey_passes"]):
            cabins = _cabin_choice(vessel, cfg["survey_cabins"], np.random.default_rng([vessel.seed, 9, p]))
            if lvl in cfg.get("survey_cabin_decks", LIVING):
                for k, s in sorted(cabins, key=lambda c: -c[0]):
                    steps.append(("cabin", lvl, k, s))
            if lvl == "L1":
                steps.append(("corridor", lvl, 1.0, -0.2))
            else:
                steps.append(("open_deck", lvl, {"reverse": p % 2 == 1, "stop": 1.5}))
            steps.append(("corridor", lvl, Lc - 0.4, 0.2))
        steps.append(("landing", lvl))
        if lvl != "L3":
            steps.append(("stairs", lvl, True))
    return steps


def inspection_steps(name: str, vessel: Vessel, scale: float) -> list:
    Lc, m = vessel.Lc, vessel.params.modules
    k_mid = max(0, int(m * 0.6))
    if name == "inspect_01":     # afternoon: L1 corridor -> stairs -> L2 corridor (-> open deck)
        steps = [("at", "L1", Lc * (1 - 0.6 * scale) if scale >= 0.5 else Lc - 2.5)]
        if scale >= 0.5:
            steps.append(("cabin", "L1", k_mid, 1))
        steps += [("landing", "L1"), ("stairs", "L1", True)]
        if scale >= 1:
            steps += [("open_deck", "L2", {"reverse": True}), ("landing", "L2"),
                      ("stairs", "L1", False), ("stairs", "L0", False), ("engine_loop", {"reverse": True})]
        elif scale >= 0.5:
            steps += [("corridor", "L2", Lc * (1 - 0.35 * scale), -0.1)]
        else:
            steps += [("corridor", "L2", Lc - 2.0, -0.1)]
        return steps
    if name == "inspect_02":     # night: out onto the open deck of L2, then down to the engine room
        steps = [("at", "L2", min(Lc - 1.0, 1.5 + 2 * MODULE * scale)),
                 ("open_deck", "L2", {"stop": 1.5, "short": scale < 0.5})]
        if scale >= 1:
            steps += [("landing", "L2"), ("stairs", "L2", True), ("open_deck", "L3", {"reverse": True}),
                      ("landing", "L3"), ("stairs", "L2", False), ("stairs", "L1", False),
                      ("stairs", "L0", False), ("engine_loop", {"fraction": 0.6})]
        else:
            steps += [("corridor", "L2", 2.5 if scale >= 0.5 else 1.5)]
        return steps
    if name == "inspect_03":     # dusk: engine room loop, then L1 and L3 corridors
        return [("start", "L0"), ("engine_loop", {"reverse": False}), ("stairs", "L0", True),
                ("cabin", "L1", max(0, m // 3), -1), ("corridor", "L1", 1.5), ("landing", "L1"),
                ("stairs", "L1", True), ("stairs", "L2", True), ("corridor", "L3", Lc * 0.3),
                ("landing", "L3")]
    raise ValueError(f"unknown inspection run {name!r}")


def _lamps_off(vessel: Vessel, rng: np.random.Generator, p_single: float, sections: int) -> list[int]:
    off = set(int(i) for i in np.nonzero(rng.random(len(vessel.lamps)) < p_single)[0])
    groups = sorted({l.group for l in vessel.lamps if l.group.endswith(("corridor", "engine"))})
    for g in rng.choice(groups, size=min(sections, len(groups)), replace=False):
        idx = [i for i, l in enumerate(vessel.lamps) if l.group == g]
        xs = np.array([vessel.lamps[i].pos[0] for i in idx])
        lo = float(rng.uniform(xs.min(), xs.max()))
        off |= {i for i, x in zip(idx, xs) if lo <= x <= lo + 7.0}      # a dark stretch
    return sorted(off)


def make_runs(vessel: Vessel, cfg: dict, seed: int) -> list[RunSpec]:
    """All runs of a preset with their walked poses (deterministic from the seed)."""
    runs: list[RunSpec] = []
    rng = np.random.default_rng([seed, 4242])
    doors = vessel.door_states_default()
    surveyed = set()
    steps = survey_steps(vessel, cfg, rng)
    for st in steps:
        if st[0] == "cabin":
            surveyed.add((st[1], st[2], st[3]))
    open_survey = dict(doors)
    for lvl, k, s in surveyed:
        open_survey[f"{lvl}.{vessel.cabin(lvl, k, s)['number']}"] = "open"
    Lc = vessel.Lc
    runs.append(RunSpec(
        "survey", "survey", 0, EPOCH_MS, "09:30", tuple(cfg["survey_size"]), True,
        38.0, float(rng.uniform(-180, 180)), 1.0, (1.0, 1.0, 1.0), [],
        SensorSettings(exposure_bias=1.0, max_gain=8.0, exposure_time_s=1 / 120, read_noise=0.0015,
                       shot_noise=0.0003, wb_error=(1.0, 1.0, 1.0), seam_gain=1.02, jpeg_quality=92),
        WalkStyle(cam_height=1.70, offset=0.0, speed=1.3, drift_deg=12.0),
        open_survey, [{"level": "L1", "x": Lc * 0.35 + 0.5, "s": -1},
                      {"level": "L2", "x": Lc * 0.7 + 0.5, "s": 1, "kind": "laundry"}], steps))
    presets = {
        "inspect_01": dict(tod="15:10", hours=5.67, day=True, el=14.0, gain=0.85, tint=(1.08, 1.0, 0.88),
                           p_off=0.15, sections=2,
                           sensor=SensorSettings(0.85, 8.0, 1 / 60, 0.0025, 0.0005, (1.04, 1.0, 0.94), 0.6, 0.96, 0.15, 82),
                           style=WalkStyle(1.62, 0.25, 1.0, 18.0, 0.03)),
        "inspect_02": dict(tod="22:40", hours=13.17, day=False, el=-20.0, gain=0.75, tint=(0.92, 0.98, 1.1),
                           p_off=0.25, sections=3,
                           sensor=SensorSettings(1.1, 5.0, 1 / 30, 0.003, 0.0006, (0.98, 1.0, 1.03), 0.3, 1.04, 0.2, 75),
                           style=WalkStyle(1.78, -0.22, 1.2, 16.0, 0.022)),
        "inspect_03": dict(tod="18:50", hours=9.33, day=True, el=4.0, gain=0.95, tint=(1.0, 0.97, 0.95),
                           p_off=0.1, sections=1,
                           sensor=SensorSettings(0.95, 8.0, 1 / 90, 0.002, 0.0004, (1.02, 1.0, 0.97), 0.6, 0.98, 0.15, 85),
                           style=WalkStyle(1.66, 0.15, 0.95, 20.0, 0.028)),
    }
    for i, name in enumerate(cfg["inspections"], start=1):
        p = presets[name]
        r = np.random.default_rng([seed, 4242, i])
        doors_i = dict(open_survey)
        for did in r.choice(sorted(d for d in doors if doors[d] == "closed" or d in open_survey),
                            size=min(6, len(doors)), replace=False):
            if not did.endswith(".front"):
                doors_i[did] = "closed" if doors_i[did] == "open" else "open"
        steps_i = inspection_steps(name, vessel, cfg["inspect_scale"])
        for st in steps_i:        # doors the route walks through must be open
            if st[0] == "cabin":
                doors_i[f"{st[1]}.{vessel.cabin(st[1], st[2], st[3])['number']}"] = "open"
        carts = [{"level": "L1", "x": float(r.uniform(3, Lc - 3)), "s": int(r.choice([-1, 1]))},
                 {"level": "L2", "x": float(r.uniform(3, Lc - 3)), "s": int(r.choice([-1, 1])), "kind": "laundry"}]
        runs.append(RunSpec(
            name, "inspect", i, EPOCH_MS + int(p["hours"] * 3600_000) + 86_400_000 * i, p["tod"],
            tuple(cfg["replay_size"]), p["day"], p["el"], float(r.uniform(-180, 180)), p["gain"], p["tint"],
            _lamps_off(vessel, r, p["p_off"], p["sections"]), p["sensor"], p["style"], doors_i, carts, steps_i))
    for run in runs:
        wps = plan(vessel, run.steps)
        run.poses = walk(vessel, wps, run.style, np.random.default_rng([seed, 31, run.index]),
                         t0_s=0.0)
    return runs

"""`proteus-edge sim`: generate the synthetic vessel's dataset, recordings and reports.

    main(preset, seed, out, size=None, workers=2) -> report dict

Frames are rendered by worker processes, each with its own vessel copy and a numpy Generator
seeded by (seed, run, frame), so the output does not depend on the number of workers. Workers
write the XHZ images; the main process writes labels.csv and the MCAP logs in frame order.
A complete output carries a DONE marker (preset, seed, sizes, generator version), written last;
re-running with the same arguments skips the work, a partial output is regenerated.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from proteus_edge import __version__
from proteus_edge.calib.equirect import six_views
from proteus_edge.core.allocator import keep_freed_memory
from proteus_edge.core.args import parse_size
from proteus_edge.core.errors import UserError
from proteus_edge.core.report import progress, write_json
from proteus_edge.core.scene import plans_from_map
from proteus_edge.core.ship import XHZ_DECKS, deck_exits
from proteus_edge.core.xhz import frame_filename
from proteus_edge.sim import camera, difficulty, floorplan, presets
from proteus_edge.sim.render import RenderScene, render_pano
from proteus_edge.sim.runs import make_runs
from proteus_edge.sim.vessel import Vessel, VesselParams
from proteus_edge.sim.writer import McapRunWriter, XHZRunWriter

OUTPUTS = ("vessel.json", "survey", "runs", "recordings", "floorplans", "report.json", "DONE")
XHZ_JPEG_QUALITY = 92
CROP_HFOV = 120.0


def generator_version() -> str:
    """Package version + a hash of the simulator's source: any code change invalidates caches."""
    h = hashlib.sha256()
    for p in sorted(Path(__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return f"{__version__}+sim.{h.hexdigest()[:12]}"


def parse_pano_size(text: str | None) -> tuple[int, int] | None:
    """--size WIDTHxHEIGHT of the survey panoramas (None: the preset's)."""
    if not text:
        return None
    w, h = parse_size(text)
    if w != 2 * h or w < 64 or w > 8192:
        raise UserError(f"--size {text}: an equirectangular panorama is twice as wide as high "
                        f"(64..8192 wide), e.g. 1024x512")
    return w, h


# ---------------------------------------------------------------------- worker side
_W: dict = {}


def _worker_init(seed: int, vessel_params: dict, runs: list[dict], crop_size: int,
                 xhz_size: tuple[int, int]) -> None:
    _W.clear()
    _W["vessel"] = Vessel(seed, VesselParams(**vessel_params))
    _W["runs"] = runs
    _W["seed"] = seed
    _W["crop"] = crop_size
    _W["xhz_size"] = tuple(xhz_size)
    _W["scenes"] = {}


def _pool_init(*args) -> None:
    # a worker process of its own allocates and frees a frame's temporaries again and again
    # (peak a few hundred MB): keep freed memory for reuse
    keep_freed_memory(top_pad=64 << 20)
    _worker_init(*args)


def _scene_for_run(ri: int):
    if ri not in _W["scenes"]:
        run = _W["runs"][ri]
        v = _W["vessel"]
        _W["scenes"][ri] = (RenderScene(v, v.geometry(run["doors"], run["carts"])),
                            run["lighting"])
    return _W["scenes"][ri]


def _render_task(task: tuple) -> tuple:
    """Render one frame: camera image -> MCAP JPEG bytes, XHZ pano + six crops on disk."""
    ri, frame, scene_id, x, y, z, heading, speed, yaw_rate, xhz_root = task
    run = _W["runs"][ri]
    t0, c0 = time.perf_counter(), time.process_time()
    scene, light = _scene_for_run(ri)
    w, h = run["size"]
    hdr = render_pano(scene, (x, y, z), heading, w, h, light)
    t_render = time.perf_counter() - t0
    rng = np.random.default_rng([_W["seed"], ri, frame])
    img = camera.expose(hdr, run["sensor"], rng, yaw_rate, speed)
    data = camera.jpeg(img, run["sensor"].jpeg_quality)           # the camera's stream
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    name = frame_filename(scene_id, frame)
    root = Path(xhz_root) / scene_id
    xw, xh = _W["xhz_size"]
    if (w, h) == (xw, xh):
        pano_bytes = data
    else:
        pano_bytes = camera.jpeg(cv2.resize(decoded, (xw, xh), interpolation=cv2.INTER_AREA),
                                 XHZ_JPEG_QUALITY)
    (root / "pano").mkdir(parents=True, exist_ok=True)
    (root / "pano" / name).write_bytes(pano_bytes)
    for yaw, view in six_views(decoded, CROP_HFOV, _W["crop"]).items():
        (root / f"yaw_{yaw}").mkdir(exist_ok=True)
        (root / f"yaw_{yaw}" / name).write_bytes(camera.jpeg(view, XHZ_JPEG_QUALITY))
    return ri, frame, data, t_render, time.perf_counter() - t0, time.process_time() - c0


# ---------------------------------------------------------------------- main side
def _done_marker(cfg: dict, seed: int) -> dict:
    return {"preset": cfg["name"], "seed": seed,
            "config": json.loads(json.dumps(cfg, sort_keys=True, default=list)),
            "generator_version": generator_version()}


def _clean(out: Path) -> None:
    for name in OUTPUTS:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def main(preset: str, seed: int, out: str | Path, size: tuple[int, int] | None = None,
         workers: int = 2, show_progress: bool = True, json_path: str | Path | None = None,
         overrides: dict | None = None) -> dict:
    """Generate (or find complete) the output of `preset`; `overrides` replaces preset keys
    (experiments; recorded in the DONE marker like everything else)."""
    cfg = presets.get(preset)
    cfg.update(overrides or {})
    if size is not None:
        cfg["survey_size"] = tuple(size)
    out = Path(out)
    marker = _done_marker(cfg, seed)
    done = out / "DONE"
    if done.is_file():
        try:
            same = json.loads(done.read_text()) == marker
        except (OSError, ValueError):
            same = False
        if same and (out / "report.json").is_file():
            report = json.loads((out / "report.json").read_text())
            report["cached"] = True
            write_json(json_path, report)
            return report
    _clean(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    load_start = _loadavg()

    vessel = Vessel(seed, VesselParams(**cfg["vessel"]))
    runs = make_runs(vessel, cfg, seed)
    stride = int(cfg["frame_stride"])
    xhz_size = tuple(cfg["survey_size"])
    t_plan = time.perf_counter() - t_start

    vessel_json = {
        "preset": cfg["name"], "seed": seed, "generator_version": marker["generator_version"],
        "sizes": {"survey_pano": list(cfg["survey_size"]), "replay_pano": list(cfg["replay_size"]),
                  "xhz_pano": list(xhz_size), "crop": [cfg["crop_size"], cfg["crop_size"]]},
        "crop_hfov_deg": CROP_HFOV, "crop_size": cfg["crop_size"], "frame_rate_hz": 5.0,
        "frame_stride": stride, "decks": XHZ_DECKS.to_dict(),
        "heading_convention": "heading_deg: the panorama's forward direction (centre column) in the "
                              "ship frame, degrees counter-clockwise from ship +X about +Z",
        "coordinates": "x, y metres in the ship frame with the deck Y offset applied; cam_z = camera "
                       "height above the walker's feet (deck floor or stair step); frames on the "
                       "stairs are filed under the deck being walked to",
        "open_deck": "open-deck segments are filed under the deck they are attached to: the L2 front "
                     "deck under scene 008, the L3 bridge-wing walkway under scene 018",
        "vessel": vessel.summary(),
        "runs": {r.name: r.conditions() for r in runs},
    }
    write_json(out / "vessel.json", vessel_json)

    # tasks in output order: run by run, frame by frame
    tasks, per_run = [], {}
    for ri, run in enumerate(runs):
        xhz_root = out / "survey" if run.kind == "survey" else out / "runs" / run.name
        sel = run.poses[::stride]
        per_run[run.name] = len(sel)
        for p in sel:
            tasks.append((ri, p.frame, p.scene, p.x, p.y, p.z_cam, p.heading_deg, p.speed,
                          p.yaw_rate_dps, str(xhz_root)))
    run_dicts = [{"size": tuple(r.size), "doors": r.doors, "carts": r.carts, "sensor": r.sensor,
                  "lighting": r.lighting(vessel)} for r in runs]
    pose_of = {(ri, p.frame): p for ri, r in enumerate(runs) for p in r.poses}

    writers_x = {r.name: XHZRunWriter(out / "survey" if r.kind == "survey" else out / "runs" / r.name)
                 for r in runs}
    scene = (XHZ_DECKS, vessel_plans(vessel, runs, stride))
    writers_m = {r.name: McapRunWriter(out / "recordings" / f"{r.name}.mcap", r.name, scene)
                 for r in runs}
    render_s = {r.name: 0.0 for r in runs}
    frame_s = {r.name: 0.0 for r in runs}
    cpu_s = {r.name: 0.0 for r in runs}

    def consume(results):
        for ri, frame, data, t_render, t_frame, c_frame in results:
            run = runs[ri]
            lab = label_fields(run, pose_of[(ri, frame)])
            writers_x[run.name].add(**lab)
            writers_m[run.name].add(lab["timestamp_ms"] * 1_000_000, data, lab["x"], lab["y"],
                                    lab["cam_z"], lab["heading_deg"], lab["deck"], lab["scene_id"],
                                    frame)
            render_s[run.name] += t_render
            frame_s[run.name] += t_frame
            cpu_s[run.name] += c_frame

    t_render0, c_main0 = time.perf_counter(), time.process_time()
    init_args = (seed, cfg["vessel"], run_dicts, cfg["crop_size"], xhz_size)
    bar = (lambda it: progress(it, total=len(tasks), description="sim: rendering")) if show_progress \
        else (lambda it: it)
    if workers <= 1:
        _worker_init(*init_args)
        consume(bar(_render_task(t) for t in tasks))
    else:
        # forkserver, not fork: a forked worker inherits every lock as it was but only the
        # forking thread, so a lock another thread held (torch's or ONNX Runtime's pools, as in
        # the test suite) stays held and the worker hangs for good (seen once in CI). The
        # workers start from a clean server process, which imports the caller's main module
        # again: a script that calls this needs the `if __name__ == "__main__":` guard.
        with mp.get_context("forkserver").Pool(workers, initializer=_pool_init,
                                               initargs=init_args) as pool:
            consume(bar(pool.imap(_render_task, tasks, chunksize=1)))
    for w in writers_x.values():
        w.close()
    for w in writers_m.values():
        w.close()
    t_render_total = time.perf_counter() - t_render0
    c_main = time.process_time() - c_main0
    if workers <= 1:                    # the frames were rendered in this process
        c_main = max(0.0, c_main - sum(cpu_s.values()))

    t0 = time.perf_counter()
    floorplan.draw_all(vessel, runs, out / "floorplans")
    t_floor = time.perf_counter() - t0
    t0 = time.perf_counter()
    diff = difficulty.report(out, [r.name for r in runs if r.kind == "inspect"])
    t_diff = time.perf_counter() - t0
    total = time.perf_counter() - t_start
    report = {
        "preset": cfg["name"], "seed": seed, "out": str(out), "cached": False,
        "generator_version": marker["generator_version"], "workers": workers,
        "frames": per_run, "frames_total": len(tasks),
        "survey_panoramas": per_run.get("survey", 0),
        "times_s": {"total": round(total, 2), "planning": round(t_plan, 2),
                    "rendering_wall": round(t_render_total, 2), "floorplans": round(t_floor, 2),
                    "difficulty": round(t_diff, 2),
                    # worker-side seconds per run: wall time (grows when the machine is shared)
                    # and CPU time of the worker process (what the work itself costs)
                    "render_wall_per_run": {k: round(v, 2) for k, v in render_s.items()},
                    "frame_wall_per_run": {k: round(v, 2) for k, v in frame_s.items()},
                    "frame_cpu_per_run": {k: round(v, 2) for k, v in cpu_s.items()},
                    "cpu_s_per_frame": {r.name: round(cpu_s[r.name] / max(1, per_run[r.name]), 3)
                                        for r in runs},
                    # the main process (labels, MCAP) while the workers render, and what the
                    # rendering would take on an idle machine: all of its CPU over the cores used
                    "main_cpu_rendering": round(c_main, 2),
                    "rendering_wall_if_idle_estimate": round(
                        (sum(cpu_s.values()) + c_main) / max(1, min(workers, os.cpu_count() or 1)), 1)},
        "panoramas_per_second": round(len(tasks) / max(t_render_total, 1e-9), 3),
        "machine": {"cpus": os.cpu_count(), "load_average_start": load_start,
                    "load_average_end": _loadavg()},
        "difficulty": diff,
    }
    write_json(out / "report.json", report)
    write_json(json_path, report)
    done.write_text(json.dumps(marker))
    return report


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def vessel_plans(vessel, runs, stride: int) -> list:
    """The recordings' map scene: the vessel's walls, the survey's rendered positions as the
    references and the survey's deck exits (as export computes them from the same labels)."""
    survey = next((r for r in runs if r.kind == "survey"), None)
    rows = [label_fields(survey, p) for p in survey.poses[::stride]] if survey else []
    xy = np.array([(r["x"], r["y"]) for r in rows], np.float64).reshape(-1, 2)
    deck = np.array([XHZ_DECKS.by_name(r["deck"]).index for r in rows], np.int64)
    exits = deck_exits(xy, np.array([r["deck"] for r in rows]),
                       np.array([r["timestamp_ms"] for r in rows], np.int64),
                       np.array([r["scene_id"] for r in rows])) if rows else {}
    walls = {d.name: floorplan.wall_segments(vessel, d.name) for d in XHZ_DECKS.decks}
    return plans_from_map(XHZ_DECKS, xy, deck, exits, walls)


def label_fields(run, p) -> dict:
    """The labels.csv row (and MCAP ground truth) of pose `p` of `run`: ship-frame x, y with the
    deck offset applied, capture time in ms, camera height above the walker's feet (the deck
    floor, or the stair step on the stairs)."""
    x, y = (float(v) for v in XHZ_DECKS.to_ship(p.deck, (p.x, p.y)))
    return {"scene_id": p.scene, "frame": p.frame, "x": x, "y": y,
            "timestamp_ms": run.start_ms + int(round(p.t_s * 1000)), "deck": p.deck,
            "heading_deg": p.heading_deg, "cam_z": p.z_cam - p.z_foot, "run": run.name}

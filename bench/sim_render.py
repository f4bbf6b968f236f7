"""Benchmark: synthetic-vessel panoramas per second at 2048x1024 and 1024x512, ray casting
alone (embreex first hit, via trimesh's RayMeshIntersector.intersects_first and via the
renderer's own embreex call) and full shading + camera model, measured side by side in one run
on one process.

With --estimate PRESET it instead estimates how long `proteus-edge sim --preset PRESET` takes
without generating it: an even sample of every run's frames goes through the workers' own
per-frame work (render, camera model, JPEGs, six crops) in this process; CPU seconds per frame
(process time, so a shared machine inflates it less than wall time) times the run's frame count,
over the 2 worker processes, is the rendering wall time on an idle machine.

    python bench/sim_render.py [--json PATH] [--repeats N]
    python bench/sim_render.py --estimate demo|xhz [--sample N] [--seed S] [--json PATH]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write results here")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--estimate", metavar="PRESET", help="estimate this preset's generation time")
    ap.add_argument("--sample", type=int, default=12, help="--estimate: frames timed per run")
    ap.add_argument("--seed", type=int, default=7, help="--estimate: vessel seed")
    args = ap.parse_args(argv)
    if args.estimate:
        return estimate(args.estimate, args.seed, args.sample, args.json)

    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from proteus_edge.core.report import write_json
    from proteus_edge.sim import camera, presets
    from proteus_edge.sim.render import RenderScene, render_pano, world_dirs
    from proteus_edge.sim.runs import make_runs
    from proteus_edge.sim.vessel import Vessel, VesselParams

    cfg = presets.get("demo")
    v = Vessel(7, VesselParams(**cfg["vessel"]))
    runs = make_runs(v, cfg, 7)
    survey = runs[0]
    scene = RenderScene(v, v.geometry(survey.doors, survey.carts))
    light = survey.lighting(v)
    g = scene.geometry
    tm = trimesh.Trimesh(g.vertices, g.faces, process=False)
    tri = RayMeshIntersector(tm)
    # poses spread over the survey: engine room, corridors, cabins, stairs, open deck
    poses = survey.poses[:: max(1, len(survey.poses) // 6)][:6]
    results = {"triangles": int(len(g.faces)), "poses": len(poses), "repeats": args.repeats,
               "sizes": {}}
    for w, h in ((2048, 1024), (1024, 512)):
        t_tri, t_cast, t_full = [], [], []
        for _ in range(args.repeats):
            for p in poses:
                d = world_dirs(w, h, p.heading_deg)
                o = np.broadcast_to(np.array([p.x, p.y, p.z_cam], np.float32), d.shape)
                t0 = time.perf_counter()
                tri.intersects_first(o, d)
                t_tri.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                scene.cast(o, d)
                t_cast.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                hdr = render_pano(scene, (p.x, p.y, p.z_cam), p.heading_deg, w, h, light)
                img = camera.expose(hdr, survey.sensor, np.random.default_rng(0), p.yaw_rate_dps, p.speed)
                camera.jpeg(img, survey.sensor.jpeg_quality)
                t_full.append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in
               (("trimesh_intersects_first", t_tri), ("embreex_cast", t_cast), ("full_render", t_full))}
        results["sizes"][f"{w}x{h}"] = {
            "seconds_per_pano": {k: round(x, 4) for k, x in med.items()},
            "panos_per_second": {k: round(1.0 / x, 3) for k, x in med.items()},
            "shading_share_of_full": round(1 - med["embreex_cast"] / med["full_render"], 3),
        }
    a, b = results["sizes"]["2048x1024"], results["sizes"]["1024x512"]
    results["ratio_2048_over_1024_full"] = round(
        a["seconds_per_pano"]["full_render"] / b["seconds_per_pano"]["full_render"], 2)
    for size, r in results["sizes"].items():
        pps = r["panos_per_second"]
        print(f"{size}: ray cast {pps['embreex_cast']:.2f}/s (trimesh intersects_first "
              f"{pps['trimesh_intersects_first']:.2f}/s), full shading + camera {pps['full_render']:.2f}/s "
              f"per process")
    print(f"full render 2048x1024 / 1024x512 time ratio: {results['ratio_2048_over_1024_full']}")
    write_json(args.json, results)
    return 0


def estimate(preset: str, seed: int, sample: int, json_path: str | None, workers: int = 2) -> int:
    import os
    import tempfile

    from proteus_edge.core.report import progress, write_json
    from proteus_edge.sim import generate, presets
    from proteus_edge.sim.runs import make_runs
    from proteus_edge.sim.vessel import Vessel, VesselParams

    cfg = presets.get(preset)
    v = Vessel(seed, VesselParams(**cfg["vessel"]))
    runs = make_runs(v, cfg, seed)
    run_dicts = [{"size": tuple(r.size), "doors": r.doors, "carts": r.carts, "sensor": r.sensor,
                  "lighting": r.lighting(v)} for r in runs]
    # set up as a render worker is (its allocator policy included)
    generate._pool_init(seed, cfg["vessel"], run_dicts, cfg["crop_size"], tuple(cfg["survey_size"]))
    load_start = [round(x, 2) for x in os.getloadavg()]
    per_run, cpu_total = {}, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for ri, run in enumerate(runs):
            poses = run.poses[::int(cfg["frame_stride"])]
            n = max(1, min(sample, len(poses)))
            picks = poses[len(poses) // (2 * n)::max(1, len(poses) // n)][:n]
            generate._scene_for_run(ri)          # built once per worker in a real run
            cpu = 0.0
            for p in progress(picks, total=len(picks), description=f"estimate: {run.name}"):
                c0 = time.process_time()
                generate._render_task((ri, p.frame, p.scene, p.x, p.y, p.z_cam, p.heading_deg,
                                       p.speed, p.yaw_rate_dps, os.path.join(tmp, run.name)))
                cpu += time.process_time() - c0
            per_frame = cpu / len(picks)
            per_run[run.name] = {"frames": len(poses), "size": list(run.size), "timed": len(picks),
                                 "cpu_s_per_frame": round(per_frame, 3),
                                 "cpu_s": round(per_frame * len(poses), 1)}
            cpu_total += per_frame * len(poses)
            print(f"{run.name}: {len(poses)} frames at {run.size[0]}x{run.size[1]}, "
                  f"{per_frame:.3f} CPU s/frame ({len(picks)} timed)")
    results = {"preset": preset, "seed": seed, "runs": per_run, "workers": workers,
               "frames_total": sum(r["frames"] for r in per_run.values()),
               "cpu_s_total": round(cpu_total, 1),
               "rendering_wall_if_idle_estimate_s": round(cpu_total / workers, 1),
               "load_average_start": load_start,
               "load_average_end": [round(x, 2) for x in os.getloadavg()]}
    print(f"{preset}: {results['frames_total']} frames, {cpu_total:.0f} CPU s -> about "
          f"{cpu_total / workers:.0f} s of rendering on an idle {workers}-core machine "
          f"(load average {results['load_average_end'][0]})")
    write_json(json_path, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Same seed -> identical labels and images, whatever the number of worker processes;
another seed -> another vessel and other routes."""
import numpy as np

from proteus_edge.sim import generate, presets
from proteus_edge.sim.runs import make_runs
from proteus_edge.sim.vessel import Vessel, VesselParams
from proteus_edge.sim.writer import XHZRunWriter

TINY_SEED = 3          # the seed of the session's tiny generation (conftest.py)


def _runs(seed):
    cfg = presets.get("tiny")
    v = Vessel(seed, VesselParams(**cfg["vessel"]))
    return cfg, v, make_runs(v, cfg, seed)


def test_labels_bytes_identical_for_same_seed(tiny_sim, tmp_path):
    out, report = tiny_sim
    assert report["seed"] == TINY_SEED
    cfg, _, runs = _runs(TINY_SEED)
    for run in runs:
        root = tmp_path / run.name
        w = XHZRunWriter(root)
        for p in run.poses[::cfg["frame_stride"]]:
            w.add(**generate.label_fields(run, p))
        w.close()
        ref = out / "survey" if run.kind == "survey" else out / "runs" / run.name
        scenes = sorted(p.name for p in root.iterdir())
        assert scenes == sorted(p.name for p in ref.iterdir())
        for s in scenes:
            assert (root / s / "labels.csv").read_bytes() == (ref / s / "labels.csv").read_bytes()
    _, _, other = _runs(TINY_SEED + 1)
    a = [(p.x, p.y, p.heading_deg) for p in runs[0].poses]
    b = [(p.x, p.y, p.heading_deg) for p in other[0].poses]
    assert a != b


def test_images_identical_in_process_and_across_workers(tiny_sim, tmp_path):
    out, _ = tiny_sim
    cfg, v, runs = _runs(TINY_SEED)
    stride = cfg["frame_stride"]

    def render(seed, dest, picks):
        run_dicts = [{"size": tuple(r.size), "doors": r.doors, "carts": r.carts, "sensor": r.sensor,
                      "lighting": r.lighting(v)} for r in runs]
        generate._worker_init(seed, cfg["vessel"], run_dicts, cfg["crop_size"], tuple(cfg["survey_size"]))
        for ri, p in picks:
            generate._render_task((ri, p.frame, p.scene, p.x, p.y, p.z_cam, p.heading_deg, p.speed,
                                   p.yaw_rate_dps, str(dest / runs[ri].name)))

    survey = runs[0].poses[::stride]
    inspect = runs[2].poses[::stride]
    picks = [(0, survey[0]), (0, survey[len(survey) // 2]), (2, inspect[len(inspect) // 2])]
    render(TINY_SEED, tmp_path / "same", picks)
    render(TINY_SEED + 1, tmp_path / "other", picks)
    differs = 0
    for ri, p in picks:
        name = f"{p.scene}_{p.frame:06d}.jpg"
        ref = (out / "survey" if ri == 0 else out / "runs" / runs[ri].name) / p.scene
        for folder in ("pano", "yaw_0", "yaw_180"):
            again = tmp_path / "same" / runs[ri].name / p.scene / folder / name
            assert again.read_bytes() == (ref / folder / name).read_bytes(), (name, folder)
        other = tmp_path / "other" / runs[ri].name / p.scene / "pano" / name
        differs += other.read_bytes() != (ref / "pano" / name).read_bytes()
    assert differs == len(picks)

"""Edge runtime latency, throughput and memory, replaying 2048x1024 panoramas.

    python bench/edge_latency.py [--bundle B] [--source S] [--threads 1] [--json PATH]
    python bench/edge_latency.py --compare CONFIG_A CONFIG_B [--bundle B] [--json PATH]
    python bench/edge_latency.py --isa avx2 ...     AVX-512 and VNNI hidden (bench/hide_avx512.py)

Two passes over the same recording, side by side in one run:
  1. real time (--speed 1, 5 Hz loop): end-to-end and per-stage latency, p50/p99. End to end is
     the frame's own work: JPEG decode + crop + stage 1 + retrieval + stage 2 + outputs (log).
     The time a decoded frame waits for the loop's next 5 Hz tick is `wait`, and
     `capture_to_output` = e2e + wait.
  2. as fast as possible (--speed max, every frame): throughput in frames/s.
A bundle that retrieves with several panorama views (manifest `retrieval`) is measured twice,
with its views and with `--single-view` (the boresight crop alone), and the report gives the
ratio of their end-to-end p50.
peak_rss_mb is the measuring process's peak RSS (it never imports torch). The lost thresholds
are switched off so stage 2 runs on every frame once the history is full (latency, not accuracy).

Without --bundle, `demo-out/bundle` is used when it exists; otherwise a stand-in is built once
under .cache/bench-edge/ (in a subprocess, which needs the [train] extra): the real stage-1
architecture (EfficientNet-Lite0 + GeM, 320x320, untrained weights, int8 QDQ via export/) and
stage-2 network, and a synthetic map of --map-size references. The report says which was used.
Without --source, a recording of synthetic 2048x1024 panoramas is made under .cache/bench-edge/.
Every report carries the CPU (model, speed flags, whether the exact int8 kernels are on by
default) and the commit.

--compare measures two runtime configurations in one pass, interleaved frame by frame (A B,
then B A, ...) on the same decoded frames, so both see the same machine at the same time: p50
and p99 of each, their ratio B/A, and a 90 % paired bootstrap interval on the p50 ratios. The
times there are the frame's own work without the log: decode (shared) + localize.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hide_avx512 import add_isa_option, rerun_hidden  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / ".cache" / "bench-edge"
DEMO_BUNDLE = REPO / "demo-out" / "bundle"


# ------------------------------------------------------------------ inputs (made once, cached)
def make_recording(path: Path, frames: int, period_ns: int = 100_000_000) -> Path:
    """Synthetic 2048x1024 equirect JPEGs (textured, ~0.5-1 MB like a real pano) in MCAP."""
    import cv2
    import numpy as np
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer
    from mcap_protobuf.schema import build_file_descriptor_set

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", "protobuf",
                                build_file_descriptor_set(CompressedImage).SerializeToString())
        ch = w.register_channel("/camera/pano", "protobuf", sid)
        rng = np.random.default_rng(0)
        base = cv2.resize(rng.integers(0, 255, (64, 128, 3), np.uint8), (2048, 1024))
        for i in range(frames):
            shift = (i * 24) % 2048
            img = np.roll(base, shift, axis=1)
            noise = rng.integers(0, 12, img.shape, np.uint8)   # sensor-like grain
            img = cv2.add(img, noise)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
            msg = CompressedImage(frame_id="camera", format="jpeg", data=buf.tobytes())
            t = 1_000_000_000 + i * period_ns
            msg.timestamp.FromNanoseconds(t)
            w.add_message(ch, t, msg.SerializeToString(), t)
        w.finish()
    os.replace(tmp, path)
    return path


def build_standin(out: Path, map_size: int) -> None:
    """Runs in a subprocess (imports torch): the real architectures, untrained, exported and
    quantized by export/, with a synthetic map."""
    import numpy as np
    import torch

    from proteus_edge.calib.equirect import CropSpec, crop
    from proteus_edge.core.ship import XHZ_DECKS, CoordNorm
    from proteus_edge.export import onnx_export as ox
    from proteus_edge.core.bundle import write_manifest
    from proteus_edge.export.quantize import quantize_model
    from proteus_edge.model.stage1 import Stage1Model
    from proteus_edge.model.stage2 import Stage2Model
    from proteus_edge.model.train_stage1 import STAGE1_DEFAULTS

    torch.manual_seed(0)
    work = Path(tempfile.mkdtemp(prefix="bench-edge-"))
    out.mkdir(parents=True, exist_ok=True)
    s1 = Stage1Model("efficientnet_lite0", "gem", pretrained=False, input_size=320,
                     spatial_grid=STAGE1_DEFAULTS["spatial_grid"]).eval()   # as trained
    fp32 = ox.export_stage1(s1, work / "s1.onnx", (320, 320))
    pre = ox.prepare_for_quantization(fp32, work / "s1.pre.onnx")
    rng = np.random.default_rng(0)
    import cv2
    calib = []
    for i in range(32):
        pano = cv2.resize(rng.integers(0, 255, (64, 128, 3), np.uint8), (2048, 1024))
        c = crop(pano, CropSpec(60.0 * (i % 6), 0.0, 120.0, 320, 320))
        calib.append(cv2.cvtColor(c, cv2.COLOR_BGR2RGB).transpose(2, 0, 1) / 255.0)
    quantize_model(pre, out / "stage1.onnx", np.asarray(calib, np.float32))
    s2 = Stage2Model(s1.feature_dim).eval()
    ox.export_stage2(s2, out / "stage2.onnx", s1.feature_dim)
    decks = rng.integers(0, 4, map_size)
    xy = np.stack([rng.uniform(0, 120, map_size),
                   rng.uniform(-10, 10, map_size) + np.array([-75, -25, 25, 75])[decks]], 1)
    desc = rng.standard_normal((map_size, s1.descriptor_dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    feats = rng.standard_normal((map_size, s1.feature_dim)).astype(np.float32)
    np.savez(out / "map.npz", descriptors=desc.astype(np.float16),
             features=feats.astype(np.float16), positions=xy.astype(np.float32),
             yaw=(np.arange(map_size) % 6 * 60).astype(np.int16), deck=decks.astype(np.int8),
             source_ids=np.array([f"synthetic_{i}" for i in range(map_size)]))
    (out / "calib.yaml").write_text("# stand-in bundle: no camera calibration\n")
    write_manifest(out, {
        "precision": "int8", "standin": "untrained weights, synthetic map (bench only)",
        "contract": {"stage1": {"inputs": {"image": ["N", 3, 320, 320]},
                                "outputs": {"descriptor": ["N", s1.descriptor_dim],
                                            "feature": ["N", s1.feature_dim]}},
                     "stage2": {"inputs": {"query_feature": [], "ref_features": [],
                                           "ref_positions": [], "azimuths": []},
                                "outputs": {"position": ["N", 2]}}},
        "crop": {"hfov_deg": 120.0, "width": 320, "height": 320},
        "coord_norm": CoordNorm.fit(xy).to_dict(), "decks": XHZ_DECKS.to_dict(),
        "calibration": {"panorama_mount_yaw_deg": 0.0}, "latency_budget_ms": 50})


# ------------------------------------------------------------------ measuring
def measure(bundle_path: Path, source: str, threads: int, log_dir: Path,
            single_view: bool = False) -> dict:
    from proteus_edge.core.bundle import load_bundle
    from proteus_edge.core.ort_session import runs_exact_int8
    from proteus_edge.edge.localizer import Localizer, LocalizerConfig
    from proteus_edge.edge.mcap_log import McapLog
    from proteus_edge.edge.runtime import Runtime
    from proteus_edge.edge.sources import min_pano_width_for_crop, open_source

    bundle = load_bundle(bundle_path, contract=True)
    need = min_pano_width_for_crop(bundle.crop.width, bundle.crop.hfov_deg)
    passes = {}
    for name, speed in (("real_time", 1.0), ("max", None)):
        # Lost thresholds off: synthetic panoramas match no map crop well, and stage 2 must run
        # on every frame with a full history so that its cost is measured.
        localizer = Localizer(bundle, threads=threads,
                              config=LocalizerConfig(min_similarity=-2.0, lost_confidence=-1.0,
                                                     ok_confidence=-1.0, single_view=single_view))
        src = open_source(source, speed=speed, min_pano_width=need)
        log = McapLog(log_dir / f"{name}.mcap")
        rt = Runtime(localizer, src, log, rate=5.0, speed=speed, bundle_id=bundle.id)
        rt.run()
        log.close()
        passes[name] = rt.report()
    rt_rep, max_rep = passes["real_time"], passes["max"]
    stages = {k: {"p50_ms": v["p50_ms"], "p99_ms": v["p99_ms"]}
              for k, v in rt_rep["stages"].items()}
    import resource
    return {
        "bundle": str(bundle_path), "bundle_precision": bundle.manifest.get("precision"),
        "standin_bundle": bundle.manifest.get("standin"),
        "map_size": len(localizer.source_ids), "crop": bundle.manifest["crop"],
        "threads": threads, "source": source,
        "views": [0] if single_view or len(localizer.view_offsets) == 1
        else list(localizer.view_offsets),
        "e2e_p50_ms": rt_rep["e2e_p50_ms"], "e2e_p99_ms": rt_rep["e2e_p99_ms"],
        "stages": stages, "frames_real_time": rt_rep["processed"],
        "capture_to_output_p99_ms": rt_rep["stages"]["capture_to_output"]["p99_ms"],
        "dropped_stale_real_time": rt_rep["dropped_stale"],
        "throughput_fps": max_rep["throughput_fps"], "frames_max": max_rep["processed"],
        "max_speed_stages": {k: {"p50_ms": v["p50_ms"], "p99_ms": v["p99_ms"]}
                             for k, v in max_rep["stages"].items()},
        "decode_scale": "reduced" if need < 1024 else "full",
        # what the sessions ran: the CPU's default (cpu.int8_exact_kernels) unless the bundle's
        # weights are 7-bit, whose fast kernel is exact anywhere (core/ort_session.py)
        "int8_exact_kernels": runs_exact_int8(localizer.exact_int8),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "torch_loaded": "torch" in sys.modules,
    }


# ------------------------------------------------------------------ two configurations
CONFIG_HELP = """\
CONFIG is `key=value,...` over the defaults (an empty string or `default`: all defaults):
  bundle=PATH              the bundle (default: --bundle, else demo-out/bundle or the stand-in)
  threads=N                ONNX Runtime intra-op threads (default: --threads)
  views=all|single         retrieve with the bundle's panorama views, or the boresight alone
  exact_int8=auto|on|off   ONNX Runtime's exact int8 kernels: auto asks for them on x86 CPUs
                           without VNNI unless the bundle's weights are 7-bit
                           (core/ort_session.py); on/off forces them
e.g.  --compare threads=1 threads=2
      --compare exact_int8=on exact_int8=off
      --compare bundle=demo-out/bundle bundle=fp32-bundle"""
CONFIG_CHOICES = {"views": ("all", "single"), "exact_int8": ("auto", "on", "off")}
WARMUP_FRAMES = 3        # left out of the figures: first sessions runs, history filling


def parse_config(text: str, defaults: dict) -> dict:
    """One CONFIG string over `defaults`; ValueError with the fix on a bad one."""
    cfg = dict(defaults)
    for item in (part.strip() for part in text.split(",")):
        if item in ("", "default"):
            continue
        key, sep, value = (p.strip() for p in item.partition("="))
        if not sep or key not in cfg:
            raise ValueError(f"config {text!r}: {item!r} is not one of "
                             f"{', '.join(k + '=...' for k in cfg)}")
        if key == "threads" and not (value.isdigit() and int(value) >= 1):
            raise ValueError(f"config {text!r}: threads must be a whole number, 1 or more")
        if value not in CONFIG_CHOICES.get(key, (value,)):
            raise ValueError(f"config {text!r}: {key} is one of {'|'.join(CONFIG_CHOICES[key])}")
        cfg[key] = int(value) if key == "threads" else value
    return cfg


def _localizer(cfg: dict):
    from proteus_edge.core.bundle import load_bundle
    from proteus_edge.edge.localizer import Localizer, LocalizerConfig

    bundle = load_bundle(Path(cfg["bundle"]), contract=True)
    exact = {"auto": None, "on": True, "off": False}[cfg["exact_int8"]]
    # lost thresholds off, as in measure(): stage 2 runs on every frame once the history is full
    return Localizer(bundle, threads=cfg["threads"], config=LocalizerConfig(
        min_similarity=-2.0, lost_confidence=-1.0, ok_confidence=-1.0,
        single_view=cfg["views"] == "single", exact_int8=exact))


def _pcts(values) -> dict:
    import numpy as np
    v = np.asarray(values, float)
    return {"p50_ms": float(np.percentile(v, 50)), "p99_ms": float(np.percentile(v, 99))}


def paired_ratio(a, b, q: float = 50.0, resamples: int = 2000, seed: int = 0) -> dict:
    """percentile_q(b) / percentile_q(a) over paired samples (the same frames), with a 90 %
    bootstrap interval that resamples the frames."""
    import numpy as np
    a, b = np.asarray(a, float), np.asarray(b, float)
    idx = np.random.default_rng(seed).integers(0, len(a), (resamples, len(a)))
    boot = np.percentile(b[idx], q, axis=1) / np.percentile(a[idx], q, axis=1)
    return {"ratio": float(np.percentile(b, q) / np.percentile(a, q)),
            "interval90": [float(np.percentile(boot, 5)), float(np.percentile(boot, 95))]}


def compare(cfg_a: dict, cfg_b: dict, source: str) -> dict:
    """The two configurations' localizers on the same frames, A and B alternating first."""
    import numpy as np
    from proteus_edge.edge.sources import min_pano_width_for_crop, open_source

    locs = [_localizer(cfg_a), _localizer(cfg_b)]
    need = max(min_pano_width_for_crop(l.bundle.crop.width, l.bundle.crop.hfov_deg)
               for l in locs)
    src = open_source(source, speed=None, min_pano_width=need)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    decode, times = [], [{"e2e": [], "localize": [], "stage1": [], "stage2_ran": 0}
                         for _ in locs]
    try:
        for i, frame in enumerate(src):
            for k in ((0, 1) if i % 2 == 0 else (1, 0)):
                t = time.perf_counter()
                est = locs[k].localize(frame)
                ms = (time.perf_counter() - t) * 1e3
                if i >= WARMUP_FRAMES:
                    times[k]["localize"].append(ms)
                    times[k]["e2e"].append(frame.decode_ms + ms)
                    times[k]["stage1"].append(est.latency_ms["stage1"])
                    times[k]["stage2_ran"] += est.stage2_ran
            if i >= WARMUP_FRAMES:
                decode.append(frame.decode_ms)
    finally:
        src.close()
    # the share of a core the process got: far below the threads asked for on a busy machine
    cpu_share = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    if len(decode) < 10:
        raise SystemExit(f"--compare: {source} has {len(decode) + WARMUP_FRAMES} frames; "
                         f"give it at least {10 + WARMUP_FRAMES}")
    sides = {}
    for name, cfg, loc, t in zip("ab", (cfg_a, cfg_b), locs, times):
        sides[name] = {"config": cfg, "bundle_precision": loc.bundle.manifest.get("precision"),
                       "views": 1 if cfg["views"] == "single" or loc.places is None
                       else len(loc.view_offsets),
                       **{k: _pcts(t[k]) for k in ("e2e", "localize", "stage1")},
                       "stage2_frames": t["stage2_ran"]}
    a, b = times
    ratio = {f"{k}_p50": paired_ratio(a[k], b[k]) for k in ("e2e", "localize", "stage1")}
    ratio |= {f"{k}_p99": float(np.percentile(b[k], 99) / np.percentile(a[k], 99))
              for k in ("e2e", "stage1")}
    return {"mode": "compare", "source": source, "frames": len(decode),
            "warmup_frames": WARMUP_FRAMES, "order": "interleaved per frame, A B then B A",
            "cpu_share": cpu_share, "decode": _pcts(decode), "a": sides["a"], "b": sides["b"],
            "b_over_a": ratio}


def compare_table(result: dict) -> str:
    rows = [f"{'':10} {'e2e p50':>9} {'e2e p99':>9} {'stage1 p50':>11} {'stage1 p99':>11}"]
    for name in "ab":
        side = result[name]
        rows.append(f"{name.upper() + ' ' + side['bundle_precision']:10} "
                    f"{side['e2e']['p50_ms']:9.1f} {side['e2e']['p99_ms']:9.1f} "
                    f"{side['stage1']['p50_ms']:11.1f} {side['stage1']['p99_ms']:11.1f}")
    r = result["b_over_a"]
    lo, hi = r["e2e_p50"]["interval90"]
    rows.append(f"{'B/A':10} {r['e2e_p50']['ratio']:9.3f} {r['e2e_p99']:9.3f} "
                f"{r['stage1_p50']['ratio']:11.3f} {r['stage1_p99']:11.3f}   "
                f"(e2e p50 ratio 90 % interval {lo:.3f}..{hi:.3f}; ms, "
                f"{result['frames']} frames, {result['cpu_share']:.2f} of a core)")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=CONFIG_HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--source", default=None)
    # 600 frames at 10 Hz: 60 s and ~300 frames in the 5 Hz pass, so its p99 is not one frame's
    ap.add_argument("--frames", type=int, default=600, help="frames of the synthetic recording")
    ap.add_argument("--map-size", type=int, default=6000, help="stand-in map references")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--compare", nargs=2, metavar=("CONFIG_A", "CONFIG_B"),
                    help="measure two configurations interleaved in one run (CONFIG below)")
    add_isa_option(ap)
    ap.add_argument("--build-standin", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    rerun_hidden(args.isa)
    if args.build_standin:
        build_standin(Path(args.build_standin), args.map_size)
        return 0
    os.environ.setdefault("PROTEUS_NO_PROGRESS", "1")
    bundle = Path(args.bundle) if args.bundle else DEMO_BUNDLE
    standin = args.bundle is None and not DEMO_BUNDLE.is_dir()
    if standin:
        bundle = CACHE / f"standin-{args.map_size}"
    configs = None
    if args.compare:          # a bad CONFIG is refused before anything is built
        defaults = {"bundle": str(bundle), "threads": args.threads, "views": "all",
                    "exact_int8": "auto"}
        try:
            configs = [parse_config(text, defaults) for text in args.compare]
        except ValueError as exc:
            ap.error(str(exc))
    if standin:
        if not (bundle / "manifest.json").is_file():
            print(f"no demo bundle: building a stand-in at {bundle} (once)", file=sys.stderr)
            subprocess.run([sys.executable, __file__, "--build-standin", str(bundle),
                            "--map-size", str(args.map_size)], check=True)
    source = args.source
    if source is None:
        rec = CACHE / f"panos-2048-{args.frames}.mcap"
        if not rec.is_file():
            make_recording(rec, args.frames)
        source = str(rec)
    from proteus_edge.core.report import cpu_info, git_commit, write_json
    machine = {"cpu": cpu_info(), **git_commit(REPO)}
    if configs:
        from proteus_edge.core.errors import UserError
        try:
            result = {**compare(*configs, source), "labels": list(args.compare), **machine}
        except UserError as exc:       # e.g. a bundle= that is not a bundle
            ap.error(str(exc))
        print(json.dumps(result, indent=2))
        print(compare_table(result), file=sys.stderr)
        write_json(args.json, result)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        result = measure(bundle, source, args.threads, Path(tmp))
        if len(result["views"]) > 1:
            single = measure(bundle, source, args.threads, Path(tmp), single_view=True)
            result["single_view"] = {k: single[k] for k in (
                "e2e_p50_ms", "e2e_p99_ms", "stages", "throughput_fps")}
            result["views_vs_single_view_e2e_p50"] = result["e2e_p50_ms"] / single["e2e_p50_ms"]
    result |= machine
    print(json.dumps(result, indent=2))
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())

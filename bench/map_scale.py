"""The map at scale: retrieval memory, time and recall of each search method on maps of 7k, 30k
and 108k crops, through the edge localizer itself.

    nice -n 10 python bench/map_scale.py --json map_scale.json [--sizes 7380,30000,108000]
        [--isa avx2]

The maps grow from a real bundle's map (default: the `make demo` bundle): its rows first, then
copies of them with noise of the size of the gap between neighbouring crops (another survey of
the same corridors: the hard case, near-ties everywhere), the rest random unit rows. Queries are
fresh noisy copies of the bundle's rows. Each method is written as a bundle (the bundle's models,
a map of that size: "exact" as bundles without an index are, the others with the map index and
the features file) and each configuration runs in its own process, so its peak RSS
(VmHWM, see peak_rss_mb) is that of the whole runtime: bundle verification, the Localizer with
its ONNX Runtime sessions, the bundle's selftest frames localized, then every query through
Localizer.retrieve and Localizer.stage2_position, and its view behind alone through
Localizer.view_top1 (the search the views' agreement makes) and the other decks' best place
through Localizer.deck_apart (the deck margin), as a frame that would otherwise be "ok" searches
them (their CPU time is reported apart); the peak RSS is read there, and again after each
query's first crop alone went through Localizer.retrieve (a perspective camera's frames on a
panorama map), and again after the feature rows of a long run (10,000 frames' references at
random, as stage 2 reads them: what a memory map would keep resident shows there). The index
build runs in a process of its own too. Times on a shared machine are noisy: compare the
methods' ratios within one run; the CPU time per query (thread time) is printed beside the
wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vessels import cpu_info, git_commit  # noqa: E402  (the benches' one machine report)
from hide_avx512 import add_isa_option, rerun_hidden  # noqa: E402

from proteus_edge.core.bundle import MAP_FEATURES_FILE, MAP_INDEX_FILE  # noqa: E402
from proteus_edge.core.report import write_json  # noqa: E402

DEMO_BUNDLE = Path(__file__).resolve().parents[1] / "demo-out" / "bundle"
SIZES = (7380, 30000, 108000)
LONG_RUN_FRAMES = 10_000    # 33 minutes at 5 Hz
# name -> (faiss factory, what the index holds: the crops, as export builds it, or the place
# descriptors, as bundles exported before did); None: exact search, the map as bundles without
# an index hold it
METHODS = {"exact": None, "pca-ivf": ("default", "crops"),
           "pca-ivf-places": ("default", "places"), "ivf-pq": ("IVF{nlist},PQ64", "crops"),
           "pca-ivf-flat": ("PCA64,IVF{nlist},Flat", "crops"),
           "pca-hnsw": ("PCA64,HNSW32,Flat", "crops")}
HISTORY_STEP_M = 0.2


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)


def noise_scale(desc: np.ndarray) -> float:
    """Per-value noise whose norm is the median gap of a crop to its nearest other crop."""
    u = _unit(desc[:2000].astype(np.float32))
    sims = u @ _unit(desc.astype(np.float32)).T
    sims[np.arange(len(u)), np.arange(len(u))] = -1
    gap = np.sqrt(np.maximum(2 - 2 * np.median(sims.max(1)), 1e-12))
    return float(gap / np.sqrt(desc.shape[1]))


def grow_map(src: dict, n: int, sigma: float, rng) -> dict:
    """`n` rows: the source map's, then noisy copies of it, then random unit rows."""
    m = len(src["descriptors"])
    copies, extra = max(1, n // m), n - max(1, n // m) * m
    desc0 = _unit(src["descriptors"].astype(np.float32))
    feat0 = src["features"].astype(np.float32)
    fscale = float(np.std(feat0)) * 0.05
    parts = {k: [] for k in ("descriptors", "features", "positions", "yaw", "deck",
                             "view_partners", "source_ids")}
    for c in range(copies):
        noise = 0 if c == 0 else rng.normal(0, sigma, desc0.shape).astype(np.float32)
        fnoise = 0 if c == 0 else rng.normal(0, fscale, feat0.shape).astype(np.float32)
        parts["descriptors"].append(_unit(desc0 + noise))
        parts["features"].append(feat0 + fnoise)
        parts["positions"].append(src["positions"] + (0 if c == 0 else
                                  rng.normal(0, 0.3, src["positions"].shape)))
        parts["yaw"].append(src["yaw"])
        parts["deck"].append(src["deck"])
        parts["view_partners"].append(src["view_partners"] + c * m)
        parts["source_ids"].append(np.char.add(src["source_ids"], f"#{c}"))
    if extra:
        v = src["view_partners"].shape[1]
        base = copies * m
        parts["descriptors"].append(_unit(rng.normal(0, 1, (extra, desc0.shape[1]))))
        parts["features"].append(rng.normal(0, float(np.std(feat0)), (extra, feat0.shape[1])))
        pick = rng.integers(0, m, extra)
        parts["positions"].append(src["positions"][pick])
        parts["yaw"].append(src["yaw"][pick])
        parts["deck"].append(src["deck"][pick])
        parts["view_partners"].append(base + (np.arange(extra)[:, None] + np.arange(v)) % extra)
        parts["source_ids"].append(np.array([f"random_{i}" for i in range(extra)]))
    out = {k: np.concatenate(p) for k, p in parts.items()}
    # the exported maps' storage: float16 descriptors and features, rows sorted by deck
    order = np.argsort(out["deck"], kind="stable")
    inv = np.empty_like(order)
    inv[order] = np.arange(len(order))
    out = {k: a[order] for k, a in out.items()}
    out["view_partners"] = inv[out["view_partners"]].astype(np.int32)
    out["descriptors"] = out["descriptors"].astype(np.float16)
    out["features"] = out["features"].astype(np.float16)
    out["positions"] = out["positions"].astype(np.float32)
    return out


def make_queries(src: dict, nq: int, sigma: float, rng) -> dict:
    """Fresh noisy copies of source rows: each view's descriptor, a feature and a history."""
    m = len(src["descriptors"])
    rows = rng.integers(0, m, nq)
    desc0 = _unit(src["descriptors"].astype(np.float32))
    views = desc0[src["view_partners"][rows]]                       # [Q, V, D]
    views = _unit(views + rng.normal(0, sigma, views.shape)).astype(np.float32)
    feat0 = src["features"].astype(np.float32)
    feats = feat0[rows] + rng.normal(0, float(np.std(feat0)) * 0.05, (nq, feat0.shape[1]))
    step = np.array([HISTORY_STEP_M, 0.0])
    hist_pos = np.stack([src["positions"][rows] - step, src["positions"][rows] - 2 * step], 1)
    return {"views": views, "features": feats.astype(np.float32),
            "azimuth": src["yaw"][rows].astype(np.float32), "history_pos": hist_pos,
            "history_features": feat0[rows][:, None, :].repeat(2, 1).astype(np.float32)}


# ------------------------------------------------------------------ bundles per method
def write_bundle(root: Path, demo: Path, grown: dict, features_npy: Path, method: str,
                 index_entry: dict | None) -> Path:
    from proteus_edge.core.bundle import write_manifest

    out = root / method
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    for name in ("stage1.onnx", "stage2.onnx", "calib.yaml"):
        shutil.copyfile(demo / name, out / name)
    shutil.copytree(demo / "selftest", out / "selftest")
    arrays = {k: v for k, v in grown.items() if k != "features"}
    manifest = json.loads((demo / "manifest.json").read_text())
    fields = {k: v for k, v in manifest.items() if k not in ("files", "format_version")}
    fields["map"] = {**{k: v for k, v in manifest.get("map", {}).items()
                        if k not in ("features_file", "index")}, "n": len(grown["deck"])}
    if index_entry is None:
        arrays["features"] = grown["features"]
    else:
        os.link(features_npy, out / MAP_FEATURES_FILE)
        shutil.move(str(index_entry.pop("path")), out / index_entry["file"])
        fields["map"].update(features_file=MAP_FEATURES_FILE, index=index_entry)
    with open(out / "map.npz", "wb") as fh:
        np.savez(fh, **arrays)
    write_manifest(out, fields)
    return out


def peak_rss_mb() -> float:
    """This process's peak resident memory: VmHWM, the high-water mark of its own address
    space. (ru_maxrss would not do for a child: Linux carries the forking parent's peak across
    fork and exec into it, and the parent here holds the map being built.)"""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_child(args: list[str]) -> dict:
    """One configuration in a fresh interpreter; its JSON answer (with its own ru_maxrss)."""
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{args[0]} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def child_build(map_npz: str, factory: str, over: str, out: str) -> dict:
    from proteus_edge.core.map_search import (build_index, build_map_index, index_layout,
                                              write_index)
    from proteus_edge.core.views import place_descriptors

    t0 = time.perf_counter()
    data = np.load(map_npz)
    rows = data["descriptors"] if over == "crops" else \
        place_descriptors(data["descriptors"], data["view_partners"])
    layout = index_layout(*rows.shape)
    if factory != "default":
        nlist = int(layout["factory"].split("IVF")[1].split(",")[0])
        layout["factory"] = factory.format(nlist=nlist)
    if "HNSW" in layout["factory"]:
        layout.pop("nprobe")
    # product quantization trains on 5k rows at most (its k-means per sub-vector is slow)
    max_train = 5000 if "PQ" in layout["factory"] else None
    if over == "crops":     # as export builds it
        index, layout = build_map_index(rows, layout, max_train=max_train)
    else:                   # as bundles exported before held it (place rows are unit)
        index, layout = build_index(rows, layout, max_train=max_train), {**layout, "over": over}
    write_index(index, out)
    return {"layout": layout, "build_s": time.perf_counter() - t0,
            "peak_rss_mb": peak_rss_mb(), "bytes": Path(out).stat().st_size}


def child_run(bundle_dir: str, queries: str, out: str) -> dict:
    from proteus_edge.core.bundle import load_bundle
    from proteus_edge.edge.localizer import Localizer
    from proteus_edge.edge.sources import Frame
    from proteus_edge.core.xhz import read_image

    t0 = time.perf_counter()
    bundle = load_bundle(Path(bundle_dir), trust=None, contract=True)
    t1 = time.perf_counter()
    loc = Localizer(bundle, threads=1)
    t2 = time.perf_counter()
    rss_loaded = peak_rss_mb()
    frames = [Frame(t_ns=int(f["t_ms"]) * 1_000_000, image=read_image(bundle.file(f["image"])),
                    kind=f["kind"]) for f in bundle.manifest["selftest"]]
    statuses = [loc.localize(f).status for f in frames * 2]
    with np.load(queries) as z:
        q = {k: z[k] for k in z.files}
    n = len(q["views"])
    wall, cpu = np.empty(n), np.empty(n)
    top1 = np.empty(n, np.int64)
    topk = np.full((n, loc.config.top_k), -1, np.int64)
    pos = np.empty((n, 2), np.float32)
    # each further view alone, as the views' agreement searches it (Localizer.view_top1)
    behind = np.empty((n, q["views"].shape[1] - 1), np.int64)
    # the searches behind "ok" (the other decks' best place, the view behind alone), as a frame
    # that would otherwise be "ok" makes them
    apart, ok_cpu = np.empty(n, bool), np.empty(n)
    for i in range(n):
        w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        top, sims, search = loc.retrieve(q["views"][i])
        cpu[i], wall[i] = (time.thread_time_ns() - c0) / 1e6, (time.perf_counter_ns() - w0) / 1e6
        top1[i] = top[0]
        topk[i, :len(top)] = top
        c0 = time.thread_time_ns()
        apart[i] = loc.deck_apart(search, int(top[0]), float(sims[0]))
        behind[i] = [loc.view_top1(j, q["views"][i, j]) for j in range(1, q["views"].shape[1])]
        ok_cpu[i] = (time.thread_time_ns() - c0) / 1e6
        history = [(q["history_features"][i, j], q["history_pos"][i, j], float(q["azimuth"][i]))
                   for j in range(2)]
        pos[i] = loc.stage2_position(int(top[0]), q["features"][i], float(q["azimuth"][i]),
                                     history)
    peak_views = peak_rss_mb()
    # then the same queries' first crop alone, as a perspective camera's frames search the map
    one_crop = np.array([loc.retrieve(q["views"][i, :1])[0][0] for i in range(n)], np.int64)
    peak_one_crop = peak_rss_mb()
    # a long run: the reference's feature row of LONG_RUN_FRAMES more frames, anywhere on the
    # map, copied out as stage 2's input is
    row = np.empty(loc.features.shape[1], np.float32)
    for r in np.random.default_rng(1).integers(0, len(loc.positions), LONG_RUN_FRAMES):
        row[:] = loc.features[r]
    np.savez(out, top1=top1, topk=topk, positions=pos, wall=wall, cpu=cpu, behind=behind,
             one_crop=one_crop, apart=apart, ok_cpu=ok_cpu)
    return {"verify_s": t1 - t0, "load_s": t2 - t1, "rss_loaded_mb": rss_loaded,
            "peak_rss_mb": peak_views, "peak_rss_one_crop_mb": peak_one_crop,
            "peak_rss_long_run_mb": peak_rss_mb(),
            "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "selftest_statuses": statuses}


# ------------------------------------------------------------------ the run
def measure(args, partial=lambda doc: None) -> dict:
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    demo = Path(args.bundle)
    data = np.load(demo / "map.npz")
    src = {k: np.asarray(data[k]) for k in data.files}
    if "features" not in src:       # an indexed bundle keeps them beside the map
        src["features"] = np.load(demo / MAP_FEATURES_FILE)
    rng = np.random.default_rng(args.seed)
    sigma = noise_scale(src["descriptors"])
    queries = make_queries(src, args.queries, sigma, rng)
    views = json.loads((demo / "manifest.json").read_text())["retrieval"]["view_offsets_deg"]
    head = _head(args, demo, sigma)
    qpath = work / "queries.npz"
    np.savez(qpath, **queries)
    rows = []
    for n in args.sizes:
        where = work / f"map{n}"
        where.mkdir(exist_ok=True)
        grown = grow_map(src, n, sigma, np.random.default_rng(args.seed + n))
        features_npy = where / "features.npy"
        np.save(features_npy, grown["features"])
        probe = where / "places.npz"
        np.savez(probe, descriptors=grown["descriptors"], view_partners=grown["view_partners"])
        results = {}
        for method in args.methods:
            entry, build = None, None
            if METHODS[method] is not None:
                ipath = where / f"{method}.faiss"
                build = run_child(["--child-build", str(probe), *METHODS[method], str(ipath)])
                entry = {"file": MAP_INDEX_FILE, **build["layout"], "path": ipath,
                         "view_offsets_deg": views}
            bdir = write_bundle(where / "bundles", demo, grown, features_npy, method, entry)
            out = where / f"{method}.result.npz"
            got = run_child(["--child-run", str(bdir), str(qpath), str(out)])
            res = np.load(out)
            results[method] = {"run": got, "build": build, **{k: res[k] for k in res.files}}
            shutil.rmtree(bdir)
            print(f"  {time.strftime('%H:%M:%S')} {n} {method}: peak RSS "
                  f"{got['peak_rss_mb']:.0f} MB", file=sys.stderr, flush=True)
        exact = results.get("exact")
        for method, r in results.items():
            row = {"crops": n, "method": method,
                   "peak_rss_mb": r["run"]["peak_rss_mb"],
                   "peak_rss_one_crop_mb": r["run"]["peak_rss_one_crop_mb"],
                   "peak_rss_long_run_mb": r["run"]["peak_rss_long_run_mb"],
                   "rss_after_load_mb": r["run"]["rss_loaded_mb"],
                   "verify_s": r["run"]["verify_s"], "load_s": r["run"]["load_s"],
                   "retrieval_ms": {"p50": float(np.percentile(r["wall"], 50)),
                                    "p99": float(np.percentile(r["wall"], 99))},
                   "retrieval_cpu_ms": {"p50": float(np.percentile(r["cpu"], 50)),
                                        "p99": float(np.percentile(r["cpu"], 99))},
                   "ok_checks_cpu_ms": {"p50": float(np.percentile(r["ok_cpu"], 50)),
                                        "p99": float(np.percentile(r["ok_cpu"], 99))},
                   "selftest_statuses": r["run"]["selftest_statuses"],
                   "index": r["build"]}
            if exact is not None:
                same = r["top1"] == exact["top1"]
                row["recall_at_1_vs_exact"] = float(same.mean())
                row["top_k_same_vs_exact"] = float((r["topk"] == exact["topk"]).all(1).mean())
                if r["behind"].size:
                    row["view_behind_recall_at_1_vs_exact"] = float(
                        (r["behind"] == exact["behind"]).all(1).mean())
                row["one_crop_recall_at_1_vs_exact"] = float(
                    (r["one_crop"] == exact["one_crop"]).mean())
                row["deck_apart_same_vs_exact"] = float((r["apart"] == exact["apart"]).mean())
                diff = np.abs(r["positions"][same] - exact["positions"][same])
                row["stage2_same_ref_max_diff"] = float(diff.max()) if len(diff) else None
                row["retrieval_p50_vs_exact"] = (row["retrieval_cpu_ms"]["p50"]
                                                 / float(np.percentile(exact["cpu"], 50)))
            rows.append(row)
        shutil.rmtree(where)
        partial(head | {"rows": rows})
    return head | {"rows": rows}


def _head(args, demo, sigma) -> dict:
    return {"command": " ".join(["python", "bench/map_scale.py", *sys.argv[1:]]),
            "cpu": cpu_info(), **git_commit(), "bundle": str(demo), "queries": args.queries,
            "noise_sigma": sigma}


def print_table(doc: dict) -> None:
    cpu = doc["cpu"]
    print(f"CPU {cpu['model']} ({cpu['cores']} cores, avx2 {cpu['avx2']}, avx512_vnni "
          f"{cpu['avx512_vnni']}); commit {doc['commit']}{' (dirty)' if doc['dirty'] else ''}")
    print("| crops | method | peak RSS MB (then one-crop queries, then a long run) | "
          "retrieval p50 / p99 ms (wall) | CPU p50 / p99 ms | ok checks CPU p50 / p99 ms | "
          "recall@1 vs exact | top-5 same | "
          "view behind alone, recall@1 | one crop, recall@1 | deck told apart, same | "
          "stage-2 diff, same ref | verify + load s | index build s / MB RSS |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in doc["rows"]:
        b = r["index"]
        print(f"| {r['crops']} | {r['method']} | {r['peak_rss_mb']:.0f} "
              f"({r['peak_rss_one_crop_mb']:.0f}, {r['peak_rss_long_run_mb']:.0f}) | "
              f"{r['retrieval_ms']['p50']:.3f} / {r['retrieval_ms']['p99']:.3f} | "
              f"{r['retrieval_cpu_ms']['p50']:.3f} / {r['retrieval_cpu_ms']['p99']:.3f} | "
              f"{r['ok_checks_cpu_ms']['p50']:.3f} / {r['ok_checks_cpu_ms']['p99']:.3f} | "
              f"{r.get('recall_at_1_vs_exact', float('nan')):.3f} | "
              f"{r.get('top_k_same_vs_exact', float('nan')):.3f} | "
              f"{r.get('view_behind_recall_at_1_vs_exact', float('nan')):.3f} | "
              f"{r.get('one_crop_recall_at_1_vs_exact', float('nan')):.3f} | "
              f"{r.get('deck_apart_same_vs_exact', float('nan')):.3f} | "
              f"{r.get('stage2_same_ref_max_diff')} | "
              f"{r['verify_s']:.2f} + {r['load_s']:.2f} | "
              f"{'–' if b is None else '%.1f / %.0f' % (b['build_s'], b['peak_rss_mb'])} |")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--child-build":
        print(json.dumps(child_build(*argv[1:])))
        return 0
    if argv and argv[0] == "--child-run":
        print(json.dumps(child_run(*argv[1:])))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=str(DEMO_BUNDLE), help="the bundle whose map grows")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)),
                    type=lambda s: [int(v) for v in s.split(",")])
    ap.add_argument("--methods", default=",".join(METHODS),
                    type=lambda s: [v for v in s.split(",") if v])
    ap.add_argument("--queries", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="/tmp/proteus-map-scale")
    ap.add_argument("--json", nargs="?", const="-", default=None,
                    help="write the figures as JSON to this file ('-' or no value: stdout)")
    add_isa_option(ap)
    args = ap.parse_args(argv)
    rerun_hidden(args.isa)
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown:
        ap.error(f"unknown method(s) {unknown}; choose from {list(METHODS)}")
    # each finished size is written at once, so a long run's figures survive an interruption
    doc = measure(args, partial=lambda d: write_json(Path(args.json), d)
                  if args.json not in (None, "-") else None)
    print_table(doc)
    if args.json == "-":
        print(json.dumps(doc, indent=1))
    elif args.json:
        write_json(Path(args.json), doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())

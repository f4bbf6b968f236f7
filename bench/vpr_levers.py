"""Stage-1 descriptor levers that need no new training run, side by side: each variant on the
real sets (bench/real_vpr.py's protocols, scored by core/vpr.py) and on the demo vessel
(`eval --protocol xhz`'s stage-1 R@1, both views, test split, scored by model/evaluate.py).

    python bench/vpr_levers.py [--json PATH]
    python bench/vpr_levers.py --int8 P --work DIR [--vessel-r1]   (one variant as int8)

Both models share the frozen part (stem and blocks; `trainable_blocks` 0), so the frozen pass
runs once per image: the vessel's comes from the training cache (--model-cache), the real
images' through the same frozen ONNX; each variant is a head on those activations. Variants:
- `tra`: the fine-tuned stage 1's descriptor (what ships); `pre GeM`: the ImageNet head's
  1280-d GeM vector;
- `+W<d>`: PCA-whitening to d dimensions, fitted without labels on the vessel's train-split
  crops (every yaw) -- never on the real images;
- `cat`: the fine-tuned descriptor and a second (whitened) vector, each unit length, the
  second weighted by `w`, concatenated and normalised;
- `GeM p=...`: other pooling exponents, and several concatenated (multi-p);
- `R-GeM`: GeM over the whole map plus its 2x2 and 3x3 regions (unit vectors summed,
  R-MAC style), a multi-scale pooling on one backbone pass.
`--int8 P` exports the ImageNet-head GeM-p variant as a stage-1 graph (the fine-tuned feature
kept) and quantizes it as export does. Nothing is fitted on the real images: they are only
described and scored."""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---- heads on the frozen activations ---------------------------------------------------------

def last_map(split, acts):
    """The backbone's last map [N, 1280, h, w] of `split`'s model from frozen activations."""
    import torch
    with torch.no_grad():
        return split.maps(torch.as_tensor(acts))[1]


def gem(x, p: float, eps: float = 1e-6) -> np.ndarray:
    """GeM over the spatial dims of [N, C, h, w]; p = inf is max pooling. Unit rows."""
    import torch
    x = torch.clamp(torch.as_tensor(x), min=eps)
    v = x.flatten(2).amax(2) if np.isinf(p) else x.pow(p).mean(dim=(2, 3)).pow(1.0 / p)
    return unit(v.numpy())


def regional_gem(x, p: float = 3.0, levels=(1, 2, 3)) -> np.ndarray:
    """Sum of the unit GeM vectors of the whole map and of its LxL cells (R-MAC style)."""
    import torch
    x = torch.as_tensor(x)
    h, w = x.shape[-2:]
    total = np.zeros((x.shape[0], x.shape[1]), np.float32)
    for lv in levels:
        for i in range(lv):
            for j in range(lv):
                cell = x[:, :, (i * h) // lv:((i + 1) * h + lv - 1) // lv,
                         (j * w) // lv:((j + 1) * w + lv - 1) // lv]
                total += gem(cell, p)
    return unit(total)


def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float32)
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)


class Whitening:
    """PCA-whitening fitted on unit vectors (no labels): centre, the top `dim` components,
    each divided by the square root of its eigenvalue (plus `shrink` times the mean eigenvalue
    kept, so small components are not blown up), then unit length."""

    def __init__(self, x: np.ndarray, dim: int, shrink: float = 0.0):
        x = unit(x).astype(np.float64)
        self.mean = x.mean(0)
        _, s, vh = np.linalg.svd(x - self.mean, full_matrices=False)
        eig = s ** 2 / max(len(x) - 1, 1)
        dim = min(dim, len(eig))
        reg = shrink * eig[:dim].mean()
        self.p = (vh[:dim] / np.sqrt(eig[:dim] + reg + 1e-12)[:, None]).T
        self.dim, self.shrink = dim, shrink

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return unit((unit(x).astype(np.float64) - self.mean) @ self.p)


def concat(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    return unit(np.concatenate([unit(a), w * unit(b)], axis=1))


# ---- the two sets of activations -------------------------------------------------------------

def real_acts(runner, folder: Path, traversals, cache: Path | None) -> dict:
    """Frozen activations (float16) of every image of each traversal, resized as core/vpr.py
    does; kept in `cache` (outside the repository) so a rerun skips the frozen pass."""
    import torch

    from proteus_edge.core.vpr import list_images, load_batch
    out = {}
    for t in traversals:
        path = cache / f"{folder.name}-{t}.npy" if cache else None
        if path is not None and path.is_file():
            out[t] = np.load(path)
            continue
        paths = list_images(folder / t, t)
        chunks = [runner(torch.from_numpy(load_batch(paths[s:s + 16], (runner.size,) * 2)))
                  .half().numpy() for s in range(0, len(paths), 16)]
        out[t] = np.concatenate(chunks)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, out[t])
    return out


P_VALUES = (1.0, 2.0, 3.0, 4.0, 6.0, 8.0, np.inf)


def pooled(tra, pre, acts, batch: int = 256) -> dict:
    """Every vector the variants combine, from frozen activations in batches (the 1280-d
    maps of thousands of crops would not fit in memory at once)."""
    import torch

    from proteus_edge.model.encode import descriptors_features
    p_tra = float(tra.model.aggregator.p.detach())
    parts: dict[str, list] = {}
    for s in range(0, len(acts), batch):
        a = torch.as_tensor(acts[s:s + batch])
        tm, pm = last_map(tra, a), last_map(pre, a)
        got = {"tra": descriptors_features(tra, a)[0], "tra_gem": gem(tm, p_tra),
               "pre_r12": regional_gem(pm, levels=(1, 2)),
               "pre_r123": regional_gem(pm, levels=(1, 2, 3))}
        got |= {f"pre_p{p:g}": gem(pm, p) for p in P_VALUES}
        got |= {f"tra_p{p:g}": gem(tm, p) for p in (6.0, np.inf)}
        for k, v in got.items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def variants(fit: dict) -> dict:
    """name -> function(pooled vectors) -> descriptors; the whitenings are fitted here on
    `fit`, the pooled vectors of the vessel's train crops."""
    W = {(src, d, s): Whitening(fit[src], d, s) for src in ("pre_p3", "tra_gem")
         for d in (512, 256) for s in (0.0, 1.0)}
    v = {"tra (ships)": lambda f: f["tra"],
         "pre GeM 1280": lambda f: f["pre_p3"],
         "tra GeM 1280 (no projection)": lambda f: f["tra_gem"]}
    for (src, d, s), w in W.items():
        tag = f"{src.split('_')[0]} GeM +W{d}" + (" shrink 1" if s else "")
        v[tag] = lambda f, w=w, src=src: w(f[src])
    for wt in (0.5, 0.75, 1.0, 1.5):
        v[f"cat tra + {wt:g} x pre GeM 1280"] = lambda f, wt=wt: concat(f["tra"], f["pre_p3"], wt)
        for d in (256, 512):
            w = W[("pre_p3", d, 1.0)]
            v[f"cat tra + {wt:g} x pre GeM W{d} shrink 1"] = \
                lambda f, wt=wt, w=w: concat(f["tra"], w(f["pre_p3"]), wt)
    for p in P_VALUES:
        if p != 3.0:
            v[f"pre GeM p={p:g}"] = lambda f, p=p: f[f"pre_p{p:g}"]
    for p in (6.0, np.inf):
        v[f"tra GeM p={p:g} (no projection)"] = lambda f, p=p: f[f"tra_p{p:g}"]
        for d in (512, 256):
            for s in (0.5, 1.0, 2.0):
                w = Whitening(fit[f"pre_p{p:g}"], d, s)
                v[f"pre GeM p={p:g} +W{d} shrink {s:g}"] = lambda f, w=w, p=p: w(f[f"pre_p{p:g}"])
        for wt in (0.5, 1.0):
            v[f"cat tra + {wt:g} x pre GeM p={p:g}"] = \
                lambda f, wt=wt, p=p: concat(f["tra"], f[f"pre_p{p:g}"], wt)
    v["pre GeM p=6 + max (concat)"] = lambda f: unit(np.concatenate(
        [f["pre_p6"], f["pre_pinf"]], 1))
    v["pre multi-p GeM (1, 3, max)"] = lambda f: unit(np.concatenate(
        [f["pre_p1"], f["pre_p3"], f["pre_pinf"]], 1))
    v["pre R-GeM (1x1+2x2)"] = lambda f: f["pre_r12"]
    v["pre R-GeM (1x1+2x2+3x3)"] = lambda f: f["pre_r123"]
    v["cat tra + 1 x pre R-GeM (1x1+2x2)"] = lambda f: concat(f["tra"], f["pre_r12"], 1.0)
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--pre", type=Path, default=Path(".cache/models-pre-demo-7"))
    ap.add_argument("--vessel", type=Path, default=Path(".cache/vessel-demo-7"))
    ap.add_argument("--model-cache", type=Path, default=Path(".cache/model"))
    ap.add_argument("--acts-cache", type=Path, default=None,
                    help="keep the real images' frozen activations here (outside the repository)")
    ap.add_argument("--only", nargs="*",
                    help="run the variants whose names hold one of these strings (default: all)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import torch

    from proteus_edge.core.vpr import Benchmark, Describer
    from proteus_edge.model.data import crop_table, load_survey
    from proteus_edge.model.encode import SplitStage1, cached_activations, descriptors_features
    from proteus_edge.model.evaluate import Stage2Runner, score, survey_queries
    from proteus_edge.model.frozen_onnx import FrozenRunner, frozen_digest
    from proteus_edge.model.stage1 import load_stage1, read_stage1_config
    from proteus_edge.model.stage2 import read_stage2_config, view_offsets

    torch.set_num_threads(2)
    real_vpr = _load("bench_real_vpr", REPO / "bench" / "real_vpr.py")
    vessels = _load("bench_vessels", REPO / "bench" / "vessels.py")
    cpu, commit = vessels.cpu_info(), vessels.git_commit()
    print(f"CPU {cpu['model']} ({cpu['cores']} cores); commit {commit['commit']}"
          f"{' (with uncommitted changes)' if commit['dirty'] else ''}", flush=True)
    splits = {}
    for name, folder in (("tra", args.models), ("pre", args.pre)):
        cfg = read_stage1_config(folder)
        splits[name] = SplitStage1(load_stage1(folder), cfg.get("trainable_blocks", 0))
    tra, pre = splits["tra"], splits["pre"]
    if frozen_digest(tra) != frozen_digest(pre):
        raise SystemExit("vpr_levers: the two models' frozen parts differ; this bench needs "
                         "one shared frozen pass")
    size = tra.model.spec.input_size

    t0 = time.time()
    ds = load_survey(args.vessel)
    table = crop_table(ds)
    acts_v = cached_activations(tra, ds, table, size, args.model_cache,
                                description="vessel: frozen pass")
    feats_v = descriptors_features(tra, acts_v)[1]
    pool_v = pooled(tra, pre, acts_v)
    train = table.split == "train"
    print(f"vessel: {len(table)} crops ({int(train.sum())} train) in {time.time() - t0:.0f} s",
          flush=True)
    runner = Stage2Runner(args.models)
    views = view_offsets(read_stage2_config(args.models))

    frozen = FrozenRunner(tra, size, args.model_cache)
    sets = real_vpr.real_sets(args.data_root)
    real = []
    for name, folder, meta in sets:
        tol = int(meta.get("tolerance_frames", 0))
        trav = sorted({t for p in meta["protocols"] for t in (p["db"], p["query"])})
        t0 = time.time()
        acts = real_acts(frozen, folder, trav, args.acts_cache)
        pools = {t: pooled(tra, pre, a) for t, a in acts.items()}
        print(f"{name}: frozen pass of {sum(len(a) for a in acts.values())} images in "
              f"{time.time() - t0:.0f} s", flush=True)
        benches = {p["name"]: (p, Benchmark.read(folder / p["db"], folder / p["query"],
                                                 tolerance=tol)) for p in meta["protocols"]}
        real.append((name, pools, benches))

    rows = []
    for vname, fn in variants({k: v[train] for k, v in pool_v.items()}).items():
        if args.only and not any(o in vname for o in args.only):
            continue
        desc_v = fn(pool_v)
        Q = survey_queries(table, desc_v, feats_v, "test", views)
        summary, _ = score("xhz", table, feats_v, runner, Q)
        row = {"variant": vname, "dim": int(desc_v.shape[1]),
               "vessel_r1": summary["mean_over_decks"]["r1"],
               "vessel_r5": summary["mean_over_decks"]["r5"], "real": {}}
        describer = Describer(vname, "variant", (size, size), lambda x: None, output=vname)
        for name, pools, benches in real:
            d = {t: fn(f) for t, f in pools.items()}
            row["real"][name] = {
                pn: {k: b.score(describer, d[p["db"]], d[p["query"]])[k]
                     for k in ("r1", "r5", "r10")} for pn, (p, b) in benches.items()}
        print(f"  {vname} [{row['dim']}]: vessel R@1 {row['vessel_r1']:.1f} %; " + "; ".join(
            f"{pn} {r['r1']:.1f}" for s in row["real"].values() for pn, r in s.items()),
            flush=True)
        rows.append(row)
    print()
    print(table_markdown(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "cpu": cpu, **commit, "date": time.strftime(
            "%Y-%m-%d %H:%M UTC", time.gmtime()), "views": list(views)}, indent=2) + "\n")
    return 0


def table_markdown(rows: list[dict]) -> str:
    names = [(s, pn) for s, ps in rows[0]["real"].items() for pn in ps] if rows else []
    lines = ["| variant | D | vessel R@1 | " + " | ".join(pn.replace("->", " → ")
                                                       for _, pn in names) + " |",
             "|---|---|---|" + "---|" * len(names)]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['dim']} | {r['vessel_r1']:.1f} | " + " | ".join(
            f"{r['real'][s][pn]['r1']:.1f}" for s, pn in names) + " |")
    return "\n".join(lines)




# ---- one variant as a stage-1 graph, at the bundle's int8 --------------------------------

def pretrained_head_module(tra_model, pre_model, p: float, whitening: "Whitening | None"):
    """Stage 1 whose descriptor is the ImageNet head's GeM-p vector (optionally whitened) and
    whose feature is the fine-tuned model's: the graph an export of this lever would ship
    (one extra 1x1 conv on the last block's map)."""
    import torch
    from torch import nn

    from proteus_edge.model.aggregation import l2n

    class PretrainedHead(nn.Module):
        def __init__(self):
            super().__init__()
            self.tra = tra_model
            self.head = nn.Sequential(pre_model.backbone.net.conv_head, pre_model.backbone.net.bn2)
            self.p = float(p)
            w = whitening
            mean, proj = (w.mean, w.p) if w else (np.zeros(1), np.zeros((1, 1)))
            self.register_buffer("w_mean", torch.tensor(mean, dtype=torch.float32))
            self.register_buffer("w_proj", torch.tensor(proj, dtype=torch.float32))
            self.whiten = w is not None

        def forward(self, image):
            x = (image - self.tra.mean) / self.tra.std
            pre, out = self.tra.backbone.maps(x)
            _, feature = self.tra.heads(out, pre)
            m = torch.clamp(self.head(pre), min=1e-6).flatten(2)
            g = m.amax(2) if np.isinf(self.p) else m.pow(self.p).mean(2).pow(1.0 / self.p)
            d = l2n(g)
            if self.whiten:
                d = l2n((d - self.w_mean) @ self.w_proj)
            return d, feature

    return PretrainedHead().eval()


def int8_main(argv=None) -> int:
    """`--int8 P [--whiten D --shrink S] [--float-head] [--method M]`: the pretrained-head
    variant exported and quantized as export/main.py quantizes stage 1 (256 train crops, its
    settings), scored on the real sets (int8 and fp32 ONNX) and, with --vessel-r1, on the demo
    vessel (int8)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--int8", type=float, required=True, help="GeM exponent (inf: max)")
    ap.add_argument("--whiten", type=int, default=0)
    ap.add_argument("--shrink", type=float, default=1.0)
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"))
    ap.add_argument("--pre", type=Path, default=Path(".cache/models-pre-demo-7"))
    ap.add_argument("--vessel", type=Path, default=Path(".cache/vessel-demo-7"))
    ap.add_argument("--model-cache", type=Path, default=Path(".cache/model"))
    ap.add_argument("--work", type=Path, required=True, help="folder for the ONNX files")
    ap.add_argument("--vessel-r1", action="store_true")
    ap.add_argument("--float-head", action="store_true",
                    help="keep the pretrained head's 1x1 conv in float (the rest int8)")
    ap.add_argument("--method", default=None, help="calibration method (default: export's)")
    ap.add_argument("--calib-dim", type=float, default=0.0, metavar="SHARE",
                    help="this share of the calibration crops darkened as a robot's camera sees "
                         "a space with its lights dimmed or off (brightness x 0.1-0.5, sensor "
                         "noise); 0: the survey crops as they are, as export calibrates")
    ap.add_argument("--float-first-convs", type=int, default=0, metavar="N",
                    help="keep the first N convolutions in float (export: 0)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import torch

    from proteus_edge.core.vpr import Benchmark, describe_images, list_images, onnx_describer
    from proteus_edge.export import onnx_export as ox
    from proteus_edge.export.onnx_models import OnnxStage1, rgb01_batch
    from proteus_edge.export.quantize import QuantSettings, quantize_model
    from proteus_edge.model.data import crop_table, load_survey, load_view
    from proteus_edge.model.encode import SplitStage1, cached_activations
    from proteus_edge.model.evaluate import Stage2Runner, score, survey_queries
    from proteus_edge.model.stage1 import load_stage1
    from proteus_edge.model.stage2 import read_stage2_config, view_offsets

    torch.set_num_threads(2)
    real_vpr = _load("bench_real_vpr", REPO / "bench" / "real_vpr.py")
    tra, pre = load_stage1(args.models), load_stage1(args.pre)
    size = tra.spec.input_size
    ds = load_survey(args.vessel)
    table = crop_table(ds)
    train_rows = np.flatnonzero(table.split == "train")
    w = None
    if args.whiten:
        split = SplitStage1(pre, 0)
        acts = cached_activations(SplitStage1(tra, 0), ds, table, size, args.model_cache)
        fit = np.concatenate([gem(last_map(split, acts[s:s + 256]), args.int8)
                              for s in range(0, len(acts), 256)])[table.split == "train"]
        w = Whitening(fit, args.whiten, args.shrink)
    module = pretrained_head_module(tra, pre, args.int8, w)
    args.work.mkdir(parents=True, exist_ok=True)
    fp32 = ox.export_stage1(module, args.work / "stage1.fp32.onnx", (size, size))
    rows = np.sort(np.random.default_rng(0).choice(train_rows, min(256, len(train_rows)),
                                                   replace=False))
    calib = rgb01_batch([load_view(ds, table.views[r], size) for r in rows])
    if args.calib_dim > 0:
        rng = np.random.default_rng(1)
        dim = rng.random(len(calib)) < args.calib_dim
        gain = rng.uniform(0.1, 0.5, (int(dim.sum()), 1, 1, 1)).astype(np.float32)
        noise = rng.normal(0.0, 0.02, calib[dim].shape).astype(np.float32)
        calib[dim] = np.clip(calib[dim] * gain + noise, 0.0, 1.0)
    prepared = ox.prepare_for_quantization(fp32, args.work / "stage1.prep.onnx")
    settings = QuantSettings(exclude=("/head/",) if args.float_head else (),
                             method=args.method or QuantSettings.method,
                             float_first_convs=args.float_first_convs)
    int8 = quantize_model(prepared, args.work / "stage1.int8.onnx", calib, settings,
                          description="int8 calibration, 256 train crops")
    out = {"p": args.int8, "whiten": args.whiten, "shrink": args.shrink,
           "float_head": args.float_head, "method": settings.method,
           "calib_dim": args.calib_dim, "float_first_convs": args.float_first_convs,
           "rows": {}}
    for label, path in (("int8", int8), ("fp32 onnx", fp32)):
        model = onnx_describer(path, threads=2)
        res = {}
        for name, folder, meta in real_vpr.real_sets(args.data_root):
            trav = sorted({t for p in meta["protocols"] for t in (p["db"], p["query"])})
            d = {t: describe_images(model, list_images(folder / t, t)) for t in trav}
            for p in meta["protocols"]:
                b = Benchmark.read(folder / p["db"], folder / p["query"],
                                   tolerance=int(meta.get("tolerance_frames", 0)))
                res[p["name"]] = b.score(model, d[p["db"]], d[p["query"]])["r1"]
        out["rows"][label] = {"real": res}
        print(f"{label}: " + "; ".join(f"{k} {v:.1f}" for k, v in res.items()), flush=True)
    if args.vessel_r1:
        desc, feats = OnnxStage1(int8, 2).encode_views(ds, table.views, size,
                                                         description="vessel crops, int8")
        runner = Stage2Runner(args.models)
        views = view_offsets(read_stage2_config(args.models))
        summary, _ = score("xhz", table, feats, runner,
                           survey_queries(table, desc, feats, "test", views))
        out["rows"]["int8"]["vessel_r1"] = summary["mean_over_decks"]["r1"]
        print(f"int8 vessel R@1 {summary['mean_over_decks']['r1']:.1f} %", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(int8_main() if "--int8" in sys.argv else main())

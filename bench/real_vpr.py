"""Stage 1 on real photographs: `proteus-edge eval --protocol vpr` on every real set under the
shared data folder, for the untrained backbone (`pre`), the demo's fine-tuned stage 1 (`tra`,
fp32) and the int8 bundle that ships, side by side.

    python bench/real_vpr.py [--data-root ../shared/data] [--json PATH]

A set is a folder with a gt.json that lists its protocols ({"name", "db", "query"}: folders of
the set) and `tolerance_frames` (frame-aligned traversals, as Gardens Point Walking). Each
traversal is described once per model. Rows:
- pre: `proteus-edge train --stage 1 --mode pre` on the demo vessel (ImageNet EfficientNet-Lite0,
  GeM, the 512-d projection as its PCA initialisation on the synthetic crops sets it), written
  to --pre when that folder does not exist yet (the frozen pass comes from --model-cache);
- pre GeM: the same backbone's 1280-d GeM vector, no projection (--no-gem leaves it out);
- tra fp32: the demo's models folder; int8 bundle: the demo's bundle.
A row whose model is missing, and the whole bench where no real set is present, is skipped with
a message saying so. Nothing is trained or fitted on the real images."""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from proteus_edge.core.report import cpu_info, git_commit, write_json

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data"


def real_sets(root: Path) -> list[tuple[str, Path, dict]]:
    """(name, folder, gt.json) of every set under `root` that has protocols."""
    if not root.is_dir():
        return []
    sets = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        gt = d / "gt.json"
        if gt.is_file():
            meta = json.loads(gt.read_text())
            if meta.get("protocols"):
                sets.append((d.name, d, meta))
    return sets


def build_pre(pre: Path, vessel: Path, model_cache: Path) -> None:
    """The untrained stage 1 as `proteus-edge train --mode pre` makes it (stage 1 only)."""
    print(f"real_vpr: making `pre` in {pre} (train --stage 1 --mode pre on {vessel})", flush=True)
    cmd = [sys.executable, "-m", "proteus_edge", "train", "--stage", "1", "--mode", "pre",
           "--data", str(vessel), "--out", str(pre), "--cache", str(model_cache)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def describers(args) -> tuple[list, list[str]]:
    """(label, Describer) of each row whose model is present, and the skip messages."""
    from proteus_edge.core.vpr import bundle_describer

    rows, skipped = [], []
    if not (args.pre / "stage1.json").is_file():
        if (args.vessel / "survey").is_dir():
            build_pre(args.pre, args.vessel, args.model_cache)
        else:
            skipped.append(f"pre: no {args.pre}, and no vessel {args.vessel} to make it from "
                           f"(make demo)")
    if (args.pre / "stage1.json").is_file():
        from proteus_edge.model.vpr import models_describer
        rows.append(("pre (512-d projection)", models_describer(args.pre)))
        if args.gem:
            rows.append(("pre, GeM 1280-d (no projection)",
                         models_describer(args.pre, output="gem")))
    if (args.models / "stage1.json").is_file():
        from proteus_edge.model.vpr import models_describer
        rows.append(("tra fp32 (demo models)", models_describer(args.models)))
    else:
        skipped.append(f"tra fp32: no models folder {args.models} (make demo)")
    if (args.bundle / "manifest.json").is_file():
        rows.append(("int8 bundle" if _precision(args.bundle) == "int8" else "bundle",
                     bundle_describer(args.bundle)))
    else:
        skipped.append(f"bundle: no {args.bundle} (make demo)")
    return rows, skipped


def _precision(bundle: Path) -> str | None:
    return json.loads((bundle / "manifest.json").read_text()).get("precision")


def run_set(name: str, folder: Path, meta: dict, rows: list) -> dict:
    from proteus_edge.core.vpr import Benchmark, describe_images, list_images

    tol = int(meta.get("tolerance_frames", 0))
    benches = {p["name"]: Benchmark.read(folder / p["db"], folder / p["query"], tolerance=tol)
               for p in meta["protocols"]}
    out = {"set": name, "tolerance_frames": tol,
           "protocols": [{"name": p["name"], "db": p["db"], "query": p["query"],
                          "n_db": len(benches[p["name"]].db),
                          "n_queries": len(benches[p["name"]].queries)}
                         for p in meta["protocols"]], "rows": []}
    traversals = sorted({t for p in meta["protocols"] for t in (p["db"], p["query"])})
    for label, model in rows:
        t0 = time.time()
        desc = {t: describe_images(model, list_images(folder / t, t),
                                   label=f"{name}/{t}: {label}") for t in traversals}
        row = {"model": label, "path": model.name, "kind": model.kind, "output": model.output,
               "describe_s": round(time.time() - t0, 1), "protocols": {}}
        for p in meta["protocols"]:
            r = benches[p["name"]].score(model, desc[p["db"]], desc[p["query"]])
            row["protocols"][p["name"]] = {k: r[k] for k in ("r1", "r5", "r10")}
            row["descriptor_dim"], row["resize"] = r["descriptor_dim"], r["resize"]
        print(f"  {label}: " + ", ".join(f"{k} R@1 {v['r1']:.1f} %"
                                        for k, v in row["protocols"].items()), flush=True)
        out["rows"].append(row)
    return out


def table_markdown(result: dict) -> str:
    names = [p["name"] for p in result["protocols"]]
    lines = [f"| model | D | " + " | ".join(n.replace("->", " → ") for n in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for row in result["rows"]:
        lines.append(f"| {row['model']} | {row['descriptor_dim']} | " + " | ".join(
            f"{row['protocols'][n]['r1']:.1f} / {row['protocols'][n]['r5']:.1f} / "
            f"{row['protocols'][n]['r10']:.1f}" for n in names) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", type=Path, default=DEFAULT_DATA,
                    help="folder of real sets (default: ../shared/data beside the repository)")
    ap.add_argument("--models", type=Path, default=Path(".cache/models-demo-7"),
                    help="the fine-tuned (tra) models folder (default: the one make demo trains)")
    ap.add_argument("--bundle", type=Path, default=Path("demo-out/bundle"))
    ap.add_argument("--vessel", type=Path, default=Path(".cache/vessel-demo-7"),
                    help="the synthetic vessel `pre` is made on (its projection's PCA)")
    ap.add_argument("--pre", type=Path, default=Path(".cache/models-pre-demo-7"))
    ap.add_argument("--model-cache", type=Path, default=Path(".cache/model"))
    ap.add_argument("--no-gem", dest="gem", action="store_false",
                    help="leave out the 1280-d GeM row")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    sets = real_sets(args.data_root)
    if not sets:
        print(f"real_vpr: skipped: no real set (a folder with gt.json protocols) under "
              f"{args.data_root}")
        return 0
    cpu, commit = cpu_info(), git_commit()
    print(f"CPU {cpu['model']} ({cpu['cores']} cores); commit {commit['commit'] or 'unknown'}"
          f"{' (with uncommitted changes)' if commit['dirty'] else ''}", flush=True)
    rows, skipped = describers(args)
    for s in skipped:
        print(f"real_vpr: skipped {s}")
    results = []
    for name, folder, meta in sets:
        print(f"{name}: {', '.join(p['name'] for p in meta['protocols'])}", flush=True)
        results.append(run_set(name, folder, meta, rows))
    for r in results:
        print(f"\n{r['set']}: R@1 / R@5 / R@10 %, positives within ±{r['tolerance_frames']} "
              f"frames; {r['rows'][0]['resize'] if r['rows'] else ''}\n")
        print(table_markdown(r))
    summary = {"sets": results, "skipped": skipped, "cpu": cpu, **commit,
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    write_json(args.json, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())

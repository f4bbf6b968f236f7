"""`proteus-edge eval --protocol vpr`: stage 1 as a place recogniser on two folders of images
(a database and queries), torch-free, so a bundle or a stage-1 ONNX is scored on the edge's
own dependencies (a models folder goes through model/vpr.py, which feeds the same code here).

- Images: every .jpg/.jpeg/.png/.bmp/.tif/.tiff/.webp file directly in the folder, in name order
  with digit runs compared as numbers (img2 before img10); other files are ignored.
- Resize policy: the whole image is resized to the model's input size (aspect ratio not kept,
  OpenCV INTER_AREA), RGB 0..1, as stage 1's contract takes it; the `descriptor` output is the
  descriptor, searched by cosine similarity over the whole database (core/retrieval.py).
- Ground truth, one of:
  - frame-aligned folders (`--tolerance N`): as many queries as database images, query i is
    the place of database image i, and database images i-N..i+N are its positives;
  - a ground-truth file (`--gt FILE`, CSV): one row per query, `query,positives`, the query's
    file name in the queries folder and its positive database file names separated by `;`,
    e.g. `night_007.jpg,day_006.jpg;day_007.jpg`. An optional first row `query,positives`, blank
    rows and rows starting with `#` are skipped. Only the queries listed are scored.
- Result: R@1/5/10 (%, a query is a hit when one of its first K retrieved database images is a
  positive), the query and database counts, the resize policy.
"""
from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import progress
from proteus_edge.core.retrieval import retrieve
from proteus_edge.core.xhz import read_image

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
KS = (1, 5, 10)
GT_HEADER = ["query", "positives"]


def resize_policy(size: tuple[int, int]) -> str:
    h, w = size
    return (f"whole image resized to the model's input {w}x{h} (aspect ratio not kept, "
            f"OpenCV INTER_AREA), RGB 0..1")


def _name_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def list_images(folder, role: str) -> list[Path]:
    """The images directly in `folder`, in name order (digit runs as numbers)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"--{role} {folder} is not a folder")
    images = [p for p in folder.iterdir()
              if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()]
    if not images:
        raise UserError(f"--{role} {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return sorted(images, key=_name_key)


def aligned_positives(n_queries: int, n_db: int, tolerance: int, where: str) -> list[np.ndarray]:
    """Frame-aligned folders: query i's positives are database images i-tolerance..i+tolerance."""
    if tolerance < 0:
        raise UserError(f"--tolerance {tolerance}: give 0 or more frames")
    if n_queries != n_db:
        raise UserError(f"{where}: {n_queries} queries but {n_db} database images; frame-aligned "
                        f"folders (--tolerance) need as many of each, or give --gt FILE")
    return [np.arange(max(0, i - tolerance), min(n_db, i + tolerance + 1)) for i in range(n_queries)]


def read_ground_truth(path, queries: list[Path], db: list[Path]
                      ) -> tuple[list[Path], list[np.ndarray]]:
    """The ground-truth file (module docstring): the queries it lists, in its order, and each
    one's positive database rows."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"--gt {path} cannot be read ({getattr(exc, 'strerror', None) or exc})"
                        ) from None
    q_by_name = {p.name: p for p in queries}
    db_row = {p.name: i for i, p in enumerate(db)}
    chosen, positives, seen = [], [], set()
    for n, row in enumerate(csv.reader(text.splitlines()), 1):
        cells = [c.strip() for c in row]
        if not cells or not any(cells) or cells[0].startswith("#") or \
                (n == 1 and [c.lower() for c in cells] == GT_HEADER):
            continue
        where = f"--gt {path} line {n}"
        if len(cells) != 2:
            raise UserError(f"{where}: {len(cells)} fields; each row is query,positive[;positive…]")
        name, names = cells[0], [s.strip() for s in cells[1].split(";") if s.strip()]
        if name not in q_by_name:
            raise UserError(f"{where}: query {name!r} is not an image in the queries folder")
        if name in seen:
            raise UserError(f"{where}: query {name!r} is listed twice")
        if not names:
            raise UserError(f"{where}: query {name!r} has no positive database image")
        missing = [s for s in names if s not in db_row]
        if missing:
            raise UserError(f"{where}: positive {missing[0]!r} is not an image in the database "
                            f"folder")
        seen.add(name)
        chosen.append(q_by_name[name])
        positives.append(np.array(sorted({db_row[s] for s in names})))
    if not chosen:
        raise UserError(f"--gt {path} lists no query (rows: query,positive[;positive…])")
    return chosen, positives


def load_batch(paths: list[Path], size: tuple[int, int]) -> np.ndarray:
    """Images -> float32 [N, 3, H, W], RGB 0..1, each resized as resize_policy says."""
    import cv2

    h, w = size
    out = np.empty((len(paths), 3, h, w), np.float32)
    for n, p in enumerate(paths):
        img = cv2.resize(read_image(p), (w, h), interpolation=cv2.INTER_AREA)
        out[n] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).transpose(2, 0, 1) * np.float32(1 / 255)
    return out


@dataclass
class Describer:
    """A stage 1 as the benchmark sees it: a name, its input size (H, W) and a function from an
    image batch (load_batch) to descriptors [N, D]."""
    name: str
    kind: str                   # "bundle" | "onnx" | "models" (or a bench's own variant)
    size: tuple[int, int]
    describe: Callable[[np.ndarray], np.ndarray]
    output: str = "descriptor"
    batch: int = 16             # images per call (a graph with a fixed batch size: that size)


def describe_images(model: Describer, paths: list[Path], label: str = "") -> np.ndarray:
    chunks = [paths[s:s + model.batch] for s in range(0, len(paths), model.batch)]
    out = [np.asarray(model.describe(load_batch(c, model.size)), np.float32)
           for c in progress(chunks, description=label or f"vpr: describing {len(paths)} images")]
    desc = np.concatenate(out)
    if desc.ndim != 2 or len(desc) != len(paths):
        raise UserError(f"{model.name}: {model.output} has shape {list(desc.shape)} for "
                        f"{len(paths)} images, not [N, D]")
    if not np.isfinite(desc).all():
        raise UserError(f"{model.name}: {model.output} is not finite for some images")
    return desc


def recalls(q_desc: np.ndarray, db_desc: np.ndarray, positives: list[np.ndarray],
            ks=KS) -> dict[str, float]:
    """R@K (%) for each K: queries whose first K retrieved database rows hold a positive."""
    top, _ = retrieve(q_desc, db_desc, k=max(ks))
    hit = np.array([np.isin(row, pos) for row, pos in zip(top, positives)]).reshape(len(top), -1)
    return {f"r{k}": float(100.0 * hit[:, :k].any(axis=1).mean()) for k in ks}


def onnx_describer(path, size: tuple[int, int] | None = None, threads: int | None = None,
                   name: str | None = None, kind: str = "onnx") -> Describer:
    """A stage-1 ONNX (the contract's `image` input, `descriptor` and `feature` outputs) on ONNX
    Runtime; the input size is the graph's, or `size` where the graph leaves it open."""
    import onnxruntime as ort

    from proteus_edge.core.bundle import STAGE1_INPUT, check_model_io
    from proteus_edge.core.ort_session import session_options

    path = Path(path)
    try:
        sess = ort.InferenceSession(str(path), session_options(threads or os.cpu_count() or 1),
                                    providers=["CPUExecutionProvider"])
    except Exception as exc:    # onnxruntime raises its own classes for unreadable graphs
        raise UserError(f"{path} cannot be loaded by ONNX Runtime ({str(exc).splitlines()[0]})"
                        ) from None
    check_model_io(sess, 1, path)
    shape = sess.get_inputs()[0].shape
    hw = tuple(shape[2:]) if len(shape) == 4 else ()
    if len(hw) == 2 and all(isinstance(v, int) for v in hw):
        if size is not None and tuple(size) != hw:
            raise UserError(f"{path}: input {list(hw)} differs from the bundle's crop {list(size)}")
        size = hw
    if size is None:
        raise UserError(f"{path}: input shape {shape} has no fixed height and width; export "
                        f"stage 1 with its input size")
    fixed = shape[0] if shape and isinstance(shape[0], int) and shape[0] > 0 else None

    def describe(x: np.ndarray) -> np.ndarray:
        n = len(x)
        if fixed and n < fixed:     # a graph with a fixed batch size: pad the last batch
            x = np.concatenate([x, np.repeat(x[-1:], fixed - n, axis=0)])
        return sess.run(["descriptor"], {STAGE1_INPUT: x})[0][:n]

    return Describer(name or str(path), kind, (int(size[0]), int(size[1])), describe,
                     batch=fixed or 16)


def bundle_describer(path, threads: int | None = None) -> Describer:
    """A bundle's stage1.onnx, its files checked against the manifest (the signature is not:
    scoring trusts nothing to run on a robot)."""
    from proteus_edge.core.bundle import load_bundle

    b = load_bundle(path)
    crop = b.manifest["crop"]
    return onnx_describer(b.file("stage1.onnx"), (int(crop["height"]), int(crop["width"])),
                          threads, name=str(path), kind="bundle")


def model_kind(path) -> str:
    """'onnx' (a file), 'bundle' (a folder with manifest.json) or 'models' (stage1.json)."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".onnx":
        return "onnx"
    if (p / "manifest.json").is_file():
        return "bundle"
    if (p / "stage1.json").is_file():
        return "models"
    raise UserError(f"--models {p}: not a stage-1 ONNX file, a bundle (manifest.json) or a "
                    f"models folder (stage1.json)")


def torch_free_describer(path, threads: int | None = None) -> Describer | None:
    """A bundle's or an ONNX file's describer; None for a models folder (model/vpr.py)."""
    kind = model_kind(path)
    if kind == "onnx":
        return onnx_describer(path, threads=threads)
    if kind == "bundle":
        return bundle_describer(path, threads)
    return None


@dataclass
class Benchmark:
    """The two folders and the ground truth, read and checked once for any number of models."""
    db: list[Path]
    queries: list[Path]
    positives: list[np.ndarray]
    ground_truth: str
    db_dir: str
    queries_dir: str

    @classmethod
    def read(cls, db_dir, queries_dir, tolerance: int | None = None, gt=None) -> "Benchmark":
        if (tolerance is None) == (gt is None):
            raise UserError("--protocol vpr needs the ground truth: --tolerance N (frame-aligned "
                            "folders) or --gt FILE")
        db = list_images(db_dir, "db")
        queries = list_images(queries_dir, "queries")
        if gt is None:
            pos = aligned_positives(len(queries), len(db), int(tolerance),
                                    f"--queries {queries_dir}, --db {db_dir}")
            truth = f"frame-aligned folders, positives within ±{int(tolerance)} frames"
        else:
            queries, pos = read_ground_truth(gt, queries, db)
            truth = f"ground-truth file {gt}"
        return cls(db, queries, pos, truth, str(db_dir), str(queries_dir))

    def score(self, model: Describer, db_desc: np.ndarray | None = None,
              q_desc: np.ndarray | None = None) -> dict:
        """The result row of one model (descriptors computed here unless given)."""
        if db_desc is None:
            db_desc = describe_images(model, self.db, label=f"vpr: {len(self.db)} database images")
        if q_desc is None:
            q_desc = describe_images(model, self.queries, label=f"vpr: {len(self.queries)} queries")
        if db_desc.shape[1] != q_desc.shape[1]:
            raise UserError(f"{model.name}: database and query descriptors differ in size")
        return {"model": model.name, "kind": model.kind, "output": model.output,
                "descriptor_dim": int(db_desc.shape[1]), "input_size": list(model.size),
                "resize": resize_policy(model.size), **recalls(q_desc, db_desc, self.positives)}

    def report(self, rows: list[dict]) -> dict:
        return {"protocol": "vpr", "db": self.db_dir, "queries": self.queries_dir,
                "n_db": len(self.db), "n_queries": len(self.queries),
                "ground_truth": self.ground_truth, "rows": rows,
                "markdown": markdown(self, rows)}


def markdown(bench: Benchmark, rows: list[dict]) -> str:
    lines = [f"VPR: {len(bench.queries)} queries against {len(bench.db)} database images "
             f"({bench.ground_truth}); cosine search on the `descriptor` output", "",
             "| model | kind | D | R@1 % | R@5 % | R@10 % |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['model']} | {r['kind']} | {r['descriptor_dim']} | {r['r1']:.1f} | "
              f"{r['r5']:.1f} | {r['r10']:.1f} |" for r in rows]
    sizes = sorted({resize_policy(tuple(r["input_size"])) for r in rows})
    lines += ["", "Images: " + "; ".join(sizes)]
    return "\n".join(lines)


"""`proteus-edge eval --protocol vpr` on small image folders written here, scored by the tiny
stage-1 graph of the edge tests on the real ONNX Runtime: recall that follows the ground truth
(aligned with a tolerance, or a CSV file), and one-line errors for bad folders and files."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "edge"))
from edge_testkit import _stage1_model, build_bundle, pano_image  # noqa: E402

from proteus_edge.cli import main  # noqa: E402

N = 12          # places; the database holds one image of each


def place(i: int, noise_seed: int | None = None) -> np.ndarray:
    """A 120x90 image of place i (coarse colour blocks that the tiny model's 8x8 pooling sees),
    with sensor-like noise when `noise_seed` is given (a query taken another time)."""
    small = np.random.default_rng(i).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    img = cv2.resize(small, (120, 90), interpolation=cv2.INTER_NEAREST).astype(np.int16)
    if noise_seed is not None:
        img += np.random.default_rng(1000 + noise_seed).integers(-6, 7, img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_folder(folder: Path, places: list[int], noisy: bool = False, prefix: str = "f") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for n, i in enumerate(places):
        cv2.imwrite(str(folder / f"{prefix}{n}.png"), place(i, n if noisy else None))
    return folder


@pytest.fixture(scope="module")
def stage1(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "stage1.onnx"
    _stage1_model(path)
    return path


def report(capsys, tmp_path, *extra) -> dict:
    out = tmp_path / "report.json"
    assert main(["eval", "--protocol", "vpr", *extra, "--json", str(out)]) == 0
    capsys.readouterr()
    return json.loads(out.read_text())


def test_recall_follows_the_aligned_ground_truth_and_its_tolerance(tmp_path, stage1, capsys):
    # names sort by number (f2 before f10), so frame i of one folder is frame i of the other
    db = write_folder(tmp_path / "db", list(range(N)))
    same = write_folder(tmp_path / "same", list(range(N)), noisy=True)
    shifted = write_folder(tmp_path / "shifted", [(i + 3) % N for i in range(N)], noisy=True)
    args = ["--models", str(stage1), "--db", str(db)]

    r = report(capsys, tmp_path, *args, "--queries", str(same), "--tolerance", "0")
    assert (r["n_db"], r["n_queries"]) == (N, N)
    row = r["rows"][0]
    assert (row["kind"], row["descriptor_dim"], row["input_size"]) == ("onnx", 32, [64, 64])
    assert "64x64" in row["resize"] and "aspect ratio not kept" in row["resize"]
    assert (row["r1"], row["r5"], row["r10"]) == (100.0, 100.0, 100.0)

    # query i shows place i+3: no exact match; within ±3 frames all but the three that wrap
    r0 = report(capsys, tmp_path, *args, "--queries", str(shifted), "--tolerance", "0")["rows"][0]
    assert r0["r1"] == 0.0 and r0["r5"] < 100.0
    r3 = report(capsys, tmp_path, *args, "--queries", str(shifted), "--tolerance", "3")["rows"][0]
    assert r3["r1"] == pytest.approx(100.0 * (N - 3) / N)


def test_a_ground_truth_file_names_each_querys_positives(tmp_path, stage1, capsys):
    db = write_folder(tmp_path / "db", list(range(N)), prefix="day_")
    queries = write_folder(tmp_path / "q", [(i + 3) % N for i in range(N)], noisy=True,
                           prefix="night_")
    gt = tmp_path / "gt.csv"
    rows = [f"night_{n}.png,day_{(n + 3) % N}.png;day_{(n + 4) % N}.png" for n in range(N - 2)]
    gt.write_text("query,positives\n# the last two queries are left out\n\n" + "\n".join(rows))
    r = report(capsys, tmp_path, "--models", str(stage1), "--db", str(db), "--queries",
               str(queries), "--gt", str(gt))
    assert (r["n_db"], r["n_queries"]) == (N, N - 2)
    assert r["rows"][0]["r1"] == 100.0
    # positives that name the wrong place score nothing
    gt.write_text("\n".join(f"night_{n}.png,day_{n}.png" for n in range(N)))
    r = report(capsys, tmp_path, "--models", str(stage1), "--db", str(db), "--queries",
               str(queries), "--gt", str(gt))
    assert r["rows"][0]["r1"] == 0.0


def test_a_graph_with_a_fixed_batch_size_scores_the_same(tmp_path, stage1, capsys):
    import onnx

    model = onnx.load(str(stage1))
    for value in (*model.graph.input, *model.graph.output):
        value.type.tensor_type.shape.dim[0].dim_value = 5      # 12 images: 5 + 5 + 2 padded
    fixed = tmp_path / "fixed.onnx"
    onnx.save(model, str(fixed))
    db = write_folder(tmp_path / "db", list(range(N)))
    shifted = write_folder(tmp_path / "shifted", [(i + 3) % N for i in range(N)], noisy=True)
    rows = report(capsys, tmp_path, "--models", str(stage1), str(fixed), "--db", str(db),
                  "--queries", str(shifted), "--tolerance", "3")["rows"]
    assert [r["r1"] for r in rows] == [100.0 * (N - 3) / N] * 2


def test_a_bundle_is_scored_without_loading_torch(tmp_path):
    bundle = build_bundle(tmp_path / "bundle", [pano_image(i) for i in range(2)],
                          [(0.0, 0.0), (1.0, 0.0)], ["L0", "L0"])
    db = write_folder(tmp_path / "db", list(range(N)))
    out = tmp_path / "r.json"
    code = f"""
import sys
from proteus_edge.cli import main
rc = main(["eval", "--protocol", "vpr", "--models", {str(bundle)!r}, "--db", {str(db)!r},
           "--queries", {str(db)!r}, "--tolerance", "0", "--json", {str(out)!r}])
print(rc, sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "timm", "kornia")))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "0 []"
    row = json.loads(out.read_text())["rows"][0]
    assert (row["kind"], row["r1"]) == ("bundle", 100.0)


def one_line_error(capsys, *args) -> str:
    rc = main(["eval", *args])
    err = capsys.readouterr().err
    # stderr also carries the progress bars ("vpr: …") of the images read before the error
    lines = [line for line in err.splitlines() if not line.startswith("vpr: ")]
    assert rc != 0 and len(lines) == 1 and lines[0].startswith("proteus-edge eval: error: "), err
    return lines[0]


def test_bad_folders_files_and_arguments_are_one_line_errors(tmp_path, stage1, capsys):
    db = write_folder(tmp_path / "db", list(range(N)))
    short = write_folder(tmp_path / "short", list(range(N - 1)))
    texts = tmp_path / "texts"
    texts.mkdir()
    (texts / "notes.txt").write_text("not an image")
    (tmp_path / "empty").mkdir()
    broken = write_folder(tmp_path / "broken", list(range(N)))
    (broken / "f3.png").write_bytes(b"not a png")
    m = ["--protocol", "vpr", "--models", str(stage1), "--db", str(db)]

    assert "holds no images" in one_line_error(capsys, *m, "--queries", str(texts),
                                               "--tolerance", "2")
    assert "holds no images" in one_line_error(capsys, *m, "--queries", str(tmp_path / "empty"),
                                               "--tolerance", "2")
    assert "is not a folder" in one_line_error(capsys, *m, "--queries", str(tmp_path / "nope"),
                                               "--tolerance", "2")
    err = one_line_error(capsys, *m, "--queries", str(short), "--tolerance", "2")
    assert f"{N - 1} queries but {N} database images" in err
    assert "cannot be decoded" in one_line_error(capsys, *m, "--queries", str(broken),
                                                 "--tolerance", "0")
    assert "--tolerance N" in one_line_error(capsys, *m, "--queries", str(db))
    assert "--db DIR and --queries DIR" in one_line_error(
        capsys, "--protocol", "vpr", "--models", str(stage1), "--tolerance", "0")
    assert "not a stage-1 ONNX file, a bundle" in one_line_error(
        capsys, "--protocol", "vpr", "--models", str(texts), "--db", str(db), "--queries",
        str(db), "--tolerance", "0")
    assert "needs --data" in one_line_error(capsys, "--models", str(texts))
    (tmp_path / "junk.onnx").write_bytes(b"not a graph")
    assert "cannot be loaded by ONNX Runtime" in one_line_error(
        capsys, *m[:3], str(tmp_path / "junk.onnx"), "--db", str(db), "--queries", str(db),
        "--tolerance", "0")

    gt = tmp_path / "gt.csv"
    for text, message in (("f0.png,f0.png\nf99.png,f1.png\n", "line 2: query 'f99.png'"),
                          ("f0.png,f0.png;f77.png\n", "positive 'f77.png'"),
                          ("f0.png,\n", "no positive"),
                          ("f0.png,f0.png\nf0.png,f1.png\n", "listed twice"),
                          ("f0.png\n", "1 fields"),
                          ("# nothing\n", "lists no query")):
        gt.write_text(text)
        assert message in one_line_error(capsys, *m, "--queries", str(db), "--gt", str(gt)), text

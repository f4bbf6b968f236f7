"""The trunk: CLI entry point and the XHZ dataset reader/writer."""
import subprocess
import sys

import numpy as np
import pytest

from proteus_edge import __version__
from proteus_edge.core.errors import UserError
from proteus_edge.core.xhz import YAWS, SceneWriter, XHZDataset, split_bounds


def test_cli_version_and_help():
    out = subprocess.run([sys.executable, "-m", "proteus_edge", "--version"],
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"proteus-edge {__version__}"
    help_text = subprocess.run([sys.executable, "-m", "proteus_edge", "--help"],
                               capture_output=True, text=True, check=True).stdout
    assert "usage: proteus-edge" in help_text


def _write_scene(root, scene, n, dx=0.25, y0=0.0):
    w = SceneWriter(root, scene, extra_columns=["heading_deg"])
    img = np.full((8, 16, 3), 100, np.uint8)
    for i in range(n):
        w.add(i, i * dx, y0, 1000 + 200 * i, pano=img,
              views={y: img for y in YAWS}, extra={"heading_deg": 90})
    return w.close()


def test_roundtrip_splits_and_protocol(tmp_path):
    _write_scene(tmp_path, "008", 12, y0=25.0)
    _write_scene(tmp_path, "011", 18, y0=-25.0)
    ds = XHZDataset.load(tmp_path)
    assert set(ds.scenes) == {"008", "011"}
    assert ds.scenes["008"].deck == "L2" and ds.scenes["011"].deck == "L1"
    f0 = ds.scenes["011"].frames[3]
    assert (f0.frame, f0.x, f0.y, f0.timestamp_ms) == (3, 0.75, -25.0, 1600)
    assert f0.extra == {"heading_deg": "90"}
    # chronological splits, 2/3 train, 1/6 val, 1/6 test per scene
    splits = [f.split for f in ds.scenes["011"].frames]
    assert splits == ["train"] * 12 + ["val"] * 3 + ["test"] * 3
    assert split_bounds(12) == (8, 10)
    q, db = ds.query_database("val")
    assert all(v.yaw == 0 and v.frame.split == "val" for v in q)
    assert {v.yaw for v in db} == {60, 120, 180, 240, 300}
    assert all(v.frame.split == "val" for v in db)
    q, db = ds.query_database("test")
    n_trainval = len(ds.frames("train")) + len(ds.frames("val"))
    assert len(db) == 5 * len(ds.frames("test")) + 6 * n_trainval
    assert not any(v.frame.split == "test" and v.yaw == 0 for v in db)  # queries never in db
    assert ds.view_path(q[0]).is_file()


@pytest.mark.parametrize("mangle, message", [
    (lambda t: t.replace("timestamp_ms", "when"), "no 'timestamp_ms' column"),
    (lambda t: t.rsplit("\n", 2)[0] + "\n008_000011.jpg,11,2.7\n", ":13: expected 6 fields"),
    (lambda t: t + "008_000003.jpg,3,0.1,25.0,5,90\n", "duplicated frame id 3"),
    (lambda t: t.replace("0.2500,25.0000", "abc,25.0000"), ":3: could not convert"),
    (lambda t: "", "file is empty"),
    # hostile or broken files: still one line naming file and line
    (lambda t: t.replace("008_000002.jpg", "../../etc/passwd"), ":4: image name '../../etc/passwd'"),
    (lambda t: t.replace("008_000002.jpg", "/etc/passwd"), ":4: image name '/etc/passwd'"),
    (lambda t: t.replace("0.2500,25.0000", "nan,25.0000"), ":3: x must be a finite number"),
    (lambda t: t.replace(",1400,", ",inf,"), ":4: timestamp_ms must be a finite number"),
    (lambda t: t.replace("0.2500,25.0000", "0.25," + "9" * 400 + ",25.0"), ":3: expected 6 fields"),
    (lambda t: t.replace("008_000002.jpg", "x" * 10_000), ":4: a field is longer than"),
    (lambda t: t.replace("008_000002.jpg", "x" * 200_000), ":4: field larger than field limit"),
    (lambda t: t.encode().replace(b"008_000005", b"008_\xff00005"), ":7: not UTF-8 text"),
])
def test_bad_labels_name_file_and_line(tmp_path, mangle, message):
    labels = _write_scene(tmp_path, "008", 12, y0=25.0)
    mangled = mangle(labels.read_text())
    if isinstance(mangled, bytes):
        labels.write_bytes(mangled)
    else:
        labels.write_text(mangled)
    with pytest.raises(UserError, match=message) as err:
        XHZDataset.load(tmp_path)
    assert "labels.csv" in str(err.value)


def test_missing_and_empty_images_are_errors(tmp_path):
    _write_scene(tmp_path, "008", 6, y0=25.0)
    (tmp_path / "008" / "yaw_120" / "008_000002.jpg").unlink()
    with pytest.raises(UserError, match="yaw_120/008_000002.jpg is missing"):
        XHZDataset.load(tmp_path)
    (tmp_path / "008" / "yaw_120" / "008_000002.jpg").write_bytes(b"")
    with pytest.raises(UserError, match="is empty"):
        XHZDataset.load(tmp_path)
    with pytest.raises(UserError, match="does not exist"):
        XHZDataset.load(tmp_path / "nope")
    (tmp_path / "999").mkdir()
    (tmp_path / "999" / "labels.csv").write_text("image,frame,x,y,timestamp_ms\n")
    with pytest.raises(UserError, match="scene '999' is on no deck"):
        XHZDataset.load(tmp_path, scenes=["999"])


def test_demo_steps_rerun_when_their_code_changes(tmp_path, monkeypatch):
    from proteus_edge import demo

    src = tmp_path / "pkg"
    (src / "sub").mkdir(parents=True)
    for name, text in {"__init__.py": "", "sub/__init__.py": "",
                       "a.py": "from pkg.sub import b\n\ndef f():\n    from . import c\n",
                       "sub/b.py": "NAMES = ['pkg.d']\n", "c.py": "x = 1\n", "d.py": "y = 1\n",
                       "e.py": "z = 1\n", "notes.txt": "not code"}.items():
        (src / name).write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    # a.py, b by name, c by a lazy relative import, d by a string, and the packages above them
    assert set(demo.import_closure(["pkg.a"], root="pkg")) == \
        {"pkg", "pkg.a", "pkg.sub", "pkg.sub.b", "pkg.c", "pkg.d"}
    before = demo.code_fingerprint(["pkg.a"], root="pkg")
    for name in ("notes.txt", "e.py"):                     # not imported: nothing re-runs
        (src / name).write_text("changed = True\n")
        assert demo.code_fingerprint(["pkg.a"], root="pkg") == before
    for name in ("sub/b.py", "c.py", "d.py"):
        text = (src / name).read_text()
        (src / name).write_text(text + "changed = True\n")
        assert demo.code_fingerprint(["pkg.a"], root="pkg") != before
        (src / name).write_text(text)

    # the real steps: a render does not depend on training or the edge runtime, training
    # depends on the tracker it walks, none on the edge runtime
    closure = {step: set(demo.import_closure(entries)) for step, entries in demo.STEP_CODE.items()}
    assert "proteus_edge.core.tracker" in closure["train"]
    assert not any(m.startswith(("proteus_edge.model", "proteus_edge.core.tracker"))
                   for m in closure["sim"])
    assert not any(m.startswith("proteus_edge.edge") for c in closure.values() for m in c)

    # a step is skipped while its command and its code stay the same, and re-runs after
    steps = demo.Steps(tmp_path / "out")
    out = tmp_path / "result.txt"
    cmd = [sys.executable, "-c", f"open({str(out)!r}, 'a').write('run\\n')"]
    fingerprint = demo.code_fingerprint
    monkeypatch.setattr(demo, "code_fingerprint", lambda code: fingerprint(code, root="pkg"))
    for _ in range(2):
        steps.run("step", cmd, [out], code=("pkg.a",))
    assert out.read_text() == "run\n" and steps.skipped == ["step"]
    (src / "c.py").write_text("x = 2\n")
    steps.run("step", cmd, [out], code=("pkg.a",))
    assert out.read_text() == "run\nrun\n"

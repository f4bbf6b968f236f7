"""The bundle rules of core/bundle.py, on real directories and real tar files: the manifest
schema (one line naming the field), the tar reader that `bundle verify` and `flash` share, the
plain-files-only rule for directories, the model IO contract on real ONNX graphs, and the
runtime pinning the release it verified."""
from __future__ import annotations

import io
import json
import os
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from proteus_edge.cli import main
from proteus_edge.core.bundle import (MANIFEST, STAGE1_INPUT, STAGE1_OUTPUTS, STAGE2_INPUTS,
                                      STAGE2_OUTPUTS, check_model_io, load_bundle, opened_bundle,
                                      pack_bundle, write_manifest)
from proteus_edge.core.errors import UserError
from proteus_edge.deploy.flash import Layout, flash

CONTRACT = {"stage1": {"inputs": {STAGE1_INPUT: ["N", 3, 32, 32]},
                       "outputs": {n: ["N", 8] for n in STAGE1_OUTPUTS}},
            "stage2": {"inputs": {n: [] for n in STAGE2_INPUTS},
                       "outputs": {n: [] for n in STAGE2_OUTPUTS}}}


def make_bundle(path: Path, tag: str) -> Path:
    """The required files (not real models: these rules are about files) and a manifest."""
    path.mkdir(parents=True)
    (path / "stage1.onnx").write_bytes(b"stage1-" + tag.encode())
    (path / "stage2.onnx").write_bytes(b"stage2-" + tag.encode())
    np.savez(path / "map.npz", positions=np.zeros((4, 2), np.float32))
    (path / "calib.yaml").write_text(f"# {tag}\n")
    (path / "selftest").mkdir()
    (path / "selftest" / "000.jpg").write_bytes(b"jpeg-" + tag.encode())
    write_manifest(path, {"contract": CONTRACT,
                          "crop": {"hfov_deg": 120.0, "width": 32, "height": 32},
                          "coord_norm": {"min": [0.0, 0.0], "scale": 10.0}, "decks": [],
                          "tag": tag})
    return path


@pytest.fixture
def bundle(tmp_path):
    return make_bundle(tmp_path / "bundle", "one")


def cli(capsys, *args) -> tuple[int, str]:
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


# ------------------------------------------------------------------ the manifest schema
@pytest.mark.parametrize("change, message", [
    (lambda m: m["crop"].update(hfov_deg=-1),
     "manifest.json: crop.hfov_deg: -1 is less than or equal to the minimum of 0"),
    (lambda m: m["crop"].update(width="32"),
     "manifest.json: crop.width: '32' is not of type 'integer'"),
    (lambda m: m.pop("coord_norm"), "manifest.json: 'coord_norm' is a required property"),
    (lambda m: m["coord_norm"].update(scale=float("nan")),
     "manifest.json: coord_norm.scale: nan is not of type 'number'"),
    (lambda m: m["coord_norm"].update(min=[0.0]),
     "manifest.json: coord_norm.min: [0.0] is too short"),
    (lambda m: m["files"]["map.npz"].update(size=-3),
     "manifest.json: files['map.npz'].size: -3 is less than the minimum of 0"),
    (lambda m: m["files"].pop("calib.yaml"),
     "manifest.json: files: 'calib.yaml' is a required property"),
    (lambda m: m["contract"].pop("stage2"),
     "manifest.json: contract: 'stage2' is a required property"),
    (lambda m: m.update(selftest=[{"image": "selftest/000.jpg", "x": 0}]),
     "manifest.json: selftest[0]: 'y' is a required property"),
    (lambda m: m.update(format_version=2), "manifest.json: unknown bundle format version 2"),
    (lambda m: m.update(release=-1), "manifest.json: release: -1 is less than the minimum of 0"),
    (lambda m: m.update(release="7"), "manifest.json: release: '7' is not of type 'integer'"),
    (lambda m: m["files"].update({"../x": m["files"]["map.npz"]}),
     "manifest.json: unsafe file name '../x' in files"),
])
def test_schema_errors_are_one_line_naming_the_field(bundle, change, message):
    manifest = json.loads((bundle / MANIFEST).read_text())
    change(manifest)
    (bundle / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(UserError) as err:
        load_bundle(bundle)
    text = str(err.value)
    assert "\n" not in text and message in text and text.startswith(str(bundle / MANIFEST))


def test_every_new_manifest_carries_a_release_that_grows(bundle, tmp_path):
    """write_manifest stamps `release` (UTC YYYYMMDDHHMMSS) unless the fields give one."""
    first = load_bundle(bundle).release
    assert len(str(first)) == 14 and str(first).startswith("20")
    later = make_bundle(tmp_path / "later", "later")
    assert load_bundle(later).release >= first
    manifest = json.loads((later / MANIFEST).read_text())
    manifest.pop("files")
    write_manifest(later, {**manifest, "release": 42})
    assert load_bundle(later).release == 42


def test_extra_manifest_fields_are_allowed(bundle):
    manifest = json.loads((bundle / MANIFEST).read_text())
    manifest.pop("files")
    write_manifest(bundle, {**manifest, "something_new": {"any": [1, 2]}})
    assert load_bundle(bundle).manifest["something_new"] == {"any": [1, 2]}


# ------------------------------------------------------------------ the tar reader
def _member(name: str, data: bytes = b"", kind=tarfile.REGTYPE, link: str = ""):
    info = tarfile.TarInfo(name)
    info.type, info.linkname, info.mode = kind, link, 0o644
    if kind == tarfile.REGTYPE:
        info.size = len(data)
        return info, io.BytesIO(data)
    return info, None


def bundle_tar(bundle: Path, path: Path, prefix: str = "", extra=(), replace=None) -> Path:
    """A tar of the bundle's files (under `prefix`), `extra` members appended, and member
    names in `replace` swapped for the member given."""
    with tarfile.open(path, "w") as tar:
        for f in sorted(p for p in bundle.rglob("*") if p.is_file()):
            name = f.relative_to(bundle).as_posix()
            if replace and name in replace:
                tar.addfile(*replace[name])
            else:
                tar.addfile(*_member(prefix + name, f.read_bytes()))
        for info, data in extra:
            tar.addfile(info, data)
    return path


def bad_tars(bundle: Path, tmp: Path):
    manifest = (bundle / MANIFEST).read_bytes()
    return [
        ("nested", bundle_tar(bundle, tmp / "nested.tar",
                              extra=[_member("selftest/manifest.json", manifest)]),
         "member selftest/manifest.json is a nested manifest.json"),
        ("duplicate", bundle_tar(bundle, tmp / "dup.tar", extra=[_member("map.npz", b"other")]),
         "member map.npz appears twice"),
        ("symlink", bundle_tar(bundle, tmp / "sym.tar", replace={
            "calib.yaml": _member("calib.yaml", kind=tarfile.SYMTYPE, link="/etc/hostname")}),
         "member calib.yaml is a symbolic link"),
        ("hardlink", bundle_tar(bundle, tmp / "hard.tar", replace={
            "stage2.onnx": _member("stage2.onnx", kind=tarfile.LNKTYPE, link="stage1.onnx")}),
         "member stage2.onnx is a hard link"),
        ("fifo", bundle_tar(bundle, tmp / "fifo.tar",
                            extra=[_member("pipe", kind=tarfile.FIFOTYPE)]),
         "member pipe is a fifo"),
        ("unlisted", bundle_tar(bundle, tmp / "unlisted.tar", extra=[_member("notes.txt", b"hi")]),
         "notes.txt is not listed in manifest.json"),
        ("absolute", bundle_tar(bundle, tmp / "abs.tar", extra=[_member("/tmp/evil", b"x")]),
         "member /tmp/evil is an absolute path"),
        ("dotdot", bundle_tar(bundle, tmp / "dotdot.tar",
                              extra=[_member("selftest/../../x", b"x")]),
         "member selftest/../../x climbs out of the bundle"),
        ("no-manifest", bundle_tar(bundle, tmp / "two-folders.tar", prefix="a/",
                                   extra=[_member("b/other", b"x")]),
         "has no manifest.json at its top (nor in one top-level folder)"),
    ]


def test_bad_tars_are_refused_by_verify_and_by_flash(bundle, tmp_path, capsys):
    root = tmp_path / "robot"
    good = flash(bundle, root, health_check=None, allow_unsigned=True)["release"]
    (tmp_path / "tars").mkdir()
    for case, tar, message in bad_tars(bundle, tmp_path / "tars"):
        code, err = cli(capsys, "bundle", "verify", tar)
        assert code == 2 and err.count("\n") == 1 and message in err, (case, err)
        assert str(tar) in err and "proteus-bundle-" not in err     # names the tar, not a tmp dir
        with pytest.raises(UserError, match="untouched") as exc:
            flash(tar, root, health_check=None, allow_unsigned=True)
        assert message in str(exc.value) and "\n" not in str(exc.value), case
        assert Layout(root).current_release() == good
        assert not any(Layout(root).staging.iterdir())
        assert [p.name for p in Layout(root).releases.iterdir()] == [good]


def test_one_top_level_folder_is_read_the_same_by_verify_and_flash(bundle, tmp_path, capsys):
    flat = pack_bundle(bundle, tmp_path / "flat.tar")
    with tarfile.open(tmp_path / "folder.tar", "w") as tar:   # as `tar -cf folder.tar bundle/`
        tar.add(bundle, arcname="bundle")
    ids = set()
    for n, tar in enumerate((flat, tmp_path / "folder.tar")):
        code, _ = cli(capsys, "bundle", "verify", tar, "--json", tmp_path / "v.json")
        assert code == 0
        ids.add(json.loads((tmp_path / "v.json").read_text())["release"])
        report = flash(tar, tmp_path / f"robot{n}", health_check=None, allow_unsigned=True)
        ids.add(report["release"])
        current = tmp_path / f"robot{n}" / "opt/proteus-edge/current"
        assert sorted(p.relative_to(current).as_posix() for p in current.rglob("*")) == \
            sorted(p.relative_to(bundle).as_posix() for p in bundle.rglob("*"))
    assert ids == {load_bundle(bundle).id}


# ------------------------------------------------------------------ directories
def test_a_directory_with_a_symlink_or_an_unlisted_file_is_refused(tmp_path, capsys):
    linked = make_bundle(tmp_path / "linked", "l")
    (linked / "calib.yaml").unlink()
    (tmp_path / "elsewhere.yaml").write_text("# l\n")       # the same bytes the manifest lists
    os.symlink(tmp_path / "elsewhere.yaml", linked / "calib.yaml")
    folder = make_bundle(tmp_path / "folder", "f")
    shutil.move(folder / "selftest", tmp_path / "selftest-elsewhere")
    os.symlink(tmp_path / "selftest-elsewhere", folder / "selftest")
    extra = make_bundle(tmp_path / "extra", "e")
    (extra / "selftest" / "notes.txt").write_text("added later")
    root = tmp_path / "robot"
    for b, message in ((linked, f"{linked / 'calib.yaml'} is a symbolic link"),
                       (folder, f"{folder / 'selftest'} is a symbolic link"),
                       (extra, "selftest/notes.txt is not listed in manifest.json")):
        with pytest.raises(UserError) as err:
            load_bundle(b)
        assert message in str(err.value) and "\n" not in str(err.value)
        code, stderr = cli(capsys, "bundle", "verify", b)
        assert code == 2 and message in stderr and stderr.count("\n") == 1
        with pytest.raises(UserError, match="untouched"):
            flash(b, root, health_check=None, allow_unsigned=True)
        assert Layout(root).current_release() is None


def test_a_folder_without_manifest_is_one_line_for_verify_and_flash(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "stage1.onnx").write_bytes(b"x")
    for args in (("bundle", "verify", tmp_path / "empty"),
                 ("flash", tmp_path / "empty", "--root", tmp_path / "robot", "--no-health-check")):
        code, err = cli(capsys, *args)
        error = [line for line in err.splitlines() if ": error: " in line]   # flash logs steps
        assert code == 2 and len(error) == 1 and "Traceback" not in err
        assert f"{tmp_path / 'empty'} has no manifest.json: not a proteus-edge bundle" in error[0]


# ------------------------------------------------------------------ pinning and flash
def test_the_runtime_reads_the_release_it_verified(tmp_path):
    """A flash that switches `current` after the check cannot mix releases: the Bundle reads
    from the release the link pointed at when it was verified."""
    first = make_bundle(tmp_path / "releases" / "first", "first")
    make_bundle(tmp_path / "releases" / "second", "second")
    current = tmp_path / "current"
    os.symlink("releases/first", current)
    verified = load_bundle(current)
    tmp = tmp_path / "current.tmp"
    os.symlink("releases/second", tmp)
    os.replace(tmp, current)                                  # the switch flash makes
    assert (current / "calib.yaml").read_text() == "# second\n"
    assert verified.path == first.resolve()
    assert verified.file("calib.yaml").read_text() == "# first\n"
    assert verified.file("stage1.onnx").read_bytes() == b"stage1-first"
    assert verified.manifest["tag"] == "first"


def test_a_tampered_copy_of_the_installed_release_is_refused(bundle, tmp_path):
    root = tmp_path / "robot"
    rid = flash(bundle, root, health_check=None, allow_unsigned=True)["release"]
    copy = tmp_path / "copy"
    shutil.copytree(bundle, copy)
    data = bytearray((copy / "stage2.onnx").read_bytes())
    data[0] ^= 1
    (copy / "stage2.onnx").write_bytes(bytes(data))           # the manifest still says rid
    tar = pack_bundle(copy, tmp_path / "copy.tar")
    for source in (copy, tar):
        with pytest.raises(UserError, match=r"stage2.onnx: sha256 differs.*untouched") as err:
            flash(source, root, health_check=None, allow_unsigned=True)
        assert str(source) in str(err.value)
    assert Layout(root).current_release() == rid and Layout(root).history() == [rid]
    assert not any(Layout(root).staging.iterdir())
    # the untampered bundle again: verified, the installed release stays current
    assert flash(bundle, root, health_check=None, allow_unsigned=True)["release"] == rid


def test_a_damaged_installed_release_is_reported(bundle, tmp_path):
    root = tmp_path / "robot"
    rid = flash(bundle, root, health_check=None, allow_unsigned=True)["release"]
    (Layout(root).releases / rid / "map.npz").write_bytes(b"rot")
    with pytest.raises(UserError, match=r"map.npz: size 3 differs.*installed copy of release "
                                        rf"{rid} is damaged"):
        flash(bundle, root, health_check=None, allow_unsigned=True)


# ------------------------------------------------------------------ the model IO contract
def _graph(inputs, outputs):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    nodes = [helper.make_node("Identity", [inputs[0]], [name]) for name in outputs]
    graph = helper.make_graph(
        nodes, "names",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 4]) for n in inputs],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 4]) for n in outputs])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


@pytest.mark.parametrize("stage, inputs, outputs, message", [
    (1, ["input"], list(STAGE1_OUTPUTS),
     "inputs are ['input'], the stage-1 contract needs exactly one input named 'image'"),
    (1, [STAGE1_INPUT], ["desc", "feature"], "no output named 'descriptor'"),
    (2, list(STAGE2_INPUTS[:3]), ["position"], "the stage-2 contract needs ['query_feature'"),
    (2, list(STAGE2_INPUTS), ["pos"], "no output named 'position'"),
])
def test_model_names_are_checked_the_same_on_a_graph_and_a_session(stage, inputs, outputs,
                                                                   message):
    import onnxruntime as ort

    model = _graph(inputs, outputs)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    texts = []
    for m in (model, session):
        with pytest.raises(UserError) as err:
            check_model_io(m, stage, "where.onnx")
        texts.append(str(err.value))
    assert texts[0] == texts[1] and texts[0].startswith("where.onnx: ") and message in texts[0]
    good = _graph([STAGE1_INPUT], list(STAGE1_OUTPUTS))
    assert check_model_io(good, 1, "ok.onnx") == ([STAGE1_INPUT], list(STAGE1_OUTPUTS))


def test_a_tar_opened_for_verify_is_gone_after_the_check(bundle, tmp_path):
    tar = pack_bundle(bundle, tmp_path / "b.tar")
    with opened_bundle(tar) as b:
        assert b.file("calib.yaml").read_text() == "# one\n"
        unpacked = b.path
    assert not unpacked.exists()

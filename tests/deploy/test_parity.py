"""Platform parity (deploy/parity.py): a record of what a bundle computes on one machine,
`selftest --parity` against it on another, `bundle add-parity` into the signed manifest, and
(with `make test-arm64`) the bundle under an aarch64 Python through qemu user-mode emulation."""
import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_deploy_health import real_bundle  # noqa: E402

from proteus_edge.cli import main  # noqa: E402
from proteus_edge.core.bundle import load_bundle  # noqa: E402
from proteus_edge.core.errors import UserError  # noqa: E402
from proteus_edge.deploy import parity  # noqa: E402
from proteus_edge.deploy.selftest import selftest  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, fleet_key):
    """A signed panorama bundle and this machine's parity record of it."""
    out = tmp_path_factory.mktemp("parity")
    bundle = real_bundle(out / "b", budget_ms=1000.0, kind="pano", key=fleet_key[0])
    report = selftest(bundle, key=fleet_key[1], repeat=3, parity_record=out / "ref.json")
    assert report["healthy"], report["problems"]
    return bundle, json.loads((out / "ref.json").read_text())


def test_a_record_agrees_with_itself(recorded, fleet_key, tmp_path):
    bundle, ref = recorded
    (tmp_path / "ref.json").write_text(json.dumps(ref))
    report = selftest(bundle, key=fleet_key[1], repeat=3, parity=tmp_path / "ref.json")
    c = report["parity"]
    assert report["healthy"] and c["passed"], c["problems"]
    # both query views of the three panoramas, and the map's six yaws cut from each
    assert c["descriptors"] == 3 * 2 + 3 * 6 and c["top1_total"] == 3 + 3 * 6
    assert c["descriptor_cos_min"] > 0.999999 and c["top1_agree"] == c["top1_total"]
    assert c["inputs_identical"] == c["top1_total"]
    assert c["position_diff_m_max"] < 1e-6 and c["stage2_position_diff_m_max"] is not None
    assert c["platform"]["machine"] == c["reference_platform"]["machine"]


def test_each_threshold_fails_the_comparison_and_says_which(recorded):
    _, ref = recorded
    here = copy.deepcopy(ref)
    d = here["map_crops"][4]["descriptor"]
    d[0], d[1] = d[1] + 0.05, d[0] - 0.05           # a cosine just under 0.999
    here["selftest"][1]["reference_index"] += 1
    here["selftest"][2]["x"] += 0.02
    c = parity.compare(ref, here)
    assert not c["passed"] and c["descriptor_cos_min"] < 0.999
    assert c["top1_agree"] == c["top1_total"] - 1
    assert abs(c["position_diff_m_max"] - 0.02) < 1e-9
    assert [p.split()[0] for p in c["problems"]] == ["descriptor", "top-1", "position"]
    # within every bound: passes
    ok = copy.deepcopy(ref)
    ok["selftest"][2]["x"] += 0.009
    assert parity.compare(ref, ok)["passed"]


def test_a_record_of_another_bundle_is_refused(recorded, tmp_path, fleet_key, capsys):
    bundle, ref = recorded
    other = copy.deepcopy(ref)
    other["files"]["stage1.onnx"] = "0" * 64
    with pytest.raises(UserError, match="another bundle.*stage1.onnx"):
        parity.compare(other, ref)
    (tmp_path / "x.json").write_text('{"healthy": true}')
    code = main(["selftest", "--bundle", str(bundle), "--key", str(fleet_key[1]),
                 "--parity", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "is not a parity record" in err and len(err.splitlines()) == 1


def test_add_parity_records_it_in_the_signed_manifest(recorded, tmp_path, fleet_key, capsys):
    src, ref = recorded
    bundle = tmp_path / "b"
    subprocess.run(["cp", "-a", str(src), str(bundle)], check=True)
    (tmp_path / "ref.json").write_text(json.dumps(ref))
    report = tmp_path / "here.json"
    assert main(["selftest", "--bundle", str(bundle), "--key", str(fleet_key[1]), "--repeat", "3",
                 "--parity", str(tmp_path / "ref.json"), "--parity-label", "the test machine",
                 "--json", str(report)]) == 0
    assert "parity" in capsys.readouterr().out
    before = load_bundle(bundle, fleet_key[1])
    # a signed bundle is not left unsigned
    assert main(["bundle", "add-parity", str(bundle), str(report)]) == 2
    assert "--sign KEY" in capsys.readouterr().err
    for _ in range(2):     # the same machine and label again replaces its entry
        assert main(["bundle", "add-parity", str(bundle), str(report),
                     "--sign", str(fleet_key[0])]) == 0
    after = load_bundle(bundle, fleet_key[1])          # signature verifies with the fleet key
    (entry,) = after.manifest["platform_parity"]
    assert entry["passed"] and entry["label"] == "the test machine"
    assert entry["top1_agree"] == entry["top1_total"] == 21
    assert after.id != before.id and after.release == before.release
    assert {k: v for k, v in after.manifest["files"].items()} == before.manifest["files"]
    # a report of other model files is refused
    doc = json.loads(report.read_text())
    doc["parity"]["files"]["map.npz"] = "0" * 64
    report.write_text(json.dumps(doc))
    assert main(["bundle", "add-parity", str(bundle), str(report),
                 "--sign", str(fleet_key[0])]) == 2
    assert "another bundle (map.npz" in capsys.readouterr().err


ARM64_OUT = os.environ.get("PROTEUS_ARM64")


def int8_bundle(out: Path, key: Path) -> Path:
    """The panorama test bundle with its stage 1 quantized to int8 as export does (static
    QDQ, 7-bit per-channel weights: ONNX Runtime's integer kernels, the code that differs
    between CPUs), calibrated on the map's crops; the map stays the fp32 one."""
    import cv2
    import numpy as np

    from edge_testkit import crop_for_map, pano_image
    from proteus_edge.core.bundle import sign_bundle, write_manifest
    from proteus_edge.export.quantize import QuantSettings, quantize_model

    real_bundle(out, budget_ms=1000.0, kind="pano")
    crops = np.stack([cv2.cvtColor(crop_for_map(pano_image(i), yaw), cv2.COLOR_BGR2RGB)
                      for i in range(8) for yaw in range(0, 360, 60)])
    fp32 = out.parent / "stage1.fp32.onnx"
    (out / "stage1.onnx").rename(fp32)
    quantize_model(fp32, out / "stage1.onnx",
                   crops.transpose(0, 3, 1, 2).astype(np.float32) / 255.0, QuantSettings())
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.pop("files")
    write_manifest(out, {**manifest, "precision": "int8"})
    sign_bundle(out, key)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not ARM64_OUT, reason="make test-arm64 runs it (qemu, an arm64 root)")
def test_the_bundle_computes_the_same_under_aarch64(tmp_path, fleet_key):
    """The selftest and the parity under aarch64 Python, numpy, ONNX Runtime and OpenCV
    wheels (qemu-aarch64-static; tools/arm64_parity.py), on a CPU without and one with the
    dot-product instructions, with an int8 stage 1; the report goes to
    $PROTEUS_ARM64/parity.json."""
    bundle = int8_bundle(tmp_path / "b", fleet_key[0])
    out = Path(ARM64_OUT).resolve()
    proc = subprocess.run([sys.executable, str(REPO / "tools/arm64_parity.py"), "run",
                           str(bundle), str(out), "--key", str(fleet_key[1])],
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "parity.json").read_text())
    assert [r["cpu"] for r in summary["runs"]] == ["cortex-a72", "cortex-a76"]
    for run in summary["runs"]:
        assert run["healthy"] and run["passed"], run["problems"]
        assert run["platform"]["machine"] == "aarch64"
        assert run["reference_platform"]["machine"] == "x86_64"
        assert run["descriptor_cos_min"] >= 0.999 and run["top1_agree"] == run["top1_total"]
        assert run["position_diff_m_max"] <= 0.01
    reports = [str(out / f"aarch64-{r['cpu']}.json") for r in summary["runs"]]
    assert main(["bundle", "add-parity", str(bundle), *reports,
                 "--sign", str(fleet_key[0])]) == 0
    entries = load_bundle(bundle, fleet_key[1]).manifest["platform_parity"]
    assert [e["machine"] for e in entries] == ["aarch64", "aarch64"]

"""`proteus-edge keygen` and `bundle verify|info` as a user runs them."""
import json
import subprocess
import sys

from proteus_edge.core.bundle import pack_bundle, sign_bundle


def cli(*args):
    return subprocess.run([sys.executable, "-m", "proteus_edge", *map(str, args)],
                          capture_output=True, text=True)


def test_keygen_sign_verify_roundtrip(tmp_path, bundles):
    assert cli("keygen", tmp_path / "k" / "signer").returncode == 0
    assert oct((tmp_path / "k" / "signer").stat().st_mode & 0o777) == "0o600"
    assert cli("keygen", tmp_path / "k" / "signer").returncode == 2   # never overwrites a key
    b = bundles("x")
    sign_bundle(b, tmp_path / "k" / "signer")
    tar = pack_bundle(b, tmp_path / "x.tar")
    for target in (b, tar):
        proc = cli("bundle", "verify", target, "--key", tmp_path / "k" / "signer.pub",
                   "--json", tmp_path / "v.json")
        assert proc.returncode == 0, proc.stderr
        assert "signature verified" in proc.stdout
        assert json.loads((tmp_path / "v.json").read_text())["signature_verified"] is True
    proc = cli("bundle", "info", tar, "--json", tmp_path / "i.json")
    assert proc.returncode == 0 and json.loads((tmp_path / "i.json").read_text())["signed"]


def test_verify_rejections_are_one_line(tmp_path, bundles):
    b = bundles("y")
    (b / "map.npz").unlink()
    proc = cli("bundle", "verify", b)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "map.npz is missing" in proc.stderr
    b2 = bundles("z")
    manifest = json.loads((b2 / "manifest.json").read_text())
    manifest["format_version"] = 99
    (b2 / "manifest.json").write_text(json.dumps(manifest))
    proc = cli("bundle", "verify", b2)
    assert proc.returncode == 2 and "unknown bundle format version 99" in proc.stderr

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from proteus_edge.core.bundle import (STAGE1_INPUT, STAGE1_OUTPUTS, STAGE2_INPUTS, STAGE2_OUTPUTS,
                                      generate_keypair, sign_bundle, write_manifest)
from proteus_edge.deploy.flash import PAUSE_ENV
from proteus_edge.deploy.trust import add_key

# the contract's names (the deploy tests check files, not models)
CONTRACT = {"stage1": {"inputs": {STAGE1_INPUT: []}, "outputs": {n: [] for n in STAGE1_OUTPUTS}},
            "stage2": {"inputs": {n: [] for n in STAGE2_INPUTS},
                       "outputs": {n: [] for n in STAGE2_OUTPUTS}}}


def make_bundle(path: Path, tag: str, payload_mb: float = 0.0, release: int = 1,
                key: Path | None = None) -> Path:
    """A bundle with the required files; the deploy tests check files, not models. Every one
    is release 1 unless told (a test about downgrades numbers its own), signed with `key`."""
    path.mkdir(parents=True)
    (path / "stage1.onnx").write_bytes(b"stage1-" + tag.encode())
    (path / "stage2.onnx").write_bytes(b"stage2-" + tag.encode())
    np.savez(path / "map.npz", positions=np.zeros((4, 2), np.float32))
    (path / "calib.yaml").write_text("model: pinhole\n")
    if payload_mb:
        (path / "payload.bin").write_bytes(os.urandom(int(payload_mb * 2**20)))
    write_manifest(path, {"contract": CONTRACT,
                          "crop": {"hfov_deg": 120, "width": 32, "height": 32},
                          "coord_norm": {"min": [0, 0], "scale": 1}, "decks": [], "tag": tag,
                          "release": release})
    if key is not None:
        sign_bundle(path, key)
    return path


@pytest.fixture(scope="session")
def fleet_key(tmp_path_factory) -> tuple[Path, Path]:
    """The fleet's signing key pair (private, public), made once."""
    return generate_keypair(tmp_path_factory.mktemp("keys") / "fleet")


@pytest.fixture
def bundles(tmp_path, fleet_key):
    """bundles(tag, signed=True, release=1, payload_mb=0): a bundle signed with the fleet key."""
    def make(tag, signed: bool = True, **kw):
        return make_bundle(tmp_path / f"bundle-{tag}", tag, key=fleet_key[0] if signed else None,
                           **kw)
    return make


@pytest.fixture
def robot(tmp_path, fleet_key) -> Path:
    """A robot root that trusts the fleet key (`proteus-edge trust add fleet.pub --root`)."""
    root = tmp_path / "robot"
    add_key(root, fleet_key[1])
    return root


def _release_tag(root: Path) -> str:
    manifest = root / "opt/proteus-edge/current/manifest.json"
    return json.loads(manifest.read_text())["tag"]


@pytest.fixture
def release_tag():
    """The tag of the bundle that <root>/opt/proteus-edge/current points at."""
    return _release_tag


def start_paused_flash(bundle, root, phase, *extra, env=None, timeout_s=60.0) -> subprocess.Popen:
    """`proteus-edge flash` in a subprocess, stopped at `phase` (PROTEUS_FLASH_PAUSE_AT); the
    tests and bench/faults.py kill or signal it there."""
    proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "flash", str(bundle),
                             "--root", str(root), *extra], stderr=subprocess.PIPE,
                            env=dict(env or os.environ, **{PAUSE_ENV: phase}))
    # unbuffered reads: a buffered reader may hold the line select() no longer reports
    fd, seen, deadline = proc.stderr.fileno(), b"", time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if select.select([fd], [], [], 0.5)[0]:
            chunk = os.read(fd, 4096)
            seen += chunk
            if f"flash paused at {phase}\n".encode() in seen:
                return proc
            if not chunk:
                break
    proc.kill()
    proc.wait()
    raise RuntimeError(f"flash never paused at {phase}: {seen.decode(errors='replace')[-300:]}")


@pytest.fixture
def paused_flash():
    """paused_flash(bundle, root, phase, *flash options): `proteus-edge flash` in a subprocess,
    stopped at `phase` (PROTEUS_FLASH_PAUSE_AT), for the test to kill or signal."""
    return start_paused_flash

"""Fixtures for the edge tests: the Rust MCAP checker (built once per session, cached under
build/mcap-check) and a tiny bundle that honours the stage-1/stage-2 contract."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CHECKER_CRATE = REPO / "tools" / "mcap-check"
CHECKER_TARGET = REPO / "build" / "mcap-check"


def _cargo() -> str:
    found = shutil.which("cargo") or str(Path.home() / ".cargo" / "bin" / "cargo")
    if not os.access(found, os.X_OK):
        pytest.fail("cargo is not installed: the Rust MCAP checker (tools/mcap-check) cannot be "
                    "built. Install Rust (rustup, or `apt-get install cargo`) and rerun.",
                    pytrace=False)
    return found


@pytest.fixture(scope="session")
def mcap_check():
    """A function path -> dict that runs the Rust `mcap` crate over a file. Builds the checker
    with `cargo build --release` the first time (about a minute), then reuses it."""
    env = dict(os.environ, CARGO_TARGET_DIR=str(CHECKER_TARGET))
    build = subprocess.run([_cargo(), "build", "--release", "--quiet", "--manifest-path",
                            str(CHECKER_CRATE / "Cargo.toml")], env=env, capture_output=True,
                           text=True, timeout=900)
    if build.returncode != 0:
        pytest.fail(f"building tools/mcap-check failed:\n{build.stderr[-3000:]}", pytrace=False)
    binary = CHECKER_TARGET / "release" / "mcap-check"
    assert binary.is_file()

    def check(path, dump=()) -> dict:
        """`dump`: topics whose messages and schemas come back raw, under "dump"."""
        args = [a for topic in dump for a in ("--dump", topic)]
        out = subprocess.run([str(binary), str(path), *args], capture_output=True, text=True,
                             timeout=120)
        report = json.loads(out.stdout)
        assert (out.returncode == 0) == report["ok"], out
        return report

    return check

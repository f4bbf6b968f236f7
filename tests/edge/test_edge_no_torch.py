"""The edge runtime never imports torch, kornia or timm: every module under edge/, and the
`proteus-edge run --help` path, checked in a fresh interpreter."""
from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import proteus_edge.edge as edge_pkg

FORBIDDEN = ("torch", "kornia", "timm")


def test_edge_modules_exist():
    names = {m.name for m in pkgutil.iter_modules(edge_pkg.__path__)}
    assert {"sources", "source_mcap", "source_folder", "source_v4l2", "source_oak", "mcap_log",
            "serial_out", "localizer", "runtime", "cli"} <= names


def test_importing_every_edge_module_and_run_help_never_imports_torch():
    modules = sorted(f"proteus_edge.edge.{m.name}" for m in pkgutil.iter_modules(edge_pkg.__path__))
    code = f"""
import importlib, json, sys, io, contextlib
for name in {modules!r}:
    importlib.import_module(name)
from proteus_edge.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main(["run", "--help"])
    except SystemExit:
        pass
# what a run imports, up to the point of opening a bundle
import onnxruntime, mcap, mcap_protobuf, serial, cv2
from proteus_edge.edge import runtime, localizer, serial_out, mcap_log
print(json.dumps({{"help": "--source" in out.getvalue(),
                  "loaded": sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})}}))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["help"]
    assert report["loaded"] == [], f"edge pulled in {report['loaded']}"


def test_no_edge_source_file_names_torch():
    root = Path(edge_pkg.__file__).parent
    for path in root.glob("*.py"):
        for line in path.read_text().splitlines():
            stripped = line.strip()
            if stripped.startswith(("import ", "from ")):
                assert not any(stripped.split()[1].split(".")[0] == f for f in FORBIDDEN), \
                    f"{path.name}: {stripped}"

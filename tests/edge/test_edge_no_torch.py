"""What import-linter (tests/test_layers.py) cannot see: the modules loaded at run time. The CLI
loads every part's cli.py by name, and the edge's own dependencies are outside the graph; in a
fresh interpreter, `proteus-edge run --help` loads neither the training libraries nor the heavy
run-time ones (help stays fast), and what a run imports loads no training library."""
from __future__ import annotations

import json
import pkgutil
import subprocess
import sys

import proteus_edge.edge as edge_pkg

TRAINING = ("torch", "kornia", "timm", "onnx")
HEAVY = ("onnxruntime", "cv2")


def test_run_help_and_a_runs_imports_never_load_torch():
    modules = sorted(f"proteus_edge.edge.{m.name}" for m in pkgutil.iter_modules(edge_pkg.__path__))
    code = f"""
import importlib, json, sys, io, contextlib
from proteus_edge.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    try:
        main(["run", "--help"])
    except SystemExit:
        pass
loaded = lambda names: sorted(m for m in sys.modules if m.split('.')[0] in names)
at_help = loaded({TRAINING + HEAVY!r})
for name in {modules!r}:
    importlib.import_module(name)
# what a run imports, up to the point of opening a bundle
import onnxruntime, mcap, mcap_protobuf, serial, cv2, threadpoolctl
print(json.dumps({{"help": "--source" in out.getvalue(), "at_help": at_help,
                  "at_run": loaded({TRAINING!r})}}))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["help"]
    assert report["at_help"] == [], f"`run --help` loaded {report['at_help']}"
    assert report["at_run"] == [], f"the edge pulled in {report['at_run']}"

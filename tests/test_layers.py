"""The import contracts of .importlinter (layers, torch only in model/ and export/), checked by
import-linter on this checkout's package.

grimp finds a package's modules by walking its folder, but the parts of proteus_edge live in
top-level folders that pyproject.toml's package-dir maps under it (core/ is proteus_edge.core).
So the test lays the package out as installed, links to this checkout's folders in a temporary
directory, and runs `lint-imports` there."""
from __future__ import annotations

import configparser
import re
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:     # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / ".importlinter"
LINT = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"


def _package_dirs() -> dict[str, Path]:
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return {name: ROOT / folder for name, folder in setup["package-dir"].items()}


def _modules(folder: Path) -> list[Path]:
    """The module files grimp reads below `folder` (folders that are identifiers)."""
    return [p for p in folder.rglob("*.py") if p.name.count(".") == 1 and
            all(part.isidentifier() for part in p.relative_to(folder).parent.parts)]


@pytest.fixture(scope="module")
def installed_layout(tmp_path_factory) -> Path:
    tree = tmp_path_factory.mktemp("layout")
    for name, folder in _package_dirs().items():
        dst = tree.joinpath(*name.split("."))
        if name == "proteus_edge":      # the root package's own folder holds the app modules
            dst.mkdir()
            for module in folder.glob("*.py"):
                (dst / module.name).symlink_to(module)
        else:
            dst.symlink_to(folder, target_is_directory=True)
    return tree


@pytest.fixture(scope="module")
def lint(installed_layout) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LINT, "--no-cache", str(CONFIG)],
                          cwd=installed_layout, capture_output=True, text=True, timeout=300)


def test_import_contracts_are_kept(lint):
    assert lint.returncode == 0, lint.stdout + lint.stderr
    contracts = [s for s in _contracts().sections() if s.startswith("importlinter:contract:")]
    assert len(contracts) >= 3
    assert f"Contracts: {len(contracts)} kept, 0 broken." in lint.stdout, lint.stdout


def test_every_module_of_every_part_is_analysed(installed_layout):
    """The graph import-linter checks is this checkout's whole package, not the five modules
    in proteus_edge/ that a plain `lint-imports` would see."""
    code = ("import grimp; g = grimp.build_graph('proteus_edge', cache_dir=None); "
            "print('\\n'.join(sorted(g.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=installed_layout, capture_output=True,
                         text=True, timeout=120, check=True)
    want = set()
    for name, folder in _package_dirs().items():
        files = folder.glob("*.py") if name == "proteus_edge" else _modules(folder)
        for path in files:
            parts = path.relative_to(folder).with_suffix("").parts
            want.add(".".join((name, *parts)).removesuffix(".__init__"))
    assert set(out.stdout.split()) == want
    assert len(want) > 80


def test_the_layers_name_every_part():
    layers = _contracts()["importlinter:contract:layers"]
    assert layers["type"] == "layers"
    named = set(re.findall(r"proteus_edge(?:\.\w+)?", layers["layers"]))
    parts = set(_package_dirs()) - {"proteus_edge"}
    assert parts <= named, f"parts in no layer: {sorted(parts - named)}"
    assert {"proteus_edge.cli", "proteus_edge.demo"} <= named


def _contracts() -> configparser.ConfigParser:
    parser = configparser.ConfigParser()
    parser.read(CONFIG)
    return parser

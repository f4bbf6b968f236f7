"""The documentation: docs/cli.md is what the parsers say, the README stays a short user's guide,
links resolve, and tracked files speak of the project itself (no references to work logs)."""
import argparse
import re
import subprocess
from pathlib import Path

import pytest

from proteus_edge import clidoc
from proteus_edge.cli import build_parser
from proteus_edge.demo_report import BLOCK_END, BLOCK_START

ROOT = Path(__file__).resolve().parents[1]
README_LIMIT = 15 * 1024
DOCS = ["README.md", "CHANGELOG.md", "model/README.md", "edge/README.md",
        "firmware_bridge/PROTOCOL.md", *sorted(p.relative_to(ROOT).as_posix()
                                              for p in (ROOT / "docs").glob("*.md"))]

# References to rounds of work, issue trackers and CI logs: the project describes itself.
HISTORY = [re.compile(p, re.I) for p in (
    r"\bsession [0-9]+", r"\bsessions? (1[0-9]|[2-9])\b", r"\bthe (models|edge|export|deploy) issue",
    r"#[0-9]+ asks", r"#[0-9]+'s\b", r"clean-clone CI[ ]row", r"\bissue #?[0-9]+")]


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.splitlines()
    out = []
    for name in names:
        path = ROOT / name
        if name.endswith(".lock") or path.resolve() == Path(__file__).resolve() \
                or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        out.append(path)
    return out


def test_cli_reference_is_current():
    written = (ROOT / "docs" / "cli.md").read_text()
    assert written == clidoc.render(), \
        f"docs/cli.md is stale: regenerate it with `{clidoc.REGENERATE}`"


def test_cli_reference_names_every_command_and_flag():
    text = clidoc.render()

    def walk(parser, path):
        assert f"## `{' '.join(['proteus-edge', *path])}`" in text
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, [*path, name])
            elif action.option_strings and not isinstance(action, argparse._HelpAction):
                for flag in action.option_strings:
                    assert flag in text, f"{' '.join(path)} {flag} missing from docs/cli.md"

    walk(build_parser(), [])


def test_cli_reference_does_not_depend_on_the_terminal(monkeypatch):
    monkeypatch.setenv("COLUMNS", "40")
    narrow = clidoc.render()
    monkeypatch.setenv("COLUMNS", "300")
    assert clidoc.render() == narrow


def test_clidoc_writes_the_file(tmp_path):
    out = tmp_path / "cli.md"
    assert clidoc.main(["--write", str(out)]) == 0
    assert out.read_text() == clidoc.render()


def test_readme_is_a_short_users_guide():
    data = (ROOT / "README.md").read_bytes()
    assert len(data) <= README_LIMIT, f"README.md is {len(data)} bytes (at most {README_LIMIT})"
    head = "\n".join(data.decode().splitlines()[:40])
    assert "make demo" in head and "make test" in head
    text = data.decode()
    assert text.count(BLOCK_START) == 1 and text.count(BLOCK_END) == 1
    assert text.index(BLOCK_START) < text.index(BLOCK_END)


def _slug(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    seen, out = {}, set()
    for m in re.finditer(r"^#{1,6} +(.+?) *#*$", text, flags=re.M):
        slug = _slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


@pytest.mark.parametrize("doc", DOCS)
def test_relative_links_resolve(doc):
    path = ROOT / doc
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    text = re.sub(r"``.*?``|`[^`\n]*`", "", text)
    bad = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if not dest.exists():
            bad.append(f"{target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target} (no such heading)")
    assert not bad, f"{doc}: broken links: {', '.join(bad)}"


def _history_hits(path: Path) -> list[str]:
    hits = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        for pattern in HISTORY:
            m = pattern.search(line)
            if m:
                hits.append(f"{path.relative_to(ROOT)}:{n}: {m.group(0)!r}")
    return hits


def test_tracked_files_speak_of_the_project_itself():
    hits = [h for p in tracked_text_files() for h in _history_hits(p)]
    assert not hits, "references to work logs or issues:\n" + "\n".join(hits)


def test_history_patterns_catch_what_they_are_for(tmp_path):
    probe = tmp_path / "probe.md"
    # assembled here so this file does not hold the phrases it forbids
    sess, asks, row = "sess" + "ion", "#3 " + "asks", "clean-clone CI " + "row"
    probe.write_text(f"as measured in {sess} 16\nthe models {'issue'}\n{asks} for it\n"
                     f"#3's target\nsee issue #12\nthe {row}\n{sess}s 9 and 10\n"
                     "ONNX Runtime sessions; a pytest session; 1.25x target\n")
    found = []
    for n, line in enumerate(probe.read_text().splitlines(), 1):
        if any(p.search(line) for p in HISTORY):
            found.append(n)
    assert found == [1, 2, 3, 4, 5, 6, 7]


def test_no_file_cites_the_original_design_note():
    hits = [f"{p.relative_to(ROOT)}:{n}" for p in tracked_text_files()
            for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
            if "DESIGN.md" in line]
    assert not hits, "docs/design.md supersedes DESIGN.md; cite it instead: " + ", ".join(hits)

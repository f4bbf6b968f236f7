"""docs/cli.md from the argparse parsers: every command and subcommand of `proteus-edge`, its
help and description, its usage and every argument with its help and default.

    python -m proteus_edge.clidoc --write docs/cli.md     # or without --write: to stdout

The text is formatted here, not by argparse's help formatter, so it does not depend on the
terminal's width (COLUMNS); tests/test_docs.py fails when docs/cli.md is not what this writes.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

REGENERATE = "python -m proteus_edge.clidoc --write docs/cli.md"
USAGE_WIDTH = 96   # usage lines are wrapped at this width whatever the terminal is


def _one_line(text: str | None) -> str:
    return re.sub(r"\s+", " ", text or "").strip()


def _cell(text: str) -> str:
    """Text safe inside a markdown table cell."""
    return _one_line(text).replace("|", "\\|")


def _metavar(action: argparse.Action) -> str:
    if action.metavar is not None:
        name = action.metavar if isinstance(action.metavar, str) else " ".join(action.metavar)
    elif action.choices is not None:
        name = "{" + ",".join(map(str, action.choices)) + "}"
    else:
        name = action.dest if not action.option_strings else action.dest.upper()
    n = action.nargs
    if n is None:
        return name
    if n == "?":
        return f"[{name}]"
    if n == "*":
        return f"[{name} ...]"
    if n == "+":
        return f"{name} [{name} ...]"
    if isinstance(n, int):
        return " ".join([name] * n)
    return name


def _takes_value(action: argparse.Action) -> bool:
    return action.nargs != 0 and not isinstance(
        action, (argparse._StoreConstAction, argparse._CountAction, argparse._HelpAction,
                 argparse._VersionAction))


def _spelling(action: argparse.Action) -> str:
    if not action.option_strings:
        return _metavar(action)
    if isinstance(action, argparse.BooleanOptionalAction):
        return ", ".join(action.option_strings)
    names = ", ".join(action.option_strings)
    return f"{names} {_metavar(action)}" if _takes_value(action) else names


def _help(action: argparse.Action, prog: str) -> str:
    """The help text with argparse's %(...)s fields filled, as `--help` shows it."""
    if not action.help or action.help is argparse.SUPPRESS:
        return ""
    params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
    params["prog"] = prog
    if params.get("choices") is not None:
        params["choices"] = ", ".join(map(str, params["choices"]))
    for k, v in list(params.items()):
        if isinstance(v, Path):
            params[k] = str(v)
    try:
        return action.help % params
    except (KeyError, TypeError, ValueError):
        return action.help


def _default(action: argparse.Action) -> str:
    d = action.default
    if action.required:
        return "required"
    if isinstance(action, (argparse._HelpAction, argparse._VersionAction)) \
            or d is argparse.SUPPRESS:
        return ""
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)) \
            or isinstance(action, argparse.BooleanOptionalAction):
        return "on" if d else "off"
    if d is None or (isinstance(d, (list, tuple)) and not d):
        return "–"
    if isinstance(d, (list, tuple)):
        return "`" + " ".join(map(str, d)) + "`"
    return f"`{d}`"


def _usage(parser: argparse.ArgumentParser) -> str:
    """argparse's own usage line at a fixed width."""
    formatter = argparse.HelpFormatter(parser.prog, width=USAGE_WIDTH)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups,
                        prefix="")
    return formatter.format_help().strip()


def _subcommands(parser: argparse.ArgumentParser):
    """[(name, help, subparser)] in the order they were registered."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                out.append((name, helps.get(name) or "", sub))
    return out


def _anchor(title: str) -> str:
    """GitHub's heading anchor for a heading text."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def _walk(parser: argparse.ArgumentParser, path: list[str], help_text: str, out: list):
    subs = _subcommands(parser)
    out.append((path, help_text, parser, subs))
    for name, sub_help, sub in subs:
        _walk(sub, path + [name], sub_help, out)


def render(parser: argparse.ArgumentParser | None = None) -> str:
    if parser is None:
        from proteus_edge.cli import build_parser

        parser = build_parser()
    entries: list = []
    _walk(parser, [], "", entries)
    lines = ["# `proteus-edge` command reference", "",
             f"Generated from the command's argparse parsers by `{REGENERATE}`; edit the "
             "parsers' help texts, not this file.", "",
             "Every command exits non-zero with one line naming the problem on bad input; where "
             "it offers `--json PATH`, it writes a machine-readable report there.", "",
             "| command | what it does |", "|---|---|"]
    for path, help_text, _, subs in entries[1:]:
        title = "proteus-edge " + " ".join(path)
        lines.append(f"| [`{' '.join(path)}`](#{_anchor(title)}) | {_cell(help_text)} |")
    lines.append("")
    for path, help_text, sub, subs in entries:
        title = "proteus-edge" + "".join(" " + p for p in path)
        lines += [f"## `{title}`", ""]
        text = _one_line(sub.description) or _one_line(help_text)
        if text:
            lines += [text, ""]
        lines += ["```", _usage(sub), "```", ""]
        if subs and path:
            lines += ["| subcommand | what it does |", "|---|---|"]
            for name, sub_help, _ in subs:
                lines.append(f"| [`{name}`](#{_anchor(title + ' ' + name)}) | {_cell(sub_help)} |")
            lines.append("")
        rows = [a for a in sub._actions
                if a.help is not argparse.SUPPRESS
                and not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]
        if rows:
            lines += ["| argument | default | meaning |", "|---|---|---|"]
            for a in rows:
                lines.append(f"| `{_cell(_spelling(a))}` | {_default(a)} | "
                             f"{_cell(_help(a, sub.prog))} |")
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m proteus_edge.clidoc", description=__doc__)
    p.add_argument("--write", type=Path, metavar="PATH",
                   help="write the reference to PATH (default: print it)")
    args = p.parse_args(argv)
    text = render()
    if args.write is None:
        sys.stdout.write(text)
    else:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(text)
        print(f"wrote {args.write}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

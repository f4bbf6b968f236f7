"""The `proteus-edge` command. Each part registers its own subcommands from its `cli.py`.

Part CLIs must import their heavy dependencies (torch, trimesh, onnxruntime) inside the handler,
never at module level, so `--help` stays fast and the edge runtime never pulls in torch.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from proteus_edge import __version__
from proteus_edge.core.errors import UserError

# Modules that define `register(subparsers)`; each adds one or more subcommands.
PART_CLIS = [
    "proteus_edge.sim.cli",
    "proteus_edge.calib.cli",
    "proteus_edge.model.cli",
    "proteus_edge.export.cli",
    "proteus_edge.edge.cli",
    "proteus_edge.firmware_bridge.cli",
    "proteus_edge.deploy.cli",
    "proteus_edge.demo",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="proteus-edge",
        description="On-device visual localization for ship inspection (ProteusVPR).")
    parser.add_argument("--version", action="version", version=f"proteus-edge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in PART_CLIS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that part has no CLI yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"proteus-edge {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"proteus-edge {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

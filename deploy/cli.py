"""`proteus-edge flash` (install a bundle on a robot, local root or over SSH) and `proteus-edge
service` (the runtime as the systemd unit starts it). The handlers parse their options and call
deploy.flash.flash/rollback, deploy.remote.flash_remote or deploy.service.serve, imported there
so `--help` stays fast."""
from __future__ import annotations

import json
import sys
from functools import partial
from pathlib import Path

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.deploy import selftest


def register(sub) -> None:
    selftest.register(sub)
    s = sub.add_parser("service", help="run as the systemd service does (config.toml, log "
                                       "rotation and retention)")
    s.add_argument("--config", type=Path, default=Path("/etc/proteus-edge/config.toml"))
    s.add_argument("--json", help="write the run report to PATH when the service stops")
    s.set_defaults(func=run_service)

    p = sub.add_parser("flash", help="install a bundle atomically, verified, with rollback",
                       description="Install BUNDLE into <root>/opt/proteus-edge/releases/<id>, "
                                   "verify it, switch `current` atomically, run the health "
                                   "check and roll back by itself when it fails.")
    p.add_argument("bundle", nargs="?", type=Path, help="bundle directory or .tar")
    p.add_argument("--host", help="user@robot[:port]: flash over SSH")
    p.add_argument("--root", default=None,
                   help="install root (default /; with --host, the root on the robot)")
    p.add_argument("--key", type=Path, help="ed25519 public key the bundle must be signed with")
    p.add_argument("--keep", type=int, default=3, help="releases to keep (default 3)")
    p.add_argument("--rollback", action="store_true", help="return to the previous release")
    p.add_argument("--threads", type=int, default=1,
                   help="ONNX Runtime threads the robot's runtime uses (config.toml [run] "
                        "threads, default 1): the health check measures latency with them")
    p.add_argument("--no-health-check", action="store_true",
                   help="skip `proteus-edge selftest` after switching")
    p.add_argument("--remote-cmd", default="proteus-edge",
                   help="proteus-edge command on the robot (with --host)")
    p.add_argument("--ssh-option", action="append", default=[], metavar="OPT",
                   help="extra ssh -o option, repeatable (with --host)")
    p.add_argument("--json", help="write a JSON report to PATH ('-' for stdout)")
    p.set_defaults(func=run_flash)


def run_service(args) -> int:
    from proteus_edge.deploy.service import serve
    from proteus_edge.edge.app import summary

    print(summary(serve(args.config, report=args.json)))
    return 0


def run_flash(args) -> int:
    from proteus_edge.deploy import flash as fl

    if not args.rollback and args.bundle is None:
        raise UserError("give a BUNDLE to flash, or --rollback")
    if args.threads < 1:
        raise UserError("--threads must be at least 1")
    root = args.root or "/"
    try:
        if args.host:
            from proteus_edge.deploy.remote import flash_remote

            report = flash_remote(args.bundle, args.host, root, args.key, args.keep,
                                  args.rollback, args.remote_cmd,
                                  [o for opt in args.ssh_option for o in ("-o", opt)],
                                  health_check=not args.no_health_check, threads=args.threads)
        elif args.rollback:
            report = fl.rollback(Path(root))
        else:
            health = None if args.no_health_check else partial(fl.default_health_check,
                                                                threads=args.threads)
            report = fl.flash(args.bundle, Path(root), key=args.key, keep=args.keep,
                              health_check=health, log=lambda s: print(s, file=sys.stderr))
    except fl.FlashRolledBack as exc:
        _emit(args.json, exc.report)
        raise
    _emit(args.json, report)
    if args.json != "-":
        print(f"current release: {report['current']}"
              + (f" (was {report['previous']})" if report.get("previous") else ""))
    return 0


def _emit(path: str | None, report: dict) -> None:
    if path == "-":
        print(json.dumps(report, indent=2))
    else:
        write_json(path, report)

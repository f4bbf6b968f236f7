"""`proteus-edge flash` (install a bundle on a robot, local root or over SSH), `proteus-edge
trust` (the robot's trusted keys) and `proteus-edge service` (the runtime as the systemd unit
starts it). The handlers parse their options and call deploy.flash.flash/rollback,
deploy.remote, deploy.trust or deploy.service.serve, imported there so `--help` stays fast."""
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
    p.add_argument("--host", help="[user@]robot[:port] or [user@][ipv6]:port: flash over SSH")
    p.add_argument("--root", default=None,
                   help="install root (default /; with --host, the root on the robot)")
    p.add_argument("--key", type=Path, metavar="PUB",
                   help="trust this ed25519 public key instead of the robot's trust store "
                        "(<root>/etc/proteus-edge/trusted), for this flash; the report records it")
    p.add_argument("--allow-unsigned", action="store_true",
                   help="install a bundle without a signature (recorded in the report and in "
                        "state.json); a wrong signature is refused all the same")
    p.add_argument("--allow-downgrade", action="store_true",
                   help="install a release numbered lower than the highest this robot has run")
    p.add_argument("--keep", type=int, default=3, help="releases to keep (default 3)")
    p.add_argument("--rollback", action="store_true",
                   help="return to the previous release, once it verifies and passes the "
                        "selftest (never refused as a downgrade)")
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

    t = sub.add_parser("trust", help="the public keys a robot trusts: add, list, remove",
                       description="Manage <root>/etc/proteus-edge/trusted/*.pub: flash, "
                                   "selftest, run and service accept only bundles signed with "
                                   "one of these keys.")
    tsub = t.add_subparsers(dest="trust_command", metavar="ACTION", required=True)
    add = tsub.add_parser("add", help="trust an ed25519 public key (from `proteus-edge keygen`)")
    add.add_argument("key", type=Path, metavar="KEY", help="the public key file (PEM or hex)")
    add.add_argument("--name", help="the name in the store (default: KEY's file name without .pub)")
    lst = tsub.add_parser("list", help="the trusted keys: name, fingerprint, file")
    rm = tsub.add_parser("remove", help="stop trusting a key")
    rm.add_argument("name", metavar="NAME", help="its name, as `trust list` shows it")
    for action, func in ((add, run_trust_add), (lst, run_trust_list), (rm, run_trust_remove)):
        action.add_argument("--root", default=None,
                            help="the robot's root (default /; with --host, the root on the robot)")
        action.add_argument("--host", help="[user@]robot[:port] or [user@][ipv6]:port: over SSH")
        action.add_argument("--remote-cmd", default="proteus-edge",
                            help="proteus-edge command on the robot (with --host)")
        action.add_argument("--ssh-option", action="append", default=[], metavar="OPT",
                            help="extra ssh -o option, repeatable (with --host)")
        action.add_argument("--json", help="write a JSON report to PATH ('-' for stdout)")
        action.set_defaults(func=func)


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
    log = partial(print, file=sys.stderr)
    health = None if args.no_health_check else fl.default_health_check
    try:
        if args.host:
            from proteus_edge.deploy.remote import flash_remote

            report = flash_remote(args.bundle, args.host, root, args.key, args.keep,
                                  args.rollback, args.remote_cmd, _ssh_options(args),
                                  health_check=not args.no_health_check, threads=args.threads,
                                  allow_unsigned=args.allow_unsigned,
                                  allow_downgrade=args.allow_downgrade)
        elif args.rollback:
            report = fl.rollback(Path(root), key=args.key, allow_unsigned=args.allow_unsigned,
                                 health_check=health, threads=args.threads, log=log)
        else:
            report = fl.flash(args.bundle, Path(root), key=args.key, keep=args.keep,
                              health_check=health, log=log, allow_unsigned=args.allow_unsigned,
                              allow_downgrade=args.allow_downgrade, threads=args.threads)
    except fl.FlashRolledBack as exc:
        _emit(args.json, exc.report)
        raise
    _emit(args.json, report)
    if args.json != "-":
        print(f"current release: {report['current']}"
              + (f" (was {report['previous']})" if report.get("previous") else ""))
    return 0


def _ssh_options(args) -> list[str]:
    return [o for opt in args.ssh_option for o in ("-o", opt)]


def _trust(args, action: str, **kw) -> dict:
    root = args.root or "/"
    if args.host:
        from proteus_edge.deploy.remote import trust_remote

        return trust_remote(action, args.host, root, remote_cmd=args.remote_cmd,
                            ssh_options=_ssh_options(args), **kw)
    from proteus_edge.deploy import trust

    call = {"add": trust.add_key, "list": trust.list_keys, "remove": trust.remove_key}[action]
    return call(Path(root), **kw)


def run_trust_add(args) -> int:
    report = _trust(args, "add", key=args.key, name=args.name)
    _emit(args.json, report)
    if args.json != "-":
        print(f"{'trusted' if report['added'] else 'already trusted'}: {report['name']} "
              f"{report['fingerprint']} ({report['file']})")
    return 0


def run_trust_list(args) -> int:
    report = _trust(args, "list")
    _emit(args.json, report)
    if args.json != "-":
        if not report["keys"]:
            print(f"no trusted keys in {report['store']}: this robot refuses every bundle "
                  f"(add one: proteus-edge trust add fleet.pub --root …)")
        for k in report["keys"]:
            print(f"{k['name']:20s} {k['fingerprint']}  {k['file']}")
    return 0


def run_trust_remove(args) -> int:
    report = _trust(args, "remove", name=args.name)
    _emit(args.json, report)
    if args.json != "-":
        print(f"removed: {report['name']} {report['fingerprint']} ({report['file']})")
    return 0


def _emit(path: str | None, report: dict) -> None:
    if path == "-":
        print(json.dumps(report, indent=2))
    else:
        write_json(path, report)

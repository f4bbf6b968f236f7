"""`proteus-edge keygen` and `proteus-edge bundle verify|info` (the export command joins here)."""
from __future__ import annotations

import sys
import tarfile
import tempfile
from contextlib import contextmanager
from pathlib import Path

from proteus_edge.report import write_json


def register(sub) -> None:
    k = sub.add_parser("keygen", help="make an ed25519 key pair for signing bundles")
    k.add_argument("key", type=Path, help="private key path; the public key is KEY.pub")
    k.add_argument("--json", help="write a JSON report to PATH")
    k.set_defaults(func=run_keygen)

    b = sub.add_parser("bundle", help="verify or describe a bundle")
    bsub = b.add_subparsers(dest="bundle_command", metavar="ACTION", required=True)
    v = bsub.add_parser("verify", help="check every sha256, the format version and the signature")
    v.add_argument("bundle", type=Path, help="bundle directory or .tar")
    v.add_argument("--key", type=Path, help="ed25519 public key the bundle must be signed with")
    v.add_argument("--json", help="write a JSON report to PATH")
    v.set_defaults(func=run_verify)
    i = bsub.add_parser("info", help="print what a bundle holds")
    i.add_argument("bundle", type=Path, help="bundle directory or .tar")
    i.add_argument("--json", help="write the manifest summary as JSON to PATH")
    i.set_defaults(func=run_info)


@contextmanager
def opened_bundle(path: Path):
    """A bundle directory as it is, or a .tar unpacked into a temporary directory."""
    from proteus_edge.errors import UserError

    if path.is_dir():
        yield path
        return
    if not path.is_file():
        raise UserError(f"bundle {path} does not exist")
    if not tarfile.is_tarfile(path):
        raise UserError(f"{path} is neither a bundle directory nor a .tar")
    with tempfile.TemporaryDirectory(prefix="proteus-bundle-") as tmp:
        with tarfile.open(path) as tar:
            tar.extractall(tmp, filter="data")
        yield Path(tmp)


def run_keygen(args) -> int:
    from proteus_edge.export.bundle import generate_keypair

    private, public = generate_keypair(args.key)
    print(f"private key: {private} (keep it secret)\npublic key:  {public} (give it to flash --key)")
    write_json(args.json, {"private": private, "public": public})
    return 0


def run_verify(args) -> int:
    from proteus_edge.edge.bundle import load_bundle

    with opened_bundle(args.bundle) as path:
        bundle = load_bundle(path, key=args.key)
    files = bundle.manifest["files"]
    sig = ("signature verified" if bundle.signature_verified
           else "signed (no --key given, signature not checked)" if bundle.signed else "unsigned")
    print(f"{args.bundle}: OK, release {bundle.id}, {len(files)} files verified, {sig}")
    write_json(args.json, {"ok": True, "release": bundle.id, "files": len(files),
                           "signed": bundle.signed, "signature_verified": bundle.signature_verified})
    return 0


def run_info(args) -> int:
    from proteus_edge.edge.bundle import load_bundle

    with opened_bundle(args.bundle) as path:
        bundle = load_bundle(path)
    m = bundle.manifest
    summary = {
        "release": bundle.id, "format_version": m["format_version"],
        "precision": m.get("precision"), "crop": m["crop"], "coord_norm": m["coord_norm"],
        "decks": [d["name"] for d in m["decks"]], "latency_budget_ms": m.get("latency_budget_ms"),
        "producer": m.get("producer"), "signed": bundle.signed,
        "files": {k: v["size"] for k, v in sorted(m["files"].items())},
    }
    for key, value in summary.items():
        print(f"{key:18s} {value}", file=sys.stdout)
    write_json(args.json, summary)
    return 0

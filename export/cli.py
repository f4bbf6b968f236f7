"""`proteus-edge keygen` and `proteus-edge bundle verify|info|add-parity` (export joins here)."""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json


def register(sub) -> None:
    e = sub.add_parser("export", help="models -> ONNX (int8) + map -> signed, verifiable bundle",
                       description="Export both stages to ONNX, quantize stage 1 to int8 on "
                                   "survey crops, build the map with the exported model, measure "
                                   "parity and write a bundle.")
    e.add_argument("--models", type=Path, required=True, help="models folder from `train`")
    e.add_argument("--data", type=Path, required=True, help="sim output or XHZ dataset root")
    e.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    e.add_argument("--precision", default="int8", choices=["int8", "fp16", "fp32"])
    e.add_argument("--calib-images", type=int, default=256,
                   help="survey crops for int8 calibration (default 256)")
    from proteus_edge.export.quantize import METHODS, QuantSettings

    q = QuantSettings()   # the measured defaults (see export/quantize.py)
    e.add_argument("--quant-method", default=q.method, choices=list(METHODS),
                   help=f"int8 calibration (default {q.method})")
    e.add_argument("--per-tensor", action="store_true", help="per-tensor weights (default per-channel)")
    e.add_argument("--float-first-convs", type=int, default=q.float_first_convs, metavar="N",
                   help=f"keep the first N convolutions (the stem) in float (default "
                        f"{q.float_first_convs})")
    e.add_argument("--reduce-range", action=argparse.BooleanOptionalAction,
                   default=q.reduce_range,
                   help="7-bit weights (default), the same numbers on every CPU; "
                        "--no-reduce-range: 8-bit, a little more exact, but on x86 CPUs "
                        "without VNNI ONNX Runtime needs its slower exact kernels for them")
    e.add_argument("--exclude-op", action="append", default=[], metavar="OP",
                   help="keep nodes of this op type in float (repeatable)")
    e.add_argument("--stage1-onnx", type=Path,
                   help="your own stage-1 VPR model (validated against the contract)")
    e.add_argument("--camera", type=Path, help="calib.yaml of the robot's perspective camera")
    e.add_argument("--mount-yaw", type=float, default=0.0,
                   help="panoramic camera azimuth relative to the robot's forward axis (deg)")
    e.add_argument("--sign", type=Path, help="ed25519 private key to sign the manifest")
    e.add_argument("--tar", type=Path, help="also pack the bundle into this reproducible .tar")
    e.add_argument("--release", type=int, default=None, metavar="N",
                   help="the release number in the signed manifest; robots refuse one lower "
                        "than they have run (default: the UTC time as YYYYMMDDHHMMSS)")
    e.add_argument("--tol-r1", type=float, default=1.0,
                   help="R@1 loss, points, accepted even when real: a larger one is refused "
                        "only when the paired test finds it beyond noise (default 1)")
    e.add_argument("--r1-alpha", type=float, default=0.05,
                   help="one-sided level of the paired test (exact McNemar over the test "
                        "queries, fp32 vs the bundle's stage 1) (default 0.05)")
    e.add_argument("--tol-stage2", type=float, default=5.0,
                   help="max stage-2 mean error increase, %% (default 5)")
    e.add_argument("--threads", type=int, default=2)
    e.add_argument("--json", help="write the export report (parity, sizes, times) to PATH")
    e.set_defaults(func=run_export)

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
    a = bsub.add_parser("add-parity", help="record in the manifest how the bundle ran on another "
                        "machine (selftest --parity reports), signed again")
    a.add_argument("bundle", type=Path, help="bundle directory")
    a.add_argument("reports", type=Path, nargs="+", metavar="REPORT",
                   help="`proteus-edge selftest --parity … --json REPORT` reports")
    a.add_argument("--sign", type=Path, metavar="KEY",
                   help="ed25519 private key to sign the new manifest with (needed when the "
                        "bundle is signed)")
    a.set_defaults(func=run_add_parity)


def run_export(args) -> int:
    from proteus_edge.export.main import ExportConfig, ExportToleranceError, export
    from proteus_edge.export.quantize import QuantSettings

    quant = replace(QuantSettings(), method=args.quant_method, per_channel=not args.per_tensor,
                    reduce_range=args.reduce_range, exclude_op_types=tuple(args.exclude_op),
                    float_first_convs=args.float_first_convs)
    config = ExportConfig(models=args.models, data=args.data, out=args.out,
                          precision=args.precision, calib_images=args.calib_images, quant=quant,
                          stage1_onnx=args.stage1_onnx, camera=args.camera,
                          mount_yaw=args.mount_yaw, sign=args.sign, tar=args.tar,
                          release=args.release,
                          tol_r1=args.tol_r1, r1_alpha=args.r1_alpha,
                          tol_s2_pct=args.tol_stage2, threads=args.threads)
    try:
        report = export(config, log=lambda s: print(s, file=sys.stderr))
    except ExportToleranceError as exc:
        write_json(args.json, exc.report)
        raise
    write_json(args.json, report)
    m = report["eval_" + args.precision]["mean_over_decks"]
    print(f"bundle {args.out}: stage 1 {args.precision}, stage 2 {report['stage2_precision']}, "
          f"{report['n_reference_crops']} map crops; R@1 {m['r1']:.1f} %, stage-2 mean "
          f"{m['stage2_mean']:.3f} m ({report['times']['total_s']:.0f} s)")
    return 0


# core.bundle (jsonschema, cryptography, numpy) is imported in the handlers: `--help` stays fast.
def run_keygen(args) -> int:
    from proteus_edge.core.bundle import generate_keypair

    private, public = generate_keypair(args.key)
    print(f"private key: {private} (keep it secret)\npublic key:  {public} (trust it on robots: "
          f"proteus-edge trust add {public} --host …)")
    write_json(args.json, {"private": private, "public": public})
    return 0


def run_verify(args) -> int:
    from proteus_edge.core.bundle import opened_bundle

    with opened_bundle(args.bundle, trust=args.key) as bundle:   # a .tar: checked unpacked
        files = bundle.manifest["files"]
    sig = ("signature verified" if bundle.signature_verified
           else "signed (no --key given, signature not checked)" if bundle.signed else "unsigned")
    print(f"{args.bundle}: OK, release {bundle.id}, {len(files)} files verified, {sig}")
    write_json(args.json, {"ok": True, "release": bundle.id, "files": len(files),
                           "signed": bundle.signed, "signature_verified": bundle.signature_verified})
    return 0


def run_info(args) -> int:
    from proteus_edge.core.bundle import opened_bundle

    with opened_bundle(args.bundle) as bundle:
        m = bundle.manifest
    summary = {
        "release": bundle.id, "format_version": m["format_version"],
        "precision": m.get("precision"), "crop": m["crop"], "coord_norm": m["coord_norm"],
        "decks": [d["name"] for d in m["decks"]], "latency_budget_ms": m.get("latency_budget_ms"),
        "producer": m.get("producer"), "signed": bundle.signed,
        "platform_parity": [f"{e['machine']} ({e.get('label') or e.get('cpu')}): "
                            f"{'passed' if e['passed'] else 'FAILED'}"
                            for e in m.get("platform_parity") or []] or None,
        "files": {k: v["size"] for k, v in sorted(m["files"].items())},
    }
    for key, value in summary.items():
        print(f"{key:18s} {value}", file=sys.stdout)
    write_json(args.json, summary)
    return 0


def run_add_parity(args) -> int:
    from proteus_edge.core.bundle import add_platform_parity, load_bundle
    from proteus_edge.core.report import read_json

    comparisons = []
    for path in args.reports:
        doc = read_json(path, "report")
        if not isinstance(doc, dict) or not isinstance(doc.get("parity"), dict):
            raise UserError(f"{path} holds no parity comparison (write it with `proteus-edge "
                            f"selftest --bundle B --parity RECORD --json {path}`)")
        comparisons.append(doc["parity"])
    entries = add_platform_parity(args.bundle, comparisons, args.sign)
    for e in entries:
        print(f"{e['machine']} ({e['label'] or e['cpu'] or 'unlabelled'}) vs "
              f"{e['reference_machine']}: {'passed' if e['passed'] else 'FAILED'}, cosine min "
              f"{e['descriptor_cos_min']:.6f}, top-1 {e['top1_agree']}/{e['top1_total']}, "
              f"position diff max {e['position_diff_m_max'] * 1000:.2f} mm")
    bundle = load_bundle(args.bundle)
    print(f"{args.bundle}: manifest rewritten, release {bundle.id}, "
          f"{'signed' if bundle.signed else 'unsigned'}")
    return 0

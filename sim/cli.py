"""`proteus-edge sim`: the synthetic vessel (see sim/generate.py)."""
from __future__ import annotations

from proteus_edge.core.errors import UserError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="generate the synthetic vessel: XHZ dataset, MCAP recordings, floor plans",
        description="Render a procedural multi-deck vessel along walked routes (a survey run and "
                    "inspection runs) into the XHZ layout and one MCAP camera log per run. "
                    "Re-running with the same arguments on a complete output does nothing.")
    p.add_argument("--preset", choices=["tiny", "demo", "xhz"], default="demo")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--size", help="survey panorama size WIDTHxHEIGHT (default: the preset's)")
    p.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    p.add_argument("--json", help="also write the generation report to this path")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from proteus_edge.sim import difficulty, generate

    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    size = generate.parse_pano_size(args.size)
    try:
        report = generate.main(args.preset, args.seed, args.out, size=size, workers=args.workers,
                               json_path=args.json)
    except OSError as exc:
        raise UserError(f"cannot write to {args.out}: {exc.strerror or exc}") from None
    t = report["times_s"]
    state = "already complete, nothing to do" if report.get("cached") else f"generated in {t['total']:.1f} s"
    print(f"sim {report['preset']} seed {report['seed']}: {report['frames_total']} panoramas "
          f"({report['survey_panoramas']} survey) in {report['out']} — {state}")
    print(difficulty.format_table(report["difficulty"]))
    return 0

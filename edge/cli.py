"""`proteus-edge run` (the localizer on a camera or a recording) and `proteus-edge log recover`.

`run` parses its options into an edge.app.RunConfig and calls edge.app.run. Heavy imports
(onnxruntime, cv2, mcap) happen inside the handlers so `--help` stays fast.
"""
from __future__ import annotations

import argparse
import os
from dataclasses import fields

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json

DEFAULT_BUNDLE = "demo-out/bundle"


def register(sub) -> None:
    run = sub.add_parser(
        "run", help="localize from a camera or a recording (5 Hz), log to MCAP, feed a serial port",
        description="Run the two-stage localizer on a frame source. Examples: "
                    "`proteus-edge run --source replay.mcap`, "
                    "`proteus-edge run --source v4l2:/dev/video0 --serial /dev/ttyUSB0@115200`.")
    run.add_argument("--bundle", default=DEFAULT_BUNDLE,
                     help=f"bundle directory from `proteus-edge export` (default {DEFAULT_BUNDLE}, "
                          "which `make demo` builds)")
    add_trust_options(run)
    run.add_argument("--source", required=True,
                     help="replay.mcap | a pano folder | v4l2:/dev/videoN | video file | oak:[id]; "
                          "a V4L2 camera's mode, quoted for the shell: 'v4l2:/dev/video0?width=1280"
                          "&height=720&fps=30&fourcc=MJPG' (what the driver set is reported; "
                          "another mode than asked is refused)")
    run.add_argument("--log", default=None, help="write the run log (MCAP, Foxglove schemas)")
    run.add_argument("--serial", default=None,
                     help="serial feed, pyserial URL: /dev/ttyUSB0@115200, loop://, a pty path")
    run.add_argument("--mavlink", default=None, help="MAVLink output (pymavlink URL, e.g. "
                                                     "udpout:127.0.0.1:14550 or /dev/ttyACM0,57600)")
    run.add_argument("--rate", type=float, default=5.0, help="localization rate in Hz (default 5)")
    run.add_argument("--speed", default="1",
                     help="replay speed: 1 real time, N times faster, or max (default 1)")
    run.add_argument("--threads", type=int, default=1,
                     help="ONNX Runtime intra-op threads (default 1)")
    run.add_argument("--yaw", type=float, default=None,
                     help="camera mount yaw in degrees for panoramas (default: the bundle's)")
    run.add_argument("--single-view", action="store_true",
                     help="retrieve panoramas with the boresight crop only (one stage-1 pass per "
                          "frame instead of one per view of the bundle's retrieval; less exact)")
    run.add_argument("--max-frames", type=int, default=None,
                     help="stop after this many processed frames")
    run.add_argument("--thumbnails", type=float, default=0.0,
                     help="log a JPEG thumbnail at this rate in Hz (default 0: none)")
    run.add_argument("--json", default=None, help="write a JSON report of the run")
    run.set_defaults(func=_run)

    logp = sub.add_parser("log", help="tools for run logs (MCAP)")
    logsub = logp.add_subparsers(dest="log_command", metavar="ACTION")
    rec = logsub.add_parser("recover", help="rewrite an unfinished log (killed run) into a "
                                            "complete one")
    rec.add_argument("input", metavar="IN")
    rec.add_argument("output", metavar="OUT")
    rec.add_argument("--json", default=None, help="write a JSON report")
    rec.set_defaults(func=_recover)
    logp.set_defaults(func=lambda args: (logp.print_help(), 0)[1])


def add_trust_options(p) -> None:
    """--trust-dir, --key, --allow-unsigned: what `run` and `selftest` trust."""
    p.add_argument("--trust-dir", default=None, metavar="DIR",
                   help="the trusted public keys (*.pub) a bundle's signature must verify with "
                        "(default /etc/proteus-edge/trusted, which `proteus-edge trust add` "
                        "fills)")
    p.add_argument("--key", default=None, metavar="PUB",
                   help="trust this ed25519 public key instead of the trust store, for this "
                        "command (the reports record it)")
    p.add_argument("--allow-unsigned", action="store_true",
                   help="accept a bundle without a signature (recorded in the reports); a "
                        "wrong signature is refused all the same")



def _run(args: argparse.Namespace) -> int:
    from proteus_edge.edge.app import RunConfig, run, summary

    if args.bundle == DEFAULT_BUNDLE and not os.path.isdir(args.bundle):
        raise UserError(f"bundle {args.bundle} does not exist (build the demo bundle with "
                        f"`make demo`); pass --bundle DIR")
    config = RunConfig(**{f.name: getattr(args, f.name) for f in fields(RunConfig)})
    print(summary(run(config)))
    return 0


def _recover(args: argparse.Namespace) -> int:
    from proteus_edge.edge.mcap_log import recover

    result = recover(args.input, args.output)
    state = "unfinished/truncated tail dropped" if result["truncated"] else "file was complete"
    print(f"recovered {result['messages']} messages into {args.output} ({state})")
    for topic, n in sorted(result["topics"].items()):
        print(f"  {topic}: {n}")
    write_json(args.json, result)
    return 0

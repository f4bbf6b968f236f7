"""`proteus-edge train` and `proteus-edge eval` (torch is imported inside the handlers)."""
from __future__ import annotations

import argparse

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.core.views import SINGLE, parse_offsets


def register(sub) -> None:
    p = sub.add_parser("train", help="train stage 1 (pre/tra) and stage 2 on an XHZ-layout dataset",
                       description="Fine-tune stage 1 (or keep it pre-trained) and train the "
                                   "stage-2 regressor, writing a models folder for eval/export.")
    p.add_argument("--data", required=True, help="sim output (with survey/) or an XHZ root")
    p.add_argument("--out", required=True, help="models folder to write (M)")
    p.add_argument("--stage", choices=("1", "2", "all"), default="all")
    p.add_argument("--backbone", default="efficientnet_lite0",
                   help="registry name (efficientnet_lite0, dinov2_vits14, dinov2_vitb14) or a timm name")
    p.add_argument("--weights", help="backbone weights file (state dict of the timm model)")
    p.add_argument("--aggregator", choices=("gem", "netvlad"), default="gem")
    p.add_argument("--mode", choices=("pre", "tra"), default="tra",
                   help="pre: pretrained backbone as it is; tra: fine-tuned on the survey")
    p.add_argument("--input-size", type=int, help="square input size (default: the backbone's)")
    p.add_argument("--s1-epochs", type=int, help="stage-1 fine-tuning epochs (default 3)")
    p.add_argument("--s1-anchors", type=int, help="stage-1 anchors per epoch (default 2000)")
    p.add_argument("--trainable-blocks", type=int,
                   help="CNN blocks fine-tuned besides conv_head (default 0; the rest is cached)")
    p.add_argument("--spatial-grid", type=int, metavar="G",
                   help="append G x G mean pools of the map entering the backbone's head to "
                        "stage 2's visual feature (default 2; 0 = the paper's pooled feature)")
    p.add_argument("--epochs", type=int, help="stage-2 epochs (CPU default 12)")
    p.add_argument("--lr", type=float, help="stage-2 learning rate (CPU default 3e-4; paper 2e-5)")
    p.add_argument("--paper-schedule", action="store_true",
                   help="stage 2 with the paper's 300 epochs, lr 2e-5, 30 warm-up epochs")
    p.add_argument("--ablate", choices=("geo", "loc", "azi"), help="paper's ablation variants")
    p.add_argument("--r1-source", choices=("tuple", "retrieval", "mixed", "tracker"),
                   help="stage-2 training r1: the paper's 4-frame tuple, real stage-1 top-K "
                        "(default), both, or the tracker's pick (best top-K on the deck)")
    p.add_argument("--r1-lookalike", type=float, metavar="SHARE",
                   help="share of stage-2 training r1s replaced by a look-alike 1-12 m away on "
                        "the query's deck, as stage 1's wrong top-1s (default 0: off)")
    p.add_argument("--history", choices=("noise", "rollout"),
                   help="stage-2 training history errors: synthetic noise only, or also the "
                        "model's own closed-loop errors on the train split (DAgger-style, "
                        "default)")
    p.add_argument("--history-noise", type=float,
                   help="scale (m) of the offset put on the previous-frame positions in training "
                        "(default 2; 0 = the paper's true history)")
    p.add_argument("--history-jitter", type=float, metavar="SHARE",
                   help="per-frame jitter on top of that offset, as a share of its scale "
                        "(default 0: both previous frames move alike)")
    p.add_argument("--rollout-share", type=float, metavar="SHARE",
                   help="with --history rollout: share of training tuples whose history carries "
                        "the model's own closed-loop errors (default 0.8; the rest get the noise)")
    p.add_argument("--yaw-encoding", choices=("degrees", "sincos"),
                   help="azimuths into stage 2's psi_yaw: the paper's degrees, or sin and cos "
                        "(359 and 1 degrees are neighbours)")
    p.add_argument("--geo-frame", choices=("world", "local"),
                   help="positions into stage 2's pair descriptors and regressor: the paper's "
                        "ship coordinates (world), or coordinates in the local affine frame "
                        "that the displacement is read in (local)")
    p.add_argument("--tuples-per-epoch", type=int,
                   help="stage-2 tuples drawn per epoch (CPU default 1600; 0 = all, as the paper)")
    p.add_argument("--views", type=_offsets, metavar="DEG[,DEG…]",
                   help="retrieval views: azimuth offsets of the panorama crops that describe a "
                        "place (default 0,180: front and back; 0 = the paper's single crop)")
    p.add_argument("--stage1-from", help="with --stage 2: copy stage 1 from this models folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", default=".cache/model", help="folder for cached frozen activations")
    p.add_argument("--json", help="write the training report here")
    p.set_defaults(func=_train)

    e = sub.add_parser("eval", help="evaluate models by the paper's protocol and device-like "
                                    "ones, or stage 1 alone on image folders (vpr)")
    e.add_argument("--data", help="sim output or an XHZ root (every protocol but vpr)")
    e.add_argument("--models", required=True, nargs="+",
                   help="models folder(s); the first is the main result, the others add table "
                        "rows (e.g. ablations); with --protocol vpr also a bundle or a stage-1 "
                        "ONNX file")
    e.add_argument("--protocol", choices=("xhz", "closed-loop", "separate-run", "vpr"),
                   default="xhz",
                   help="vpr: stage 1's place recognition on --db and --queries image folders "
                        "(R@1/5/10, cosine search on the descriptor output, each image resized "
                        "whole to the model's input size); needs no torch for a bundle or ONNX")
    e.add_argument("--split", choices=("test", "val"), default="test",
                   help="survey split whose frames are the queries (xhz, closed-loop; the "
                        "training defaults are chosen on val)")
    e.add_argument("--single-view", action="store_true",
                   help="retrieve with the boresight crop alone, as `proteus-edge run "
                        "--single-view` and perspective cameras do")
    e.add_argument("--db", metavar="DIR", help="vpr: the database images' folder")
    e.add_argument("--queries", metavar="DIR", help="vpr: the query images' folder")
    truth = e.add_mutually_exclusive_group()
    truth.add_argument("--tolerance", type=int, metavar="N",
                       help="vpr: frame-aligned folders (query i is database image i, both in "
                            "name order); database images within N frames are positives")
    truth.add_argument("--gt", metavar="FILE",
                       help="vpr: ground-truth CSV, one row per query: query,positive[;positive"
                            "...] (file names in the two folders; an optional header "
                            "query,positives; rows starting with # are skipped)")
    e.add_argument("--cache", default=".cache/model")
    e.add_argument("--json", help="write the evaluation report here")
    e.set_defaults(func=_eval)


def _offsets(text: str) -> tuple[int, ...]:
    try:
        return parse_offsets(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _train(args: argparse.Namespace) -> int:
    from proteus_edge.model.train import main

    s1 = {"backbone": args.backbone, "aggregator": args.aggregator, "mode": args.mode,
          "seed": args.seed}
    for key, val in (("input_size", args.input_size), ("epochs", args.s1_epochs),
                     ("anchors_per_epoch", args.s1_anchors),
                     ("trainable_blocks", args.trainable_blocks),
                     ("spatial_grid", args.spatial_grid)):
        if val is not None:
            s1[key] = val
    s2 = {"ablate": args.ablate, "seed": args.seed}
    for key, val in (("epochs", args.epochs), ("lr", args.lr), ("r1_source", args.r1_source),
                     ("history_noise", args.history_noise), ("history", args.history),
                     ("history_jitter", args.history_jitter),
                     ("rollout_share", args.rollout_share),
                     ("view_offsets", args.views), ("yaw_encoding", args.yaw_encoding),
                     ("geo_frame", args.geo_frame),
                     ("r1_lookalike", args.r1_lookalike),
                     ("tuples_per_epoch", None if args.tuples_per_epoch is None
                      else (args.tuples_per_epoch or None))):
        if val is not None:
            s2[key] = val
    report = main(args.data, args.out, args.stage, s1, s2, args.weights, args.cache, args.json,
                  args.paper_schedule, args.stage1_from)
    print(f"models written to {args.out} in {report['total_s']} s")
    return 0


def _eval(args: argparse.Namespace) -> int:
    if args.protocol == "vpr":
        return _eval_vpr(args)
    if args.data is None:
        raise UserError(f"--protocol {args.protocol} needs --data (the sim output or XHZ root)")
    from proteus_edge.model.evaluate import evaluate_many
    report = evaluate_many(args.data, args.models, args.protocol, args.cache,
                           SINGLE if args.single_view else None, args.split)
    print(report["markdown"])
    write_json(args.json, report)
    return 0


def _eval_vpr(args: argparse.Namespace) -> int:
    """Torch is imported only for a models folder; a bundle or an ONNX runs on ONNX Runtime."""
    from proteus_edge.core.vpr import Benchmark, torch_free_describer

    if args.db is None or args.queries is None:
        raise UserError("--protocol vpr needs --db DIR and --queries DIR (image folders)")
    bench = Benchmark.read(args.db, args.queries, args.tolerance, args.gt)
    rows = []
    for path in args.models:
        model = torch_free_describer(path)
        if model is None:
            from proteus_edge.model.vpr import models_describer
            model = models_describer(path)
        rows.append(bench.score(model))
    report = bench.report(rows)
    print(report["markdown"])
    write_json(args.json, report)
    return 0

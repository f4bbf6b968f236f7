"""The demo's report: report.md (paper-style tables, closed loop, latency, serial), report.json
and one floor-plan PNG per deck with ground truth, stage-1 and stage-2 estimates and the
corrections drawn as in the paper's figures."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from proteus_edge.report import write_json

DECKS = ("L0", "L1", "L2", "L3")


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def read_run_log(path: Path) -> dict[str, np.ndarray]:
    """Per processed frame from the run's MCAP log: estimate, stage-1 position, deck, truth."""
    from mcap.reader import make_reader

    from proteus_edge.edge import topics

    status, truth = {}, {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(
                topics=[topics.EST_STATUS, topics.LOG_GROUND_TRUTH_POSE]):
            if channel.topic == topics.EST_STATUS:
                status[message.log_time] = json.loads(message.data)
            else:
                from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

                pose = PoseInFrame()
                pose.ParseFromString(message.data)
                truth[message.log_time] = (pose.pose.position.x, pose.pose.position.y)
    times = sorted(t for t in status if t in truth)
    s = [status[t] for t in times]
    f = lambda key: np.array([math.nan if r.get(key) is None else r[key] for r in s], float)
    return {"t_ns": np.array(times, np.int64), "x": f("x"), "y": f("y"),
            "coarse_x": f("coarse_x"), "coarse_y": f("coarse_y"),
            "gt_x": np.array([truth[t][0] for t in times]), "gt_y": np.array([truth[t][1] for t in times]),
            "deck": np.array([r.get("deck") or "?" for r in s]),
            "truth_deck": np.array([r.get("truth_deck") or "?" for r in s]),
            "status": np.array([r.get("status") for r in s])}


def plot_floorplans(run: dict, map_xy: np.ndarray, map_deck: np.ndarray, y_offsets: dict,
                    out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    crossed_colour = {1: "tab:blue", 2: "tab:purple", 3: "tab:orange"}
    for deck in DECKS:
        sel = run["truth_deck"] == deck
        if not sel.any():
            continue
        off = y_offsets[deck]
        fig, ax = plt.subplots(figsize=(10, 6), dpi=110)
        m = map_deck == deck
        ax.scatter(map_xy[m, 0], map_xy[m, 1] - off, s=2, c="0.85", label="survey map")
        ax.plot(run["gt_x"][sel], run["gt_y"][sel] - off, "-", c="k", lw=1.5, label="ground truth")
        ax.scatter(run["coarse_x"][sel], run["coarse_y"][sel] - off, s=10, c="tab:red",
                   marker="x", label="stage 1 (retrieved)")
        ax.plot(run["x"][sel], run["y"][sel] - off, ".-", c="tab:green", lw=0.8, ms=3,
                label="stage 2 (estimate)")
        # Corrections: a mis-retrieval (> 0.5 m) joined to the stage-2 estimate it became.
        err1 = np.hypot(run["coarse_x"] - run["gt_x"], run["coarse_y"] - run["gt_y"])
        coarse_deck_idx = np.round((run["coarse_y"] + 75) / 50).astype(float)
        own_idx = DECKS.index(deck)
        for i in np.flatnonzero(sel & (err1 > 0.5)):
            crossed = int(abs(coarse_deck_idx[i] - own_idx)) if np.isfinite(coarse_deck_idx[i]) else 0
            if crossed == 0:
                ax.plot([run["coarse_x"][i], run["x"][i]],
                        [run["coarse_y"][i] - off, run["y"][i] - off], c="tab:red", lw=0.4, alpha=0.6)
            else:   # a cross-deck retrieval: drawn at its deck-local place, coloured by decks crossed
                cy = run["coarse_y"][i] - y_offsets[DECKS[int(coarse_deck_idx[i])]]
                ax.plot([run["coarse_x"][i], run["x"][i]], [cy, run["y"][i] - off],
                        c=crossed_colour.get(crossed, "tab:orange"), lw=0.8, ls="--")
        for k, c in crossed_colour.items():
            ax.plot([], [], c=c, ls="--", label=f"cross-deck retrieval, {k} deck{'s' * (k > 1)}")
        e2 = np.hypot(run["x"][sel] - run["gt_x"][sel], run["y"][sel] - run["gt_y"][sel])
        ax.set_title(f"{deck}: {sel.sum()} frames, stage 1 mean {np.nanmean(err1[sel]):.2f} m, "
                     f"stage 2 mean {np.nanmean(e2):.2f} m")
        ax.set_xlabel("x (m)")
        ax.set_ylabel(f"y (m, deck-local; ship frame y = local {off:+.0f})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best", fontsize=7)
        path = out / f"floorplan_{deck}.png"
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def _table(eval_report: dict) -> str:
    rows = ["| deck | n | R@1 | R@5 | Stage1 mean | Stage2 mean | Stage1 p90 | Stage2 p90 | "
            "extrap mean | p_init mean |", "|---|---|---|---|---|---|---|---|---|---|"]
    decks = dict(eval_report.get("decks", {}))
    decks["mean"] = eval_report.get("mean_over_decks", {})
    for deck, e in decks.items():
        g = lambda k, d=3: "–" if e.get(k) is None else f"{e[k]:.{d}f}"
        rows.append(f"| {deck} | {e.get('n', '')} | {g('r1', 1)} | {g('r5', 1)} | "
                    f"{g('stage1_mean')} | {g('stage2_mean')} | {g('stage1_p90')} | "
                    f"{g('stage2_p90')} | {g('extrap_mean')} | {g('pinit_mean')} |")
    return "\n".join(rows)


def write_report(out: Path, vessel: Path, times: dict, skipped: list, wall_s: float) -> dict:
    evals = {p: _load(out / f"eval-{p}.json") for p in ("xhz", "closed-loop", "separate-run")}
    run, run_max = _load(out / "run.json") or {}, _load(out / "run-max.json") or {}
    serial_rx, export = _load(out / "serial.json") or {}, _load(out / "export.json") or {}
    sim = _load(out / "sim.json") or {}
    latency = {"stages_5hz": run.get("stages"), "e2e_p50_ms": run.get("e2e_p50_ms"),
               "e2e_p99_ms": run.get("e2e_p99_ms"), "max_speed_fps": run_max.get("throughput_fps"),
               "max_speed_e2e_p50_ms": run_max.get("e2e_p50_ms"),
               "peak_rss_mb": max(run.get("peak_rss_mb") or 0, run_max.get("peak_rss_mb") or 0)}
    serial = {"frames_sent": (run.get("serial") or {}).get("frames_sent"),
              "frames_received": serial_rx.get("frames_received"),
              "pose_frames_received": (serial_rx.get("by_type") or {}).get("pose"),
              "crc_errors": serial_rx.get("crc_errors")}
    report = {"eval": evals, "latency": latency, "serial": serial,
              "replay": {"processed": run.get("processed"), "accuracy": run.get("accuracy"),
                         "deck_accuracy": run.get("deck_accuracy"), "status": run.get("status"),
                         "dropped_stale": run.get("dropped_stale")},
              "export": {k: export.get(k) for k in ("precision", "stage2_precision",
                                                    "parity_precision", "times", "bundle_bytes")},
              "step_times_s": times, "skipped_steps": skipped, "wall_s": round(wall_s, 1)}
    figures = []
    if (out / "run.mcap").is_file() and (out / "bundle" / "map.npz").is_file():
        from proteus_edge.calib.ship import XHZ_DECKS

        m = np.load(out / "bundle" / "map.npz")
        names = np.array(XHZ_DECKS.names)[m["deck"]]
        figures = plot_floorplans(read_run_log(out / "run.mcap"), m["positions"], names,
                                  {d.name: d.y_offset for d in XHZ_DECKS.decks}, out)
    report["figures"] = [str(p) for p in figures]
    write_json(out / "report.json", report)

    lines = ["# proteus-edge demo report", "",
             f"Vessel: `{vessel}`; wall time {wall_s:.0f} s "
             f"(steps: {', '.join(f'{k} {v:.0f} s' for k, v in times.items())}; "
             f"cached: {', '.join(skipped) or 'none'}).", ""]
    for protocol, e in evals.items():
        if e:
            lines += [f"## Accuracy, `{protocol}` protocol (metres, recalls %)", "", _table(e), ""]
    if run:
        acc = run.get("accuracy") or {}
        lines += ["## Edge replay at 5 Hz (int8 bundle, closed loop, from the run log)", "",
                  "| deck | frames | mean error | p90 error |", "|---|---|---|---|"]
        lines += [f"| {d} | {a['frames']} | {a['mean_m']:.3f} | {a['p90_m']:.3f} |"
                  for d, a in acc.items()]
        lines += ["", f"Deck decided correctly on {100 * (run.get('deck_accuracy') or 0):.1f} % "
                      f"of frames; status counts {run.get('status')}; "
                      f"{run.get('dropped_stale')} stale frames dropped.", ""]
        lines += ["## Latency (one thread, int8)", "", "| stage | p50 ms | p99 ms |", "|---|---|---|"]
        for k, v in (run.get("stages") or {}).items():
            if v.get("p50_ms") is not None:
                lines.append(f"| {k} | {v['p50_ms']:.2f} | {v['p99_ms']:.2f} |")
        lines += ["", f"As fast as possible: {run_max.get('throughput_fps') or 0:.1f} frames/s; "
                      f"peak RSS {latency['peak_rss_mb']:.0f} MB.", ""]
    lines += ["## Serial feed", "",
              f"{serial['frames_sent']} frames sent, {serial['frames_received']} received by "
              f"`proteus-edge listen` ({serial['pose_frames_received']} POSE), "
              f"{serial['crc_errors']} CRC errors.", ""]
    if sim.get("difficulty"):
        lines += ["## Vessel difficulty", "", "```", json.dumps(sim["difficulty"], indent=1), "```", ""]
    lines += [f"![{Path(p).stem}]({Path(p).name})" for p in figures]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return report

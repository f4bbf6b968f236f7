"""The demo's report: report.md (paper-style tables, closed loop, latency, serial), report.json
and one floor-plan PNG per deck with ground truth, stage-1 and stage-2 estimates and the
corrections drawn as in the paper's figures; and the README's figures block, generated from a
report.json:

    python -m proteus_edge.demo_report --readme README.md [--report demo-out/report.json]
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.model import metrics, targets

DECKS = ("L0", "L1", "L2", "L3")


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def read_run_log(path: Path) -> dict[str, np.ndarray]:
    """Per processed frame from the run's MCAP log: estimate, stage-1 position, deck, truth."""
    from mcap.reader import make_reader

    from proteus_edge.core import topics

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


def _deck_of(y: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Index of the deck whose Y offset is nearest: a ship-frame position → its deck."""
    return np.abs(np.asarray(y)[:, None] - offsets[None, :]).argmin(axis=1)


def plot_floorplans(run: dict, map_xy: np.ndarray, map_deck: np.ndarray, y_offsets: dict,
                    out: Path) -> list[Path]:
    """One plan per deck in deck-local metres. Estimates that landed on another deck are drawn
    at their place on that deck's plan position, marked and coloured by the decks crossed, with
    a line to the truth, as the paper's cross-layer figure does."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    offsets = np.array([y_offsets[d] for d in DECKS])
    crossed_colour = {1: "tab:blue", 2: "tab:purple", 3: "tab:orange"}
    for k, deck in enumerate(DECKS):
        sel = run["truth_deck"] == deck
        if not sel.any():
            continue
        fig, ax = plt.subplots(figsize=(10, 6), dpi=110)
        m = map_deck == deck
        ax.scatter(map_xy[m, 0], map_xy[m, 1] - offsets[k], s=2, c="0.8", label="survey map")
        gt_x, gt_y = run["gt_x"][sel], run["gt_y"][sel] - offsets[k]
        ax.plot(gt_x, gt_y, "-", c="k", lw=1.5, label="ground truth")
        for key, colour, marker, label in (("coarse", "tab:red", "x", "stage 1 (retrieved)"),
                                           ("", "tab:green", "o", "stage 2 (estimate)")):
            x = run[f"{key}_x" if key else "x"][sel]
            y = run[f"{key}_y" if key else "y"][sel]
            d = _deck_of(y, offsets)
            same = d == k
            ax.scatter(x[same], y[same] - offsets[k], s=9, c=colour, marker=marker, label=label)
            # Same-deck mistakes (> 0.5 m): a thin line to where the robot really was.
            far = same & (np.hypot(x - run["gt_x"][sel], y - run["gt_y"][sel]) > 0.5)
            for i in np.flatnonzero(far):
                ax.plot([x[i], gt_x[i]], [y[i] - offsets[k], gt_y[i]], c=colour, lw=0.3, alpha=0.5)
            for i in np.flatnonzero(~same):   # cross-deck: at its deck-local place, dashed
                c = crossed_colour[int(abs(d[i] - k))]
                ax.plot([x[i], gt_x[i]], [y[i] - offsets[d[i]], gt_y[i]], c=c, lw=0.6, ls="--")
        for n, c in crossed_colour.items():
            ax.plot([], [], c=c, ls="--", label=f"on another deck ({n} deck{'s' * (n > 1)} off)")
        e1 = np.hypot(run["coarse_x"][sel] - run["gt_x"][sel], run["coarse_y"][sel] - run["gt_y"][sel])
        e2 = np.hypot(run["x"][sel] - run["gt_x"][sel], run["y"][sel] - run["gt_y"][sel])
        ax.set_title(f"{deck}: {sel.sum()} frames; stage 1 mean {np.nanmean(e1):.2f} m, "
                     f"stage 2 mean {np.nanmean(e2):.2f} m; wrong deck {np.mean(_deck_of(run['y'][sel], offsets) != k):.0%}")
        ax.set_xlabel("x (m)")
        ax.set_ylabel(f"y (m, deck-local; ship frame y = local {offsets[k]:+.0f})")
        if m.any():   # frame the deck's surveyed area
            lo, hi = map_xy[m].min(0), map_xy[m].max(0)
            ax.set_xlim(lo[0] - 3, hi[0] + 3)
            ax.set_ylim(lo[1] - offsets[k] - 3, hi[1] - offsets[k] + 3)
        ax.set_aspect("equal", adjustable="box")
        ax.legend(loc="best", fontsize=7)
        path = out / f"floorplan_{deck}.png"
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    return written


def _table(eval_report: dict) -> str:
    # extrap / p_init: one step on stage 2's track; "own track": each baseline walking the
    # loop on its own estimates (closed-loop and separate-run only)
    rows = ["| deck | n | R@1 | R@5 | Stage1 mean | Stage2 mean | Stage1 p90 | Stage2 p90 | "
            "extrap mean | p_init mean | own-track extrap | own-track p_init | "
            "own-track reference |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    decks = dict(eval_report.get("decks", {}))
    decks["mean"] = eval_report.get("mean_over_decks", {})
    for deck, e in decks.items():
        g = lambda k, d=3: "–" if e.get(k) is None else f"{e[k]:.{d}f}"
        rows.append(f"| {deck} | {e.get('n', '')} | {g('r1', 1)} | {g('r5', 1)} | "
                    f"{g('stage1_mean')} | {g('stage2_mean')} | {g('stage1_p90')} | "
                    f"{g('stage2_p90')} | {g('extrap_mean')} | {g('pinit_mean')} | "
                    f"{g('own_extrap_mean')} | {g('own_pinit_mean')} | {g('own_ref_mean')} |")
    return "\n".join(rows)


def write_report(out: Path, vessel: Path, times: dict, skipped: list, wall_s: float) -> dict:
    evals = {p: _load(out / f"eval-{p}.json") for p in ("xhz", "closed-loop", "separate-run")}
    run, run_max = _load(out / "run.json") or {}, _load(out / "run-max.json") or {}
    serial_rx, export = _load(out / "serial.json") or {}, _load(out / "export.json") or {}
    sim = _load(out / "sim.json") or {}
    latency = {"threads": run.get("threads"), "stages_5hz": run.get("stages"),
               "e2e_p50_ms": run.get("e2e_p50_ms"),
               "e2e_p99_ms": run.get("e2e_p99_ms"), "max_speed_fps": run_max.get("throughput_fps"),
               "max_speed_e2e_p50_ms": run_max.get("e2e_p50_ms"),
               "peak_rss_mb": max(run.get("peak_rss_mb") or 0, run_max.get("peak_rss_mb") or 0)}
    serial = {"frames_sent": (run.get("serial") or {}).get("frames_sent"),
              "frames_received": serial_rx.get("frames_received"),
              "pose_frames_received": (serial_rx.get("by_type") or {}).get("pose"),
              "crc_errors": serial_rx.get("crc_errors")}
    target_rows = targets.check(evals)
    # the eval files keep their per-query errors; the summary does not repeat them
    report = {"eval": {p: e and {k: v for k, v in e.items() if k != "per_query"}
                       for p, e in evals.items()},
              "targets": target_rows, "latency": latency, "serial": serial,
              "replay": {"processed": run.get("processed"), "accuracy": run.get("accuracy"),
                         "accuracy_by_status": run.get("accuracy_by_status"),
                         "deck_accuracy": run.get("deck_accuracy"), "status": run.get("status"),
                         "dropped_stale": run.get("dropped_stale")},
              "export": {k: export.get(k) for k in ("precision", "stage2_precision",
                                                    "parity_precision",
                                                    "stage2_int8_mean_change_pct", "times",
                                                    "bundle_bytes")},
              "step_times_s": times, "skipped_steps": skipped, "wall_s": round(wall_s, 1),
              "machine": machine(), "commit": commit(),
              "finished": datetime.date.today().isoformat()}
    figures = []
    if (out / "run.mcap").is_file() and (out / "bundle" / "map.npz").is_file():
        from proteus_edge.core.ship import XHZ_DECKS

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
            lines += [f"## Accuracy, `{protocol}` protocol (metres, recalls %)", "", _table(e), "",
                      metrics.coverage_markdown(e.get("coverage")), ""]
    if target_rows:
        lines += ["## Accuracy targets", "",
                  "The models' targets on this run. The interval resamples the test walk "
                  "(blocks of 10 frames within each deck, paired across protocols and systems): "
                  "where it spans the limit, this walk cannot tell a miss from noise. It does "
                  "not include the spread over training seeds (`bench/stage2_seeds.py`).", "",
                  targets.markdown(target_rows), ""]
    if run:
        acc = run.get("accuracy") or {}
        lines += ["## Edge replay at 5 Hz (int8 bundle, closed loop, from the run log)", "",
                  "| deck | frames | mean error | p90 error |", "|---|---|---|---|"]
        lines += [f"| {d} | {a['frames']} | {a['mean_m']:.3f} | {a['p90_m']:.3f} |"
                  for d, a in acc.items()]
        lines += ["", f"Deck decided correctly on {100 * (run.get('deck_accuracy') or 0):.1f} % "
                      f"of frames; status counts {run.get('status')}; "
                      f"{run.get('dropped_stale')} stale frames dropped.", ""]
        by_status = run.get("accuracy_by_status") or {}
        if by_status:
            lines += ["| status | frames | mean error | p90 error | max error |",
                      "|---|---|---|---|---|"]
            lines += [f"| {st} | {a['frames']} | {a['mean_m']:.3f} | {a['p90_m']:.3f} | "
                      f"{a['max_m']:.3f} |" for st, a in by_status.items()]
            lines += [""]
        threads = run.get("threads", 1)
        lines += [f"## Latency ({threads} thread{'s' if threads > 1 else ''}, int8)", "",
                  "| stage | p50 ms | p99 ms |", "|---|---|---|"]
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


# --- the README's figures block -----------------------------------------------------------------

BLOCK_START = "<!-- demo-figures:start -->"
BLOCK_END = "<!-- demo-figures:end -->"


def machine() -> dict:
    """The CPU the figures were measured on: int8 speed depends on it (VNNI or not)."""
    info = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = set(info.get("flags", "").split())
    return {"cpu": info.get("model name") or platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "vnni": bool(flags & {"avx512_vnni", "avx_vnni"}) if flags else None}


def commit() -> str | None:
    """The short commit of the checkout this code runs from (+ "-dirty" with local changes), or
    None outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        return None
    return head.stdout.strip() + ("-dirty" if dirty else "")


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


def _num(v, fmt: str, unit: str = "") -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) \
        else f"{v:{fmt}}{unit}"


def figures_markdown(report: dict) -> str:
    """The README's figures table from one demo report.json (what `write_report` returns):
    the text between the block's markers. Figures the report lacks show as "–"."""
    m = report.get("machine") or {}
    vnni = {True: ", VNNI", False: ", no VNNI"}.get(m.get("vnni"), "")
    cores = f", {m['cores']} cores" if m.get("cores") else ""
    where = f"{m.get('cpu') or 'an unrecorded CPU'}{cores}{vnni}"
    at = f"`{report['commit']}`" if report.get("commit") else "an unrecorded commit"
    when = f" on {report['finished']}" if report.get("finished") else ""
    wall = _get(report, "wall_s")
    lines = [f"`make demo` at {at}{when} on {where}, "
             f"{_num(wall and wall / 60, '.1f', ' min')} (cached: "
             f"{', '.join(report.get('skipped_steps') or []) or 'nothing'}). Survey test split "
             "unless it says otherwise; errors are means over the decks.", "",
             "| what | figure | in `demo-out/` |", "|---|---|---|"]
    x = _get(report, "eval", "xhz", "mean_over_decks") or {}
    c = _get(report, "eval", "closed-loop") or {}
    s = _get(report, "eval", "separate-run") or {}
    cm, sm = c.get("mean_over_decks") or {}, s.get("mean_over_decks") or {}
    lines.append(f"| retrieval R@1 / R@5 (0.5 m) | {_num(x.get('r1'), '.1f', ' %')} / "
                 f"{_num(x.get('r5'), '.1f', ' %')} | `eval-xhz.json` |")
    lines.append(f"| stage 1 → stage 2, paper protocol (true history) | "
                 f"{_num(x.get('stage1_mean'), '.2f', ' m')} → "
                 f"{_num(x.get('stage2_mean'), '.3f', ' m')} | `eval-xhz.json` |")
    ratio = (cm["stage2_mean"] / x["stage2_mean"]
             if cm.get("stage2_mean") is not None and x.get("stage2_mean") else None)
    lines.append(f"| closed loop (own history): stage 2; the tracker's reference alone; "
                 f"deck right | {_num(cm.get('stage2_mean'), '.3f', ' m')} "
                 f"({_num(ratio, '.2f', '×')} the paper protocol); "
                 f"{_num(cm.get('own_ref_mean'), '.3f', ' m')}; "
                 f"{_num(c.get('deck_right'), '.1f', ' %')} | `eval-closed-loop.json` |")
    lines.append(f"| inspection runs: stage 1 → stage 2; deck right | "
                 f"{_num(sm.get('stage1_mean'), '.1f', ' m')} → "
                 f"{_num(sm.get('stage2_mean'), '.2f', ' m')}; "
                 f"{_num(s.get('deck_right'), '.1f', ' %')} | `eval-separate-run.json` |")
    rows = report.get("targets") or []
    if rows:
        missed = [r["target"] for r in rows if not r.get("met")]
        lines.append(f"| model targets met | {len(rows) - len(missed)} of {len(rows)}"
                     + (f" (missed: {'; '.join(missed)})" if missed else "")
                     + " | `report.md` |")
    rp = report.get("replay") or {}
    status = rp.get("status") or {}
    ok = _get(rp, "accuracy_by_status", "ok") or {}
    ok_err = f" (mean {ok['mean_m']:.2f} m)" if ok.get("mean_m") is not None else ""
    lines.append(f"| edge replay, 5 Hz: frames; ok, coarse, lost; deck right | "
                 f"{_num(rp.get('processed'), 'd')}; {status.get('ok', '–')}{ok_err}, "
                 f"{status.get('coarse', '–')}, {status.get('lost', '–')}; "
                 f"{_num(rp.get('deck_accuracy') and 100 * rp['deck_accuracy'], '.1f', ' %')} "
                 f"| `run.json` |")
    lat = report.get("latency") or {}
    threads = lat.get("threads") or 1
    lines.append(f"| latency p50 / p99 ({threads} thread{'s' * (threads > 1)}); top rate; "
                 f"peak RSS | {_num(lat.get('e2e_p50_ms'), '.1f')} / "
                 f"{_num(lat.get('e2e_p99_ms'), '.1f', ' ms')}; "
                 f"{_num(lat.get('max_speed_fps'), '.1f', ' frames/s')}; "
                 f"{_num(lat.get('peak_rss_mb'), '.0f', ' MB')} | `run.json`, `run-max.json` |")
    ser = report.get("serial") or {}
    lines.append(f"| serial into `listen`: POSE frames received; CRC errors | "
                 f"{_num(ser.get('pose_frames_received'), 'd')} of "
                 f"{_num(ser.get('frames_sent'), 'd')} sent; "
                 f"{_num(ser.get('crc_errors'), 'd')} | `serial.json` |")
    ex = report.get("export") or {}
    par = _get(ex, "parity_precision", "mean_over_decks") or {}
    if ex.get("precision"):
        lines.append(f"| {ex['precision']} against fp32: R@1; stage-2 mean "
                     f"| {_num(par.get('r1_change'), '+.1f', ' points')}; "
                     f"{_num(par.get('stage2_mean_change_pct'), '+.1f', ' %')} (stage 2 "
                     f"{ex.get('stage2_precision') or '–'}) | `export.json` |")
    return "\n".join(lines)


def replace_block(text: str, block: str, where: str = "README") -> str:
    """`text` with the part between the figures markers replaced by `block`."""
    pattern = re.compile(re.escape(BLOCK_START) + r".*?" + re.escape(BLOCK_END), re.S)
    found = pattern.findall(text)
    if len(found) != 1:
        raise UserError(f"{where} must hold one {BLOCK_START} ... {BLOCK_END} block "
                        f"(found {len(found)})")
    return pattern.sub(lambda _: f"{BLOCK_START}\n{block}\n{BLOCK_END}", text)


def update_readme(path: Path, report: dict) -> bool:
    """Rewrite the figures block of the markdown file at `path` from `report`; True when the
    file changed."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path} does not exist")
    old = path.read_text()
    new = replace_block(old, figures_markdown(report), str(path))
    if new != old:
        path.write_text(new)
    return new != old


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m proteus_edge.demo_report",
        description="Rewrite a README's demo-figures block from a demo report.json (for "
                    "maintainers, after `make demo`).")
    p.add_argument("--readme", type=Path, default=Path("README.md"),
                   help="the markdown file holding the block (default README.md)")
    p.add_argument("--report", type=Path, default=Path("demo-out/report.json"),
                   help="the demo's report (default demo-out/report.json)")
    p.add_argument("--commit", help="the commit the demo ran at, when the report has none")
    args = p.parse_args(argv)
    try:
        if not args.report.is_file():
            raise UserError(f"{args.report} does not exist (run `make demo` first)")
        report = json.loads(args.report.read_text())
        if args.commit:
            report["commit"] = args.commit
        if not report.get("machine"):   # a report from before it recorded one
            report["machine"] = machine()
            print("demo_report: the report names no CPU; this machine's is used", file=sys.stderr)
        run = args.report.parent / "run.json"
        if not _get(report, "replay", "accuracy_by_status") and run.is_file():
            report.setdefault("replay", {})["accuracy_by_status"] = \
                json.loads(run.read_text()).get("accuracy_by_status")
        changed = update_readme(args.readme, report)
    except UserError as exc:
        print(f"demo_report: error: {exc}", file=sys.stderr)
        return exc.exit_code
    print(f"{args.readme}: figures block {'rewritten' if changed else 'unchanged'}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Stage 2 and the tracker on several vessels: each generated, trained and evaluated as
`make demo` does it, then the accuracy targets checked on the held-out ones.

    python bench/vessels.py [--seeds 7,1,2,3] [--preset demo] [--epochs N] [--cache DIR]
        [--roles "dev=7;heldout=1,2,3"] [--json PATH]

Every default of stage 2 and of the tracker was chosen on one vessel (the demo's seed), and a
figure measured there need not hold on another vessel of the same size. Each seed is one vessel
(`proteus-edge sim --preset P --seed S`), trained with the demo preset's train arguments
(`--epochs` replaces the preset's stage-2 epochs) and evaluated under the xhz, closed-loop and
separate-run protocols. The steps are the CLI run as subprocesses through the demo's `Steps`,
so a step whose command and code are unchanged is skipped and an interrupted run resumes from
--cache: PRESET-SEED/ per vessel (vessel/, sim.json, the steps' stdout logs, and models-eN/
with the eval reports of N stage-2 epochs) and model/, the frozen-activation cache.

A vessel is for development (defaults are chosen on it) or held out (the targets are read on
it): `--roles dev=A,B;heldout=C,D`. Without --roles the preset's own seed is the development
vessel and every other seed is held out. The summary gives mean, min and max over the vessels
of each role; the targets are PASS when every held-out vessel meets them. Intervals are the
eval reports' 90 % block bootstrap over the test walk (model/targets.py), one vessel at a time
(on a tiny vessel a deck holds one block, so they shrink to the value).
"""
from __future__ import annotations

import argparse
import json
import operator
import sys
import time
from pathlib import Path

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import cpu_info, git_commit, write_json
from proteus_edge.demo import PRESETS, PROTOCOLS, STEP_CODE, Steps
from proteus_edge.model import targets as T

REPO = Path(__file__).resolve().parents[1]
DECKS = ("L0", "L1", "L2", "L3")
ROLES = {"dev": "development", "development": "development",
         "heldout": "held-out", "held-out": "held-out"}
LOOPS = ("closed-loop", "separate-run")     # the protocols walked by the tracker
REF = T.BASELINES["own_ref"]

# (target, figure, comparison, limit): decided on the held-out vessels
TARGETS = (
    ("closed-loop stage-2 mean ≤ 0.5 m", "closed-loop/stage2_mean", "<=", 0.5),
    (f"closed-loop stage-2 mean ≤ {T.CLOSED_LOOP_RATIO:g} × xhz", "closed_xhz_ratio", "<=",
     T.CLOSED_LOOP_RATIO),
    ("closed-loop: stage 2 below the tracker's reference (interval < 0)",
     "closed-loop/stage2_minus_ref_hi", "<", 0.0),
    ("separate-run: stage 2 below the tracker's reference (interval < 0)",
     "separate-run/stage2_minus_ref_hi", "<", 0.0),
    ("closed-loop deck right ≥ 99 %", "closed-loop/deck_right_pct", ">=", 99.0),
    ("separate-run deck right ≥ 95 %", "separate-run/deck_right_pct", ">=", 95.0),
    ("separate-run stage-2 mean ≤ 3 m", "separate-run/stage2_mean", "<=", 3.0),
    ("closed-loop: every ok frame within 1 m", "closed-loop/ok_max_m", "<=", 1.0),
    ("separate-run: every ok frame within 1 m", "separate-run/ok_max_m", "<=", 1.0),
    ("closed-loop: no wrong-deck frame sent ok", "closed-loop/ok_wrong_deck", "<=", 0),
    ("separate-run: no wrong-deck frame sent ok", "separate-run/ok_wrong_deck", "<=", 0),
)
COMPARE = {"<=": operator.le, "<": operator.lt, ">=": operator.ge}


# ------------------------------------------------------------------------ arguments
def parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds {text!r}: give comma-separated integers, e.g. 7,1,2") from None
    if not seeds:
        raise UserError("--seeds: give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {text!r} names a seed twice")
    return seeds


def parse_roles(text: str | None, seeds: list[int], preset_seed: int) -> dict[int, str]:
    """{seed: "development" | "held-out"} from `dev=A,B;heldout=C,D`; without it the preset's
    own seed is development and the others are held out."""
    if text is None:
        return {s: "development" if s == preset_seed else "held-out" for s in seeds}
    roles: dict[int, str] = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, sep, values = part.partition("=")
        if not sep or name.strip() not in ROLES:
            raise UserError(f"--roles {part!r}: write ROLE=SEED[,SEED…] with ROLE dev or heldout")
        for seed in parse_seeds(values):
            if seed in roles:
                raise UserError(f"--roles gives seed {seed} two roles")
            roles[seed] = ROLES[name.strip()]
    if set(roles) != set(seeds):
        missing, extra = set(seeds) - set(roles), set(roles) - set(seeds)
        raise UserError("--roles must give every seed of --seeds one role"
                        + (f"; no role for {sorted(missing)}" if missing else "")
                        + (f"; not in --seeds: {sorted(extra)}" if extra else ""))
    return roles


def train_args(preset: dict, epochs: int | None) -> list[str]:
    """The preset's train arguments, with `epochs` as the stage-2 epochs when given."""
    args = list(preset["train"])
    if epochs is None:
        return args
    if "--epochs" in args:
        i = args.index("--epochs")
        return args[:i] + ["--epochs", str(epochs)] + args[i + 2:]
    return args + ["--epochs", str(epochs)]


# ------------------------------------------------------------------------ one vessel
def run_vessel(preset_name: str, seed: int, role: str, cache: Path, epochs: int | None) -> dict:
    """Generate, train and evaluate one vessel (cached steps); returns its paths and times."""
    preset = PRESETS[preset_name]
    train = train_args(preset, epochs)
    root = cache / f"{preset_name}-{seed}"
    # one models folder per stage-2 schedule: the eval commands name it, so models trained
    # with other epochs never pass for these, and both stay cached
    n = train[train.index("--epochs") + 1] if "--epochs" in train else None
    vessel, models = root / "vessel", root / ("models" if n is None else f"models-e{n}")
    root.mkdir(parents=True, exist_ok=True)
    steps = Steps(root)
    evals = {p: models / f"eval-{p}.json" for p in PROTOCOLS}
    plan = [("sim", steps.cli("sim", "--preset", preset_name, "--seed", seed, "--out", vessel,
                              "--json", root / "sim.json", *preset["sim"]),
             [vessel / "report.json", root / "sim.json"], root, STEP_CODE["sim"]),
            ("train", steps.cli("train", "--data", vessel, "--out", models, "--cache",
                                cache / "model", "--json", models / "train_report.json", *train),
             [models / "stage1.json", models / "stage2.json"], models, STEP_CODE["train"])]
    plan += [(f"eval-{p}", steps.cli("eval", "--data", vessel, "--models", models, "--protocol",
                                     p, "--cache", cache / "model", "--json", evals[p]),
              [evals[p]], models, STEP_CODE["eval"]) for p in PROTOCOLS]
    for name, cmd, outputs, stamps, code in plan:
        # the eval CLI prints its tables to stdout: into a log, so the bench's lines stay readable
        with open(root / f"{name}.log", "a") as log:
            steps.run(name, cmd, outputs, stamp_dir=stamps, code=code, stdout=log)
        took = "cached, skipped" if name in steps.skipped else f"{steps.times[name]:.1f} s"
        print(f"vessel {seed} ({role}) {name}: {took}", flush=True)
    sim = json.loads((root / "sim.json").read_text())
    return {"seed": seed, "role": role, "dir": str(root), "models": str(models),
            "eval_json": {p: str(path) for p, path in evals.items()},
            "step_times_s": steps.times, "skipped_steps": steps.skipped,
            "difficulty": sim.get("difficulty")}


def vessel_figures(evals: dict) -> dict:
    """The bench's figures of one vessel from its eval reports ({protocol: report}), flat
    `protocol/[deck/]name` keys; None where a report does not give the figure."""
    f: dict = {}
    for p in PROTOCOLS:
        e = evals[p]
        m = e["mean_over_decks"]
        f[f"{p}/frames"] = m.get("n")
        f[f"{p}/stage2_mean"], f[f"{p}/stage2_p90"] = m.get("stage2_mean"), m.get("stage2_p90")
        for d in DECKS:
            deck = e["decks"].get(d, {})
            f[f"{p}/{d}/stage2_mean"] = deck.get("stage2_mean")
            f[f"{p}/{d}/stage2_p90"] = deck.get("stage2_p90")
    rows = {r["target"]: r for r in T.check(evals)}
    for key, row in (("closed_xhz_ratio", rows.get("closed-loop stage-2 mean / xhz stage-2 mean")),
                     *((f"{p}/stage2_minus_ref", rows.get(f"{p}: stage 2 − {REF}"))
                       for p in LOOPS)):
        iv = (row or {}).get("interval") or (None, None)
        f[key], f[f"{key}_lo"], f[f"{key}_hi"] = (row or {}).get("value"), iv[0], iv[1]
    for p in LOOPS:
        e = evals[p]
        f[f"{p}/deck_right_pct"] = e.get("deck_right")
        f[f"{p}/wrong_deck_frames"] = e.get("n_wrong_deck")
        ok = e.get("status_ok") or {}
        f[f"{p}/ok_frames"], f[f"{p}/ok_share"] = ok.get("n"), ok.get("share")
        f[f"{p}/ok_mean_m"], f[f"{p}/ok_max_m"] = ok.get("mean_m"), ok.get("max_m")
        f[f"{p}/ok_wrong_deck"] = ok.get("n_wrong_deck")
    return f


def check_targets(figures: dict) -> list[dict]:
    """Every target on one vessel's figures: value, met, and a note where it is not measured."""
    out = []
    for name, key, cmp, limit in TARGETS:
        value, note = figures.get(key), None
        if value is None:
            # a worst "ok" error without any frame sent ok: nothing was sent wrongly
            none_sent = key.endswith("/ok_max_m") and figures.get(
                key.replace("/ok_max_m", "/ok_frames")) == 0
            met, note = none_sent, "no frame sent ok" if none_sent else "not measured"
        else:
            met = bool(COMPARE[cmp](value, limit))
        out.append({"target": name, "figure": key, "limit": limit, "comparison": cmp,
                    "value": value, "met": met, "note": note})
    return out


# ------------------------------------------------------------------------ over vessels
def spread(values: list) -> dict | None:
    v = [x for x in values if x is not None]
    if not v:
        return None
    return {"mean": sum(v) / len(v), "min": min(v), "max": max(v), "n": len(v)}


def summarize(vessels: list[dict]) -> dict:
    """Mean/min/max of every figure per role and over all vessels, and the targets decided on
    the held-out vessels. Each vessel: {"seed", "role", "figures": vessel_figures(...)}."""
    groups = {"development": [], "held-out": []}
    for v in vessels:
        groups[v["role"]].append(v)
    keys = list(dict.fromkeys(k for v in vessels for k in v["figures"]))
    spreads = lambda vs: {k: spread([v["figures"].get(k) for v in vs]) for k in keys}
    by_role = {role: {"seeds": [v["seed"] for v in vs], "figures": spreads(vs)}
               for role, vs in groups.items() if vs}
    held = groups["held-out"]
    checked = {v["seed"]: check_targets(v["figures"]) for v in held}
    rows = []
    for i, (name, key, cmp, limit) in enumerate(TARGETS):
        per = {seed: c[i] for seed, c in checked.items()}
        values = [r["value"] for r in per.values() if r["value"] is not None]
        worst = (min if cmp == ">=" else max)(values) if values else None
        rows.append({"target": name, "figure": key, "comparison": cmp, "limit": limit,
                     "verdict": None if not held else
                     "PASS" if all(r["met"] for r in per.values()) else "FAIL",
                     "worst": worst, "failed": [s for s, r in per.items() if not r["met"]],
                     "vessels": {s: {"value": r["value"], "met": r["met"], "note": r["note"]}
                                 for s, r in per.items()}})
    return {"by_role": by_role, "all": {"seeds": [v["seed"] for v in vessels],
                                        "figures": spreads(vessels)},
            "targets_on": [v["seed"] for v in held], "targets": rows}


# ------------------------------------------------------------------------ tables
def _f(v, digits: int = 3, unit: str = "") -> str:
    return "–" if v is None else f"{v:.{digits}f}{unit}"


def _iv(f: dict, key: str) -> str:
    if f.get(key) is None:
        return "–"
    lo, hi = f.get(f"{key}_lo"), f.get(f"{key}_hi")
    return f"{f[key]:+.3f} [{_f(lo)}, {_f(hi)}]" if lo is not None else f"{f[key]:+.3f}"


def print_tables(vessels: list[dict], summary: dict, console) -> None:
    from rich.table import Table

    t = Table(title="Accuracy per vessel (metres; stage 2 mean over decks, p90 in brackets; "
                    "stage 2 − the tracker's reference with its 90 % interval)")
    for col in ("seed", "role", "xhz", "closed loop", "closed/xhz", "closed: s2 − ref",
                "separate run", "separate: s2 − ref"):
        t.add_column(col, justify="left" if col in ("role",) else "right")
    for v in vessels:
        f = v["figures"]
        t.add_row(str(v["seed"]), v["role"],
                  f"{_f(f['xhz/stage2_mean'])} ({_f(f['xhz/stage2_p90'], 2)})",
                  f"{_f(f['closed-loop/stage2_mean'])} ({_f(f['closed-loop/stage2_p90'], 2)})",
                  f"{_f(f['closed_xhz_ratio'], 2)} [{_f(f['closed_xhz_ratio_lo'], 2)}, "
                  f"{_f(f['closed_xhz_ratio_hi'], 2)}]",
                  _iv(f, "closed-loop/stage2_minus_ref"),
                  f"{_f(f['separate-run/stage2_mean'])} ({_f(f['separate-run/stage2_p90'], 2)})",
                  _iv(f, "separate-run/stage2_minus_ref"))
    console.print(t)

    t = Table(title="Decks and frames sent \"ok\" per vessel (closed loop | separate run)")
    for col in ("seed", "role", "deck right %", "wrong-deck frames", "ok share %",
                "ok mean / worst m", "wrong-deck ok"):
        t.add_column(col, justify="left" if col == "role" else "right")
    for v in vessels:
        f = v["figures"]
        both = lambda fmt: " | ".join(fmt(p) for p in LOOPS)
        t.add_row(str(v["seed"]), v["role"],
                  both(lambda p: _f(f[f"{p}/deck_right_pct"], 2)),
                  both(lambda p: f"{f[f'{p}/wrong_deck_frames']}/{f[f'{p}/frames']}"),
                  both(lambda p: _f(None if f[f"{p}/ok_share"] is None
                                    else 100 * f[f"{p}/ok_share"], 1)),
                  both(lambda p: f"{_f(f[f'{p}/ok_mean_m'], 2)} / {_f(f[f'{p}/ok_max_m'], 2)}"),
                  both(lambda p: str(f[f"{p}/ok_wrong_deck"])))
    console.print(t)

    t = Table(title="Stage 2 per deck: mean / p90 (metres)")
    for col in ("seed", "protocol", *DECKS):
        t.add_column(col, justify="right")
    for v in vessels:
        f = v["figures"]
        for p in PROTOCOLS:
            t.add_row(str(v["seed"]), p, *(f"{_f(f[f'{p}/{d}/stage2_mean'], 2)} / "
                                           f"{_f(f[f'{p}/{d}/stage2_p90'], 2)}" for d in DECKS))
    console.print(t)

    shown = (("xhz stage-2 mean", "xhz/stage2_mean"),
             ("closed-loop stage-2 mean", "closed-loop/stage2_mean"),
             ("closed-loop stage-2 p90", "closed-loop/stage2_p90"),
             ("closed/xhz", "closed_xhz_ratio"),
             ("closed-loop: s2 − ref", "closed-loop/stage2_minus_ref"),
             ("separate-run stage-2 mean", "separate-run/stage2_mean"),
             ("separate-run stage-2 p90", "separate-run/stage2_p90"),
             ("separate-run: s2 − ref", "separate-run/stage2_minus_ref"),
             ("closed-loop deck right %", "closed-loop/deck_right_pct"),
             ("separate-run deck right %", "separate-run/deck_right_pct"),
             ("closed-loop wrong-deck frames", "closed-loop/wrong_deck_frames"),
             ("separate-run wrong-deck frames", "separate-run/wrong_deck_frames"),
             ("separate-run ok share (fraction)", "separate-run/ok_share"),
             ("separate-run ok mean m", "separate-run/ok_mean_m"),
             ("separate-run ok worst m", "separate-run/ok_max_m"))
    t = Table(title="Over vessels: mean [min, max]")
    t.add_column("figure")
    groups = list(summary["by_role"].items())
    for role, g in groups:
        t.add_column(f"{role} ({', '.join(map(str, g['seeds']))})", justify="right")
    for label, key in shown:
        cell = lambda s: "–" if s is None else f"{s['mean']:.3f} [{s['min']:.3f}, {s['max']:.3f}]"
        t.add_row(label, *(cell(g["figures"].get(key)) for _, g in groups))
    console.print(t)

    if not summary["targets_on"]:
        console.print("No held-out vessel (--roles): the targets are not checked.")
        return
    t = Table(title=f"Targets on the held-out vessels ({', '.join(map(str, summary['targets_on']))})")
    for col in ("target", "per vessel", "verdict"):
        t.add_column(col)
    for r in summary["targets"]:
        cells = ", ".join(f"{s}: {_f(x['value'], 3) if x['value'] is not None else x['note']}"
                          f"{'' if x['met'] else ' ✗'}" for s, x in r["vessels"].items())
        t.add_row(r["target"], cells, r["verdict"])
    console.print(t)


# ------------------------------------------------------------------------ main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="7,1,2,3", help="comma-separated vessel seeds")
    ap.add_argument("--preset", default="demo", choices=sorted(PRESETS))
    ap.add_argument("--epochs", type=int, help="stage-2 epochs (default: the preset's)")
    ap.add_argument("--cache", type=Path, default=REPO / ".cache" / "vessels",
                    help="where vessels, models and eval reports are kept between runs")
    ap.add_argument("--roles", help="dev=SEED,…;heldout=SEED,… (default: the preset's seed "
                                    "is development, the others held out)")
    ap.add_argument("--json", type=Path, help="write every figure and verdict here")
    args = ap.parse_args(argv)
    try:
        return run(args)
    except UserError as exc:
        print(f"vessels: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("vessels: interrupted (a re-run resumes from --cache)", file=sys.stderr)
        return 130


def run(args) -> int:
    from rich.console import Console

    t0 = time.monotonic()
    if args.epochs is not None and args.epochs < 1:
        raise UserError("--epochs must be at least 1")
    seeds = parse_seeds(args.seeds)
    roles = parse_roles(args.roles, seeds, PRESETS[args.preset]["seed"])
    cpu, commit = cpu_info(), git_commit()
    # no markup: the tables' brackets are intervals
    console = Console(width=None if sys.stdout.isatty() else 200, markup=False, emoji=False)
    print(f"CPU: {cpu['model']} ({cpu['cores']} cores; avx2 {'yes' if cpu['avx2'] else 'no'}, "
          f"avx512_vnni {'yes' if cpu['avx512_vnni'] else 'no'}); commit "
          f"{commit['commit'] or 'unknown'}{' (with uncommitted changes)' if commit['dirty'] else ''}",
          flush=True)
    args.cache.mkdir(parents=True, exist_ok=True)
    vessels = []
    for seed in seeds:
        v = run_vessel(args.preset, seed, roles[seed], args.cache, args.epochs)
        evals = {p: json.loads(Path(path).read_text()) for p, path in v["eval_json"].items()}
        v["figures"] = vessel_figures(evals)
        v["targets"] = check_targets(v["figures"])
        vessels.append(v)
    summary = summarize(vessels)
    wall = round(time.monotonic() - t0, 1)
    print_tables(vessels, summary, console)
    for r in summary["targets"]:
        if r["verdict"]:
            print(f"{r['verdict']}  {r['target']}" + (f" (missed on {', '.join(map(str, r['failed']))})"
                                                      if r["failed"] else ""))
    print(f"{len(vessels)} vessels ({args.preset}) in {wall:.0f} s; CPU {cpu['model']}; "
          f"commit {(commit['commit'] or 'unknown')[:12]}")
    write_json(args.json, {"preset": args.preset, "seeds": seeds,
                           "roles": {str(s): r for s, r in roles.items()},
                           "train_args": train_args(PRESETS[args.preset], args.epochs),
                           "cache": str(args.cache), "cpu": cpu, **commit,
                           "python": sys.version.split()[0], "wall_s": wall,
                           "targets": [{"target": n, "figure": k, "comparison": c, "limit": lim}
                                       for n, k, c, lim in TARGETS],
                           "vessels": vessels, "summary": summary})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`proteus-edge demo` (what `make demo` runs): the whole job on the built-in sample vessel.

    sim ─► train ─► eval (xhz, closed-loop, separate-run) ─► export int8, signed with a demo
    key ─► trust that key in a local robot root and flash into it ─► run the edge runtime on an
    inspection recording at 5 Hz, serial into `listen` over a pseudo-terminal pair, and once as
    fast as possible ─► report.md, report.json, floor plans

Every step is the user-facing command run as a subprocess, so the demo exercises exactly what a
user types. Steps whose outputs exist for the same inputs are skipped (a stamp file records the
command line and a fingerprint of the code the step runs), so a second run reuses the cache and a
code change re-runs what it affects.
"""
from __future__ import annotations

import ast
import hashlib
import importlib.util
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json

PRESETS = {
    # The sample vessel of the README. Stage 2 for 3 epochs: the default 12 take several times
    # longer and fit the paper's true-history protocol better, not the closed loop; int8 at
    # the export defaults stays inside their tolerances here (docs/experiments.md).
    "demo": {"seed": 7, "sim": [], "train": ["--epochs", "3"], "export": [],
             "run_speed": "1"},
    # A few minutes end to end, for the slow end-to-end test.
    "tiny": {"seed": 0, "sim": [],
             "train": ["--input-size", "128", "--s1-epochs", "1", "--s1-anchors", "200",
                       "--epochs", "4"],
             # About 35 test queries: one int8 top-1 that flips to a look-alike 50 m away
             # moves the stage-2 mean by tens of percent, so its default tolerance is below
             # what this vessel can measure (docs/experiments.md, "int8"); R@1 keeps the
             # default, the paired test reads one flipped query as noise.
             "export": ["--calib-images", "64", "--tol-stage2", "50"],
             "run_speed": "4"},
}
PROTOCOLS = ("xhz", "closed-loop", "separate-run")


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the whole job on the built-in sample vessel",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="demo", choices=sorted(PRESETS))
    p.add_argument("--out", type=Path, default=Path("demo-out"))
    p.add_argument("--cache", type=Path, default=Path(".cache"),
                   help="where the vessel and the trained models are kept between runs")
    p.add_argument("--json", help="write the demo report (also demo-out/report.json) to PATH")
    p.add_argument("--readme", type=Path, metavar="PATH",
                   help="also rewrite the demo-figures block of this markdown file (README.md) "
                        "from the run's report (for maintainers; off by default)")
    p.set_defaults(func=run_demo)


class Steps:
    """Runs commands as subprocesses, skipping those whose stamp matches, timing each."""

    def __init__(self, out: Path):
        self.out = out
        self.times: dict[str, float] = {}
        self.skipped: list[str] = []

    def cli(self, *args) -> list[str]:
        return [sys.executable, "-m", "proteus_edge", *map(str, args)]

    def run(self, name: str, cmd: list[str], outputs: list[Path], stamp_dir: Path | None = None,
            code: tuple[str, ...] = (), **popen) -> None:
        stamp = (stamp_dir or self.out) / f".stamp-{name}.json"
        key = {"cmd": cmd[2:]}
        if code:
            key["code"] = code_fingerprint(code)
        # A step without outputs to reuse (flash, the edge runs) always runs.
        if outputs and all(p.exists() for p in outputs) and stamp.is_file() \
                and json.loads(stamp.read_text()) == key:
            self.skipped.append(name)
            print(f"== {name}: up to date, skipped", file=sys.stderr)
            return
        print(f"== {name}: {' '.join(map(str, cmd[2:]))}", file=sys.stderr)
        t = time.monotonic()
        proc = subprocess.run(cmd, **popen)
        self.times[name] = round(time.monotonic() - t, 2)
        if proc.returncode != 0:
            raise UserError(f"step {name!r} failed (exit {proc.returncode}): "
                            f"{' '.join(map(str, cmd[2:]))}")
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps(key))


# The module of each cached step's subcommand (its options and defaults). Its fingerprint covers
# that module and every project module it imports, directly or not: cached results do not outlive
# the code that made them, and a change the step never imports (the edge runtime, for a vessel's
# render) re-runs nothing. Training walks the device's tracker (core/tracker.py: rollouts,
# closed-loop epoch selection), so a tracker change re-trains.
STEP_CODE = {"sim": ("proteus_edge.sim.cli",), "train": ("proteus_edge.model.cli",),
             "eval": ("proteus_edge.model.cli",), "export": ("proteus_edge.export.cli",)}


def module_path(name: str) -> Path | None:
    """The source file of module `name` (a package's __init__.py), found without importing
    it or its package; None when `name` is not a module (a class, a function, another
    distribution's module)."""
    parts = name.split(".")
    if not all(part.isidentifier() for part in parts):
        return None
    try:
        spec = importlib.util.find_spec(".".join(parts[:2]))
    except (ImportError, ValueError):
        return None
    if spec is None or spec.origin is None:
        return None
    if not spec.submodule_search_locations:             # a plain module
        return Path(spec.origin) if len(parts) <= 2 else None
    base = Path(next(iter(spec.submodule_search_locations))).joinpath(*parts[2:])
    for path in (base / "__init__.py", base.with_suffix(".py")):
        if path.is_file():
            return path
    return None


def import_closure(entries, root: str = "proteus_edge") -> dict[str, Path]:
    """{module: source file} of the `entries` and every module of package `root` they import:
    import statements anywhere in a module (a lazy one inside a function counts), the packages
    above each module, and module names in string constants (registries import by name)."""
    found: dict[str, Path] = {}
    todo = list(entries)
    while todo:
        name = todo.pop()
        if name in found or not (name == root or name.startswith(root + ".")):
            continue
        path = module_path(name)
        if path is None:
            continue
        found[name] = path
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        package = parts if path.name == "__init__.py" else parts[:-1]
        for node in ast.walk(ast.parse(path.read_bytes(), filename=str(path))):
            if isinstance(node, ast.Import):
                todo += [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = package[:len(package) - node.level + 1] if node.level else []
                module = ".".join(base + ([node.module] if node.module else []))
                todo += [module] + [f"{module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                todo.append(node.value)
    return found


def code_fingerprint(entries, root: str = "proteus_edge") -> str:
    """sha256 over the sources of the `entries` modules' import closure (module names and
    bytes), 16 hex digits."""
    h = hashlib.sha256()
    for name, path in sorted(import_closure(entries, root).items()):
        h.update(name.encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def run_demo(args) -> int:
    from proteus_edge.demo_report import replace_block, update_readme, write_report
    from proteus_edge.core.nullmodem import NullModem

    if args.readme is not None:   # a file without the block fails now, not after the run
        if not args.readme.is_file():
            raise UserError(f"--readme {args.readme} does not exist")
        replace_block(args.readme.read_text(), "", str(args.readme))
    t0 = time.monotonic()
    preset = PRESETS[args.preset]
    out, cache = args.out, args.cache
    out.mkdir(parents=True, exist_ok=True)
    vessel = cache / f"vessel-{args.preset}-{preset['seed']}"
    models = cache / f"models-{args.preset}-{preset['seed']}"
    steps = Steps(out)

    steps.run("sim", steps.cli("sim", "--preset", args.preset, "--seed", preset["seed"],
                               "--out", vessel, "--json", out / "sim.json", *preset["sim"]),
              [vessel / "report.json", out / "sim.json"], stamp_dir=cache, code=STEP_CODE["sim"])
    steps.run("train", steps.cli("train", "--data", vessel, "--out", models, "--cache",
                                 cache / "model", "--json", models / "train_report.json",
                                 *preset["train"]),
              [models / "stage1.json", models / "stage2.json"], stamp_dir=cache,
              code=STEP_CODE["train"])
    if (out / "train.json").resolve() != (models / "train_report.json").resolve():
        shutil.copyfile(models / "train_report.json", out / "train.json")
    for protocol in PROTOCOLS:
        steps.run(f"eval-{protocol}",
                  steps.cli("eval", "--data", vessel, "--models", models, "--protocol", protocol,
                            "--cache", cache / "model", "--json", out / f"eval-{protocol}.json"),
                  [out / f"eval-{protocol}.json"], code=STEP_CODE["eval"])
    bundle = out / "bundle"
    key = out / "demo-key" / "demo"      # the demo's signing key: export signs, the robot trusts
    if not key.is_file():
        steps.run("keygen", steps.cli("keygen", key), [])
    steps.run("export", steps.cli("export", "--models", models, "--data", vessel, "--out", bundle,
                                  "--sign", key, "--json", out / "export.json", *preset["export"]),
              [bundle / "manifest.json", out / "export.json"], code=STEP_CODE["export"])
    root = out / "robot"
    trusted = root / "etc" / "proteus-edge" / "trusted"
    steps.run("trust", steps.cli("trust", "add", f"{key}.pub", "--root", root), [])
    steps.run("flash", steps.cli("flash", bundle, "--root", root, "--json", out / "flash.json"),
              [])   # flashing an installed release re-verifies it and is quick

    recordings = sorted((vessel / "recordings").glob("inspect_*.mcap"))
    if not recordings:
        raise UserError(f"{vessel}/recordings has no inspection run recording")
    replay = out / "replay.mcap"
    shutil.copyfile(recordings[0], replay)
    current = root / "opt" / "proteus-edge" / "current"

    # 5 Hz run with the serial feed going into `listen` through a null-modem pty pair.
    with NullModem() as cable:
        with open(out / "serial-capture.jsonl", "w") as capture:
            listen = subprocess.Popen(
                steps.cli("listen", "--serial", cable.paths[1], "--jsonl",
                          "--json", out / "serial.json"), stdout=capture, stderr=subprocess.DEVNULL)
            time.sleep(1.0)   # listen has its port open before the first frame
            try:
                steps.run("run-5hz", steps.cli("run", "--bundle", current, "--trust-dir",
                                               trusted, "--source", replay,
                                               "--log", out / "run.mcap", "--serial",
                                               cable.paths[0], "--rate", 5, "--speed",
                                               preset["run_speed"], "--json", out / "run.json"), [])
            finally:
                time.sleep(0.5)                      # the last frames cross the cable
                listen.send_signal(signal.SIGTERM)   # listen writes its report and exits
                try:
                    listen.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    listen.kill()
                    listen.wait()
    steps.run("run-max", steps.cli("run", "--bundle", current, "--trust-dir", trusted,
                                   "--source", replay, "--log",
                                   out / "run-max.mcap", "--speed", "max", "--rate", 1000,
                                   "--json", out / "run-max.json"), [])
    report = write_report(out, vessel, steps.times, steps.skipped,
                          wall_s=time.monotonic() - t0)
    write_json(args.json, report)
    if args.readme is not None:
        update_readme(args.readme, report)
    print(f"demo finished in {time.monotonic() - t0:.0f} s: {out / 'report.md'}")
    return 0

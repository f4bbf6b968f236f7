"""A fault campaign: each fault run against the real parts, in temporary folders.

    python bench/faults.py [--json PATH] [--only NAME[,NAME]] [--camera-gap S]

Every fault is a function returning one row: `survived` (the process alive or the run
completed as designed, or the right release current), `frames_lost`, `log_seconds_lost`
(where a log is involved: from the last message in the log to the kill), `refused_with` (the
one-line message a bad input must be refused with) and `ok` (it met its target). Targets:
every fault survived, at most 1 s of log lost, never a wrong release current. Flashes run on
a robot root with a trust store; runs use the tiny bundle of tests/edge/edge_testkit.py (two
small ONNX graphs on ONNX Runtime), serial feeds a real pseudo-terminal, logs real MCAP files.
Exit status 0 when every fault met its target, 1 otherwise.
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import os
import select
import signal
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "edge"))   # the test kit's builders and fakes

import numpy as np  # noqa: E402

from edge_testkit import (PtyReader, build_bundle, jpeg, pano_image, truth_xy,  # noqa: E402
                          write_recording)
from proteus_edge.core.bundle import (TrustStore, generate_keypair, load_bundle,  # noqa: E402
                                      pack_bundle, sign_bundle)
from proteus_edge.core.errors import UserError  # noqa: E402
from proteus_edge.core.report import cpu_info, git_commit  # noqa: E402
from proteus_edge.deploy.flash import PHASES, Layout, boot_check, flash  # noqa: E402
from proteus_edge.deploy.trust import add_key  # noqa: E402
from proteus_edge.firmware_bridge import protocol  # noqa: E402

N = 12                      # panoramas in the tiny bundle's map
RATE = 5.0                  # the loop's rate in the runs, Hz
LOG_TARGET_S = 1.0
ENV = dict(os.environ, PROTEUS_NO_PROGRESS="1")


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_bundle(path: Path, tag: str, release: int = 1, key: Path | None = None) -> Path:
    """The deploy tests' bundle (files, not models): tests/deploy/conftest.py make_bundle."""
    conftest = _load("deploy_conftest", REPO / "tests" / "deploy" / "conftest.py")
    return conftest.make_bundle(path, tag, release=release, key=key)


def row(name: str, survived: bool, ok: bool | None = None, frames_lost: int | None = None,
        log_seconds_lost: float | None = None, refused_with: str | None = None,
        detail: str = "") -> dict:
    return {"fault": name, "survived": bool(survived), "frames_lost": frames_lost,
            "log_seconds_lost": log_seconds_lost, "refused_with": refused_with,
            "ok": bool(survived if ok is None else ok), "detail": detail}


# ------------------------------------------------------------------ a robot with a trust store
class Robot:
    """A robot root that trusts the fleet key, with release `old` (number `release`) current."""

    def __init__(self, work: Path, release: int = 1):
        self.work = work
        self.key, pub = generate_keypair(work / "keys" / "fleet")
        self.root = work / "robot"
        add_key(self.root, pub)
        self.layout = Layout(self.root)
        self.old = flash(self.bundle("old", release), self.root, health_check=None,
                         systemctl=None)["release"]

    def bundle(self, tag: str, release: int = 2, signed: bool = True) -> Path:
        return make_bundle(self.work / f"bundle-{tag}", tag, release,
                           self.key if signed else None)

    def current_tag(self) -> str | None:
        """The tag of the release `current` points at, verified against the store (None when
        it does not verify)."""
        try:
            return load_bundle(self.layout.current, TrustStore.under(self.root)).manifest["tag"]
        except UserError:
            return None

    def refuses(self, name: str, bundle: Path, expect: str) -> dict:
        """Flash `bundle`: refused with a line containing `expect`, `old` still current."""
        try:
            flash(bundle, self.root, health_check=None, systemctl=None)
            message = None
        except UserError as exc:
            message = str(exc).replace(f"{self.work}/", "")     # the temporary folder
        current = self.current_tag()
        refused = message is not None and expect in message and "\n" not in message
        return row(name, survived=current == "old", ok=refused and current == "old",
                   refused_with=message, detail=f"current {current}")


def fault_tampered(work: Path, opts) -> dict:
    robot = Robot(work)
    bundle = robot.bundle("new")
    model = bundle / "stage2.onnx"
    data = bytearray(model.read_bytes())
    data[len(data) // 2] ^= 0x01                  # one byte flipped, the size unchanged
    model.write_bytes(bytes(data))
    return robot.refuses("tampered", bundle, "stage2.onnx")


def fault_unsigned(work: Path, opts) -> dict:
    robot = Robot(work)
    return robot.refuses("unsigned", robot.bundle("new", signed=False), "not signed")


def fault_untrusted_key(work: Path, opts) -> dict:
    robot = Robot(work)
    bundle = robot.bundle("new", signed=False)
    stranger, _ = generate_keypair(work / "keys" / "stranger")
    sign_bundle(bundle, stranger)
    return robot.refuses("untrusted_key", bundle, "trusted")


def fault_downgrade(work: Path, opts) -> dict:
    robot = Robot(work, release=5)
    return robot.refuses("downgrade", robot.bundle("new", release=3), "downgrade")


def fault_symlink(work: Path, opts) -> dict:
    robot = Robot(work)
    bundle = robot.bundle("new")
    (bundle / "extra.onnx").symlink_to("/etc/passwd")
    return robot.refuses("symlink", bundle, "link")


def fault_nested_manifest(work: Path, opts) -> dict:
    robot = Robot(work)
    tar_path = pack_bundle(robot.bundle("new"), work / "new.tar")
    inner = work / "inner-manifest.json"
    inner.write_text('{"format_version": 1}\n')
    with tarfile.open(tar_path, "a") as tar:
        tar.add(inner, arcname="sub/manifest.json")
    return robot.refuses("nested_manifest", tar_path, "nested manifest.json")


# ------------------------------------------------------------------ flash killed / signalled
def _paused_flash(bundle: Path, root: Path, phase: str, *extra) -> subprocess.Popen:
    """`proteus-edge flash` stopped at `phase`: tests/deploy/conftest.py start_paused_flash."""
    conftest = _load("deploy_conftest", REPO / "tests" / "deploy" / "conftest.py")
    return conftest.start_paused_flash(bundle, root, phase, *extra, env=ENV, timeout_s=120)


def fault_kill_flash(work: Path, opts, phase: str) -> dict:
    """SIGKILL at `phase`, then the service's boot check: a verified release, old or new."""
    robot = Robot(work)
    proc = _paused_flash(robot.bundle("new"), robot.root, phase, "--no-health-check")
    proc.kill()
    proc.wait()
    decision = boot_check(robot.layout, TrustStore.under(robot.root))
    current = robot.current_tag()
    # the new release only once its flash committed; before that the old one stays or returns
    right = "new" if phase == "committed" else "old"
    pending = robot.layout.state()["pending"]
    return row(f"kill_flash_{phase}", survived=current in ("old", "new"),
               ok=current == right and pending is None,
               detail=f"current {current}, boot check fallback {decision['fallback']}")


def fault_sighup_health(work: Path, opts) -> dict:
    robot = Robot(work)
    proc = _paused_flash(robot.bundle("new"), robot.root, "health")
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=120)
    last = err.decode(errors="replace").strip().splitlines()[-1:] or [""]
    current = robot.current_tag()
    rolled = proc.returncode == 2 and "rolled back to" in last[0]
    return row("sighup_health", survived=current == "old",
               ok=rolled and current == "old" and robot.layout.state()["pending"] is None,
               refused_with=last[0], detail=f"exit {proc.returncode}, current {current}")


# ------------------------------------------------------------------ runs
_SCENE: dict = {}


def scene(work_root: Path) -> Path:
    """The tiny bundle, built once per campaign."""
    if "bundle" not in _SCENE:
        _SCENE["bundle"] = build_bundle(work_root / "scene-bundle",
                                        [pano_image(i) for i in range(N)],
                                        [truth_xy(i) for i in range(N)], ["L2"] * N)
    return _SCENE["bundle"]


def localizer(work_root: Path):
    if "localizer" not in _SCENE:
        from proteus_edge.edge.localizer import Localizer

        _SCENE["localizer"] = Localizer(load_bundle(scene(work_root), contract=True))
    return _SCENE["localizer"]


def _poses(far_end: PtyReader, t0: float = -math.inf, t1: float = math.inf) -> list:
    return [(m, s) for m, s in zip(list(far_end.received), list(far_end.stamps))
            if isinstance(m, protocol.Pose) and t0 <= s <= t1]


def _max_gap(stamps: list[float]) -> float:
    return max((b - a for a, b in zip(stamps, stamps[1:])), default=math.inf)


def fault_kill_run_log(work: Path, opts) -> dict:
    """SIGKILL of `proteus-edge run --log` mid-run, then `proteus-edge log recover`. The poses
    on the serial line carry the frame times the log stamps its messages with: the log lost
    what the line got after the log's last message, plus the time from that pose to the kill."""
    from mcap.reader import make_reader

    from proteus_edge.core import topics

    rec, log, fixed = work / "rec.mcap", work / "run.mcap", work / "recovered.mcap"
    write_recording(rec, n=40, period_ns=int(1e9 / RATE))       # 8 s at real time
    with PtyReader() as far_end:
        proc = subprocess.Popen([sys.executable, "-m", "proteus_edge", "run", "--bundle",
                                 str(scene(work.parent)), "--source", str(rec), "--log",
                                 str(log), "--serial", far_end.path, "--allow-unsigned"],
                                env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        first = far_end.wait_for(lambda m: isinstance(m, protocol.Pose), 120)
        if first is None:
            proc.kill()
            proc.wait()
            return row("kill_run_log", False, detail="no pose from the run")
        time.sleep(3.3)
        proc.kill()
        t_kill = time.monotonic()
        proc.wait()
        time.sleep(0.2)
    sent = _poses(far_end, t1=t_kill)
    recover = subprocess.run([sys.executable, "-m", "proteus_edge", "log", "recover", str(log),
                              str(fixed)], capture_output=True, text=True, timeout=120, env=ENV)
    if recover.returncode != 0:
        return row("kill_run_log", False, refused_with=recover.stderr.strip()[-200:])
    with open(fixed, "rb") as fh:
        logged = [m.log_time for _, c, m in make_reader(fh).iter_messages()
                  if c.topic == topics.EST_STATUS]
    last_pose, last_stamp = sent[-1]
    if not logged:
        return row("kill_run_log", True, ok=False, detail="recovered log has no status")
    lost_s = (last_pose.t_us * 1000 - max(logged)) / 1e9 + (t_kill - last_stamp)
    lost_frames = sum(1 for m, _ in sent if m.t_us * 1000 > max(logged))
    return row("kill_run_log", survived=True, ok=lost_s <= LOG_TARGET_S,
               frames_lost=lost_frames, log_seconds_lost=round(lost_s, 3),
               detail=f"{len(logged)} statuses recovered, {len(sent)} poses sent")


def fault_camera_gap(work: Path, opts) -> dict:
    """The camera unplugged for --camera-gap s at 5 Hz: lost poses at the rate, then back."""
    from proteus_edge.edge.runtime import Runtime
    from proteus_edge.edge.serial_out import SerialFeed
    from test_edge_uptime import CameraSource, FakeCamera

    gap, out_at = float(opts.camera_gap), 1.5
    camera = FakeCamera()
    source = CameraSource(camera)
    marks: dict = {}
    with PtyReader() as far_end:
        serial = SerialFeed(far_end.path)
        runtime = Runtime(localizer(work.parent), source, serial=serial, rate=RATE, speed=1.0)
        thread = threading.Thread(target=runtime.run)
        t0 = time.monotonic()
        thread.start()
        try:
            time.sleep(out_at)
            marks["out"] = time.monotonic()
            camera.plugged = False
            time.sleep(max(0.0, t0 + out_at + gap - time.monotonic()))
            marks["in"] = time.monotonic()
            camera.plugged = True
            deadline = marks["in"] + 30
            while time.monotonic() < deadline and not any(
                    p.status != protocol.Status.LOST for p, _ in _poses(far_end, marks["in"])):
                time.sleep(0.1)
            time.sleep(1.0)
        finally:
            runtime.stop_event.set()
            thread.join(30)
            serial.close()
    alive = not thread.is_alive()
    during = _poses(far_end, marks["out"] + 0.5, marks["in"])
    lost = [p for p, _ in during if p.status == protocol.Status.LOST]
    back = [s for p, s in _poses(far_end, marks["in"]) if p.status != protocol.Status.LOST]
    expected = RATE * (marks["in"] - marks["out"] - 0.5)
    at_rate = len(lost) >= 0.8 * expected and _max_gap([s for _, s in during]) < 2.5 / RATE
    resumed = bool(back)
    return row("camera_gap", survived=alive and resumed,
               ok=alive and resumed and at_rate and len(lost) == len(during),
               frames_lost=len(lost),
               detail=f"{gap:g} s gap: {len(lost)} lost poses (~{expected:.0f} at {RATE:g} Hz), "
                      f"back {back[0] - marks['in']:.1f} s after replug" if back else
                      f"{gap:g} s gap: never resumed")


def fault_log_disk_full(work: Path, opts) -> dict:
    """The log on a full disk (/dev/full: every write ENOSPC): turned off, the run goes on."""
    from proteus_edge.edge.mcap_log import McapLog
    from proteus_edge.edge.runtime import Runtime
    from proteus_edge.edge.sources import open_source

    rec, n = work / "rec.mcap", 20
    write_recording(rec, n=n)
    log = McapLog("/dev/full")
    runtime = Runtime(localizer(work.parent), open_source(str(rec), speed=None),
                      log_writer=log, speed=None)
    runtime.run()
    log.close()
    r = runtime.report()
    done = r["processed"] == n
    return row("log_disk_full", survived=done, ok=done and bool(r["log_error"]),
               frames_lost=n - r["processed"], refused_with=r["log_error"],
               detail=f"{r['processed']}/{n} frames localized, log off")


def _serial_run(work: Path, act, n: int = 150):
    """A 5 Hz replay feeding a pty; `act(far_end)` runs once the first pose arrived and
    returns the monotonic time the fault began; a second after it returns the run is stopped.
    Returns (runtime, far_end, t_fault, whether the loop ended cleanly)."""
    from proteus_edge.edge.runtime import Runtime
    from proteus_edge.edge.serial_out import SerialFeed
    from proteus_edge.edge.sources import open_source

    rec = work / "rec.mcap"
    write_recording(rec, n=n, period_ns=int(1e9 / RATE))
    with PtyReader() as far_end:
        serial = SerialFeed(far_end.path)
        runtime = Runtime(localizer(work.parent), open_source(str(rec), speed=1.0),
                          serial=serial, rate=RATE)
        errors: list = []

        def loop():
            try:
                runtime.run()
            except BaseException as exc:       # a crash of the loop is what this looks for
                errors.append(exc)

        thread = threading.Thread(target=loop)
        thread.start()
        try:
            far_end.wait_for(lambda m: isinstance(m, protocol.Pose), 30)
            t_fault = act(far_end)
            time.sleep(1.0)
        finally:
            runtime.stop_event.set()
            thread.join(30)
            serial.close()
    return runtime, far_end, t_fault, not thread.is_alive() and errors == []


def fault_command_storm(work: Path, opts) -> dict:
    """Bad rates and decks, then 100 commands in one burst: the loop keeps its rate."""
    def storm(far_end):
        t = time.monotonic()
        far_end.send(protocol.SetRate(0.05), protocol.SetRate(600.0), protocol.DeckHint(99),
                     *[protocol.ResetHistory() for _ in range(100)])
        time.sleep(2.5)
        return t

    runtime, far_end, t, alive = _serial_run(work, storm)
    r = runtime.report()
    after = [s for _, s in _poses(far_end, t, t + 2.5)]
    steady = len(after) >= 0.8 * RATE * 2.5 and _max_gap(after) < 2.5 / RATE
    limited = r["serial"]["commands_rate_limited"] + r["serial"]["commands_dropped"]
    done = alive and r["frame_errors"] == 0
    return row("command_storm", survived=done,
               ok=done and steady and r["commands_rejected"] == 3 and limited >= 80,
               frames_lost=r["dropped_stale"],
               detail=f"{len(after)} poses in the 2.5 s after (longest gap "
                      f"{_max_gap(after):.2f} s), "
                      f"{r['commands_rejected']} "
                      f"rejected, {limited} rate-limited/dropped, rate {r['rate_hz']:g} Hz")


def fault_serial_garbage(work: Path, opts) -> dict:
    """1 MB of random bytes into the controller side of the pty, while the replay runs."""
    total = 1 << 20
    rng = np.random.default_rng(7)
    garbage = rng.integers(0, 256, total, dtype=np.uint8).tobytes()
    done_at: dict = {}

    def pour(far_end):
        t, sent = time.monotonic(), 0
        fd = far_end._master
        while sent < total and time.monotonic() - t < 20:
            if select.select([], [fd], [], 0.1)[1]:
                sent += os.write(fd, garbage[sent:sent + 4096])
        done_at["t"], done_at["sent"] = time.monotonic(), sent
        return t

    runtime, far_end, t, alive = _serial_run(work, pour)
    r = runtime.report()
    decoder = runtime.serial._decoder.stats()
    errors = sum(decoder[k] for k in ("crc_errors", "framing_errors", "version_errors",
                                      "malformed", "oversize", "unknown_types"))
    during = [s for _, s in _poses(far_end, t, done_at["t"])]
    done = alive and r["frame_errors"] == 0
    steady = len(during) > 1 and _max_gap(during) < 2.5 / RATE
    return row("serial_garbage", survived=done,
               ok=done and done_at["sent"] == total and decoder["bytes_received"] >= total
               and steady,
               frames_lost=r["dropped_stale"],
               detail=f"{done_at['sent']} bytes in {done_at['t'] - t:.1f} s: "
                      f"{decoder['bytes_received']} read, {errors} bad frames counted, "
                      f"longest pose gap {_max_gap(during):.2f} s, "
                      f"{decoder['bytes_discarded']} bytes discarded, "
                      f"{r['commands_rejected']} commands rejected")


def fault_oversized_jpeg(work: Path, opts) -> dict:
    """A JPEG whose header declares 8000x8000 in a recording: a counted decode failure."""
    from proteus_edge.edge.runtime import Runtime
    from proteus_edge.edge.sources import open_source
    from test_edge_bad_input import bomb_jpeg

    rec, n = work / "bomb.mcap", 10
    write_recording(rec, n=n, images={4: bomb_jpeg()})
    source = open_source(str(rec), speed=None)
    runtime = Runtime(localizer(work.parent), source, speed=None)
    runtime.run()
    r = runtime.report()
    failures = r["source_stats"]["decode_failures"]
    note = (source.stats.notes or [None])[-1]
    done = r["processed"] == n - 1
    return row("oversized_jpeg", survived=done,
               ok=done and failures == 1 and note is not None and "8000x8000" in note,
               frames_lost=n - r["processed"], refused_with=note,
               detail=f"{r['processed']}/{n} frames, {failures} decode failure")


def fault_nan_output(work: Path, opts) -> dict:
    """A stage 1 that outputs NaN for an all-black image: that frame lost, the run goes on."""
    from proteus_edge.edge.localizer import Localizer
    from proteus_edge.edge.runtime import Runtime
    from proteus_edge.edge.sources import open_source

    n, black = 8, {3, 5}
    bundle = build_bundle(work / "bundle", [pano_image(i) for i in range(n)],
                          [truth_xy(i) for i in range(n)], ["L2"] * n, nan_on_black=True)
    rec = work / "rec.mcap"
    dark = jpeg(np.zeros((256, 512, 3), np.uint8))
    write_recording(rec, n=n, images={i: dark for i in black})
    runtime = Runtime(Localizer(load_bundle(bundle, contract=True)),
                      open_source(str(rec), speed=None), speed=None)
    runtime.run()
    r = runtime.report()
    lost = r["status"].get("lost", 0)
    done = r["processed"] == n and r["frame_errors"] == 0
    return row("nan_output", survived=done, ok=done and lost == len(black), frames_lost=lost,
               detail=f"{r['processed']}/{n} frames, {lost} lost, {r['frame_errors']} errors")


# ------------------------------------------------------------------ the campaign
def faults() -> dict:
    """name -> function(work, opts), in priority order."""
    table = {"tampered": fault_tampered, "unsigned": fault_unsigned,
             "untrusted_key": fault_untrusted_key, "downgrade": fault_downgrade,
             "symlink": fault_symlink, "nested_manifest": fault_nested_manifest}
    for phase in PHASES:
        table[f"kill_flash_{phase}"] = (lambda work, opts, phase=phase:
                                        fault_kill_flash(work, opts, phase))
    table.update(sighup_health=fault_sighup_health, kill_run_log=fault_kill_run_log,
                 camera_gap=fault_camera_gap, log_disk_full=fault_log_disk_full,
                 command_storm=fault_command_storm, serial_garbage=fault_serial_garbage,
                 oversized_jpeg=fault_oversized_jpeg, nan_output=fault_nan_output)
    return table


def run_faults(names: list[str], opts, work_root: Path, say=print) -> list[dict]:
    """Run each named fault in its own folder under `work_root`; a fault whose set-up breaks
    is a row that did not survive, with the reason."""
    table, rows = faults(), []
    for i, name in enumerate(names, 1):
        work = work_root / name
        work.mkdir(parents=True)
        t0 = time.monotonic()
        try:
            result = table[name](work, opts)
        except Exception as exc:                    # the campaign reports, it does not stop
            result = row(name, False, detail=f"{type(exc).__name__}: {exc}".splitlines()[0])
        result["seconds"] = round(time.monotonic() - t0, 2)
        rows.append(result)
        say(f"[{i}/{len(names)}] {name}: {'ok' if result['ok'] else 'FAILED'} "
            f"({result['seconds']:.1f} s) {result['detail']}")
    return rows


def _cell(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v).replace("|", "\\|")


def table_markdown(rows: list[dict]) -> str:
    head = ["fault", "survived", "frames_lost", "log_seconds_lost", "refused_with", "ok",
            "detail"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        refused = r["refused_with"]
        if refused and len(refused) > 100:
            refused = refused[:97] + "..."
        lines.append("| " + " | ".join(_cell(v) for v in (
            r["fault"], r["survived"], r["frames_lost"], r["log_seconds_lost"], refused,
            r["ok"], r["detail"])) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the rows and a summary here")
    ap.add_argument("--only", help="run these faults (comma-separated names)")
    ap.add_argument("--camera-gap", type=float, default=30.0,
                    help="seconds the camera is unplugged (default 30)")
    ap.add_argument("--list", action="store_true", help="list the faults and exit")
    args = ap.parse_args(argv)
    names = list(faults())
    if args.list:
        print("\n".join(names))
        return 0
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in wanted if n not in names]
        if unknown:
            print(f"faults.py: error: unknown fault {', '.join(unknown)} (known: "
                  f"{', '.join(names)})", file=sys.stderr)
            return 2
        names = wanted
    if args.camera_gap <= 0:
        print("faults.py: error: --camera-gap must be positive", file=sys.stderr)
        return 2
    cpu, commit = cpu_info(), git_commit()
    print(f"CPU {cpu['model']} ({cpu['cores']} cores); commit {commit['commit'] or 'unknown'}"
          f"{' (with uncommitted changes)' if commit['dirty'] else ''}")
    with tempfile.TemporaryDirectory(prefix="proteus-faults-") as tmp:
        rows = run_faults(names, args, Path(tmp))
    print(table_markdown(rows))
    all_ok = all(r["ok"] for r in rows)
    summary = {"all_ok": all_ok, "faults": len(rows), "failed": [r["fault"] for r in rows
                                                                 if not r["ok"]],
               "camera_gap_s": args.camera_gap, "cpu": cpu, **commit,
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    print(f"{len(rows) - len(summary['failed'])}/{len(rows)} faults met their target"
          + (f"; failed: {', '.join(summary['failed'])}" if summary["failed"] else ""))
    if args.json:
        from proteus_edge.core.report import write_json

        write_json(args.json, {"summary": summary, "rows": rows})
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())

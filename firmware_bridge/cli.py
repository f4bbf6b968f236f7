"""`proteus-edge listen`: print the frames on a serial link, send test commands, report."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time

from proteus_edge.core.errors import UserError
from proteus_edge.core.report import write_json
from proteus_edge.firmware_bridge.link import Link, open_serial, parse_serial_url
from proteus_edge.firmware_bridge.protocol import (Ack, COUNTERS, DeckHint, Heartbeat, MsgType,
                                                   Pose, ResetHistory, SetRate, message_to_dict)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "listen", help="decode proteus-edge frames from a serial port (controller's view)",
        description="Print one line per decoded frame from a serial port and a summary on exit. "
                    "Exit status 1 when --count frames did not arrive or a --send command was "
                    "not acknowledged before the end.")
    p.add_argument("--serial", required=True, metavar="URL",
                   help="pyserial URL: /dev/ttyUSB0@115200, /dev/pts/3, loop://, socket://h:p")
    p.add_argument("--baud", type=int, default=None,
                   help="baud rate when the URL has no @BAUD suffix (default 115200)")
    p.add_argument("--jsonl", action="store_true", help="print frames as JSON lines")
    p.add_argument("--json", metavar="PATH", help="write a JSON report on exit")
    p.add_argument("--count", type=int, default=None, metavar="N",
                   help="stop after N decoded frames")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until Ctrl-C or --count)")
    p.add_argument("--send", action="append", default=[], metavar="CMD",
                   help="send a command at start, repeatable: reset | deck-hint=L1 (or 1, none) "
                        "| rate=5")
    p.add_argument("--record", metavar="PATH",
                   help="also save every received byte (replayable by the example firmware)")
    p.set_defaults(func=listen_main)


def parse_command(text: str):
    """'reset' | 'deck-hint=L1' | 'deck-hint=none' | 'rate=5' -> a command message."""
    name, _, value = text.strip().partition("=")
    name = name.lower()
    if name in ("reset", "reset-history") and not value:
        return ResetHistory()
    if name == "deck-hint" and value:
        v = value.strip().upper()
        if v in ("NONE", "CLEAR"):
            return DeckHint(None)
        digits = v[1:] if v.startswith("L") else v
        if digits.isdigit() and int(digits) < 255:
            return DeckHint(int(digits))
    if name == "rate" and value:
        try:
            hz = float(value)
        except ValueError:
            hz = -1.0
        if 0 <= hz <= 655.35:
            return SetRate(hz)
    raise UserError(f"bad --send {text!r}: use reset, deck-hint=L1 (or a deck id, or none), "
                    f"or rate=HZ with 0 <= HZ <= 655.35")


def format_message(msg, t: float) -> str:
    """One human-readable line per frame."""
    head = f"#{msg.seq:5d} +{t:8.3f}s {msg.TYPE.name.lower():<13}"
    if isinstance(msg, ResetHistory):
        return head.rstrip()
    if isinstance(msg, Pose):
        hdg = "-" if msg.heading_deg is None else f"{msg.heading_deg:6.2f}"
        deck = "-" if msg.deck is None else f"L{msg.deck}"
        return (f"{head} t={msg.t_us / 1e6:.6f}s x={msg.x:9.3f} y={msg.y:9.3f} deck={deck} "
                f"hdg={hdg} conf={msg.confidence:.2f} {msg.status.value} "
                f"lat={msg.latency_ms:.0f}ms")
    if isinstance(msg, Heartbeat):
        return (f"{head} uptime={msg.uptime_s}s state={msg.state.value} "
                f"sw={msg.software_version!r} bundle={msg.bundle_version!r}")
    if isinstance(msg, Ack):
        what = (msg.acked_type.name.lower() if isinstance(msg.acked_type, MsgType)
                else f"type 0x{msg.acked_type:02x}")
        return f"{head} {what} seq={msg.acked_seq} {msg.result.value}"
    fields = {k: v for k, v in vars(msg).items() if k != "seq"}
    return f"{head} " + " ".join(f"{k}={v}" for k, v in fields.items())


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _stop_on_signals() -> None:
    """SIGINT and SIGTERM end listening with the report written. Installed explicitly because a
    process started in the background by a non-interactive shell inherits SIGINT *ignored*,
    and Python then never raises KeyboardInterrupt (found when `make test` ran under `&`)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupt)


def listen_main(args: argparse.Namespace) -> int:
    _stop_on_signals()
    if args.count is not None and args.count < 1:
        raise UserError("--count must be at least 1")
    if args.timeout is not None and args.timeout <= 0:
        raise UserError("--timeout must be positive")
    commands = [parse_command(c) for c in args.send]
    url, baud = parse_serial_url(args.serial, args.baud)
    link = Link(open_serial(args.serial, args.baud))
    record = open(args.record, "wb") if args.record else None

    by_type: dict[str, int] = {}
    pending = {}        # (type, seq) -> record of a command waiting for its ack
    sent = []
    last: dict[str, dict] = {}
    heartbeat_times: list[float] = []
    received = 0
    interrupted = False
    start = time.monotonic()
    try:
        for cmd in commands:
            link.send(cmd)
            entry = {"command": message_to_dict(cmd), "acked": False, "result": None}
            sent.append(entry)
            pending[(int(cmd.TYPE), cmd.seq)] = entry
        while True:
            now = time.monotonic() - start
            if args.timeout is not None and now >= args.timeout:
                break
            if args.count is not None and received >= args.count and not pending:
                break
            data = link.read_raw()
            if record and data:
                record.write(data)
            for msg in link.decoder.feed(data):
                t = time.monotonic() - start
                received += 1
                name = msg.TYPE.name.lower()
                by_type[name] = by_type.get(name, 0) + 1
                last[name] = message_to_dict(msg)
                if isinstance(msg, Heartbeat):
                    heartbeat_times.append(t)
                if isinstance(msg, Ack):
                    entry = pending.pop((int(msg.acked_type), msg.acked_seq), None)
                    if entry:
                        entry.update(acked=True, result=msg.result.value)
                if args.jsonl:
                    row = {"rx_s": round(t, 6), **_nan_to_none(message_to_dict(msg))}
                    print(json.dumps(row), flush=True)
                else:
                    print(format_message(msg, t), flush=True)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        link.close()
        if record:
            record.close()

    duration = time.monotonic() - start
    stats = link.decoder.stats()
    gaps = [b - a for a, b in zip(heartbeat_times, heartbeat_times[1:])]
    count_short = args.count is not None and received < args.count
    unacked = [e for e in sent if not e["acked"]]
    exit_code = 1 if (count_short or unacked) else 0
    report = {
        "serial": url, "baud": baud, "duration_s": round(duration, 3),
        "frames_received": received, "by_type": by_type,
        **{k: v for k, v in stats.items() if k != "frames_ok"},
        "rates_hz": {k: round(v / duration, 3) for k, v in by_type.items()} if duration else {},
        "rx_bytes_per_s": round(stats["bytes_received"] / duration, 1) if duration else 0.0,
        "heartbeat_max_gap_s": round(max(gaps), 3) if gaps else None,
        "commands": sent, "commands_unacked": len(unacked),
        "last": {k: _nan_to_none(v) for k, v in last.items()},
        "interrupted": interrupted, "exit_code": exit_code,
    }
    errors = ", ".join(f"{k} {stats[k]}" for k in COUNTERS
                       if k not in ("frames_ok", "bytes_received") and stats[k])
    types = ", ".join(f"{k} {v}" for k, v in sorted(by_type.items())) or "none"
    print(f"listen: {received} frames in {duration:.1f} s ({types}); "
          f"{stats['bytes_received']} bytes; {errors or 'no errors'}", file=sys.stderr)
    for e in sent:
        state = f"acked {e['result']}" if e["acked"] else "NOT acknowledged"
        print(f"listen: sent {e['command']['type']} seq={e['command']['seq']}: {state}",
              file=sys.stderr)
    if count_short:
        print(f"listen: only {received} of {args.count} frames arrived", file=sys.stderr)
    write_json(args.json, report)
    return exit_code


def _nan_to_none(d: dict) -> dict:
    """JSON has no NaN: an unknown position becomes null."""
    return {k: (None if isinstance(v, float) and v != v else v) for k, v in d.items()}

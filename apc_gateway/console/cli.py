"""The console's subcommands: ``cmd``, ``status``, ``events``, ``record`` (parsing, exit codes).

Exit codes: 0 the command was applied / the state was read; 1 the loop refused the command
(``command_rejected`` or ``command_not_applied``) or it was accepted but not applied in
time; 2 a usage error, an unusable Zenoh configuration, or no gateway answered.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

__all__ = ["add_console_parsers", "record_to", "run_cmd", "run_events", "run_record", "run_status"]


def _add_fabric_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint of a gateway or router (default tcp/127.0.0.1:7447; repeatable)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="zenoh client configuration (TLS and identity: deploy/zenoh/operator.json5 "
        "or viewer.json5; docs/zenoh-security.md)",
    )
    p.add_argument(
        "--timeout", type=float, default=None, metavar="S", help="seconds to wait for answers"
    )
    p.add_argument("--json", action="store_true", help="print JSON")


def add_console_parsers(sub: Any) -> None:
    """Add ``cmd``, ``status`` and ``events`` to the subparsers of ``apc-gateway``."""
    cmd = sub.add_parser(
        "cmd",
        help="send an operator command to a loop and print whether it was applied",
        description="Send one command over Zenoh (the loop file must set "
        "[telemetry.commands] enabled = true) and wait for the loop's answer. Exit 0 when "
        "applied, 1 when refused, 2 when no gateway answers.",
    )
    cmd.add_argument("target", metavar="SITE/LOOP")
    cmd.add_argument(
        "verb",
        metavar="COMMAND",
        choices=("mode", "setpoint", "ack", "reset-covariance"),
        help="mode AUTO|MANUAL|HOLD|MONITOR|TEST; setpoint NAME VALUE; ack [OUTPUT] "
        "(acknowledge latched measurements); reset-covariance",
    )
    cmd.add_argument("args", nargs="*", metavar="ARG")
    cmd.add_argument("--user", help="operator name sent as 'by' (default user@host)")
    _add_fabric_options(cmd)

    status = sub.add_parser(
        "status", help="print the state of loops (mode, setpoints, CV/MV, limits, model health)"
    )
    status.add_argument(
        "target", nargs="?", default="*/*", metavar="SITE/LOOP", help="SITE/LOOP, SITE/* or */*"
    )
    _add_fabric_options(status)

    events = sub.add_parser("events", help="print the recent events the gateways still buffer")
    events.add_argument(
        "target", nargs="?", default="*/*", metavar="SITE/LOOP", help="SITE/LOOP, SITE/* or */*"
    )
    events.add_argument("--last", type=int, default=50, metavar="N", help="per loop (default 50)")
    _add_fabric_options(events)

    rec = sub.add_parser(
        "record",
        help="record a running gateway's telemetry to data files (CSV with units)",
        description="Subscribe to the telemetry of the loops SITE/LOOP (SITE/* or */*: "
        "several) and write one data file per loop (docs/datafile.md), the format steptest "
        "writes and identify reads. Units, period and speed come from the loop's state. "
        "Stops after --duration wall seconds, --count rows, or SIGINT/SIGTERM.",
    )
    rec.add_argument(
        "target", nargs="?", default="*/*", metavar="SITE/LOOP", help="SITE/LOOP, SITE/* or */*"
    )
    rec.add_argument(
        "--out",
        required=True,
        metavar="PATH",
        help="the data file; with several loops put {site} and {loop} in it "
        "(rec-{site}-{loop}.csv); .parquet needs the 'parquet' extra (pyarrow)",
    )
    rec.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds")
    rec.add_argument("--count", type=int, metavar="N", help="stop after N rows (all loops)")
    _add_fabric_options(rec)


def _fail(prog: str, message: str) -> int:
    print(f"apc-gateway {prog}: {message}", file=sys.stderr)
    return 2


def _timeout(args: argparse.Namespace, default: float) -> float | None:
    t = default if args.timeout is None else args.timeout
    return t if math.isfinite(t) and t > 0 else None


def _open(prog: str, args: argparse.Namespace) -> Any:
    from pathlib import Path

    from .client import Console, ConsoleError

    if args.config is not None and not Path(args.config).is_file():
        raise _Exit(_fail(prog, f"--config {args.config}: no such file"))
    try:
        return Console.open(
            tuple(args.connect or ()), config_file=args.config, user=getattr(args, "user", None)
        )
    except ValueError as exc:
        raise _Exit(_fail(prog, f"--connect: {exc}")) from None
    except ConsoleError as exc:
        raise _Exit(_fail(prog, f"cannot reach a gateway: {exc}")) from None


class _Exit(Exception):  # noqa: N818 - control flow, carries the exit code
    def __init__(self, code: int) -> None:
        self.code = code


def _command_fields(prog: str, command: str, argv: list[str]) -> tuple[str, dict[str, Any], str]:
    usage = {
        "mode": "mode AUTO|MANUAL|HOLD|MONITOR|TEST",
        "setpoint": "setpoint NAME VALUE",
        "ack": "ack [OUTPUT]",
        "reset-covariance": "reset-covariance",
    }[command]
    counts = {"mode": (1, 1), "setpoint": (2, 2), "ack": (0, 1), "reset-covariance": (0, 0)}
    lo, hi = counts[command]
    if not lo <= len(argv) <= hi:
        raise _Exit(_fail(prog, f"usage: cmd SITE/LOOP {usage}"))
    if command == "mode":
        mode = argv[0].upper()
        if mode not in ("AUTO", "MANUAL", "HOLD", "MONITOR", "TEST"):
            raise _Exit(
                _fail(prog, f"mode {argv[0]!r}: expected AUTO, MANUAL, HOLD, MONITOR or TEST")
            )
        return "mode", {"mode": mode}, f"mode {mode}"
    if command == "setpoint":
        try:
            value = float(argv[1])
        except ValueError:
            raise _Exit(_fail(prog, f"setpoint value {argv[1]!r} is not a number")) from None
        if not math.isfinite(value):
            raise _Exit(_fail(prog, f"setpoint value {argv[1]!r} is not finite"))
        return "setpoint", {"output": argv[0], "value": value}, f"setpoint {argv[0]} = {value:g}"
    if command == "ack":
        fields = {"output": argv[0]} if argv else {}
        return "ack", fields, f"acknowledge {argv[0] if argv else 'all latched outputs'}"
    return "reset_covariance", {}, "reset covariance"


def run_cmd(args: argparse.Namespace) -> int:
    """``apc-gateway cmd SITE/LOOP COMMAND [ARG...]``."""
    from .client import ConsoleError, parse_target
    from .format import format_result

    try:
        target = parse_target(args.target)
        name, fields, text = _command_fields("cmd", args.verb, list(args.args))
        timeout = _timeout(args, 5.0)
        if timeout is None:
            return _fail("cmd", "--timeout must be a number > 0")
        console = _open("cmd", args)
    except ValueError as exc:
        return _fail("cmd", str(exc))
    except _Exit as e:
        return e.code
    try:
        result = console.command(target.site, target.loop, name, fields, timeout=timeout)
    except ConsoleError as exc:
        return _fail("cmd", str(exc))
    finally:
        console.close()
    if args.json:
        print(json.dumps({"target": str(target), "command": text, **result.as_json()}))
    else:
        line = format_result(str(target), text, result)
        print(line, file=sys.stdout if result.ok else sys.stderr)
    if result.outcome == "applied":
        return 0
    if result.outcome in ("not_delivered", "no_answer"):
        return 2
    return 1


def run_status(args: argparse.Namespace) -> int:
    """``apc-gateway status [SITE/LOOP|SITE/*]``."""
    from .client import ConsoleError, parse_target
    from .format import format_state_checked

    try:
        target = parse_target(args.target, wildcard=True)
        timeout = _timeout(args, 2.0)
        if timeout is None:
            return _fail("status", "--timeout must be a number > 0")
        console = _open("status", args)
    except ValueError as exc:
        return _fail("status", str(exc))
    except _Exit as e:
        return e.code
    try:
        replies = console.status(target.site, target.loop, timeout=timeout)
    except ConsoleError as exc:
        return _fail("status", str(exc))
    finally:
        console.close()
    if not replies:
        return _fail("status", f"no gateway answered for {target} within {timeout:g} s")
    if args.json:
        print(
            json.dumps(
                [
                    {"site": r.site, "loop": r.loop, "state": r.state, "error": r.error}
                    for r in replies
                ]
            )
        )
        return 0 if all(r.state is not None for r in replies) else 1
    shown = [format_state_checked(r) for r in replies]
    print("\n".join(text for text, _ in shown))
    return (
        0
        if all(r.state is not None and ok for r, (_, ok) in zip(replies, shown, strict=True))
        else 1
    )


def run_events(args: argparse.Namespace) -> int:
    """``apc-gateway events [SITE/LOOP|SITE/*] [--last N]``."""
    from .client import ConsoleError, parse_target
    from .format import format_event

    try:
        target = parse_target(args.target, wildcard=True)
        if args.last < 1:
            return _fail("events", "--last must be >= 1")
        timeout = _timeout(args, 2.0)
        if timeout is None:
            return _fail("events", "--timeout must be a number > 0")
        console = _open("events", args)
    except ValueError as exc:
        return _fail("events", str(exc))
    except _Exit as e:
        return e.code
    try:
        alive = console.fabric.alive(target.site, target.loop, timeout=min(timeout, 1.0))
        events = console.recent_events(target.site, target.loop, limit=args.last, timeout=timeout)
    except (ConsoleError, RuntimeError) as exc:
        return _fail("events", str(exc))
    finally:
        console.close()
    if not alive and not events:
        return _fail("events", f"no gateway answered for {target} within {timeout:g} s")
    if args.json:
        print(json.dumps(events))
    else:
        for event in events:
            print(format_event(event))
    return 0


def record_to(
    prog: str,
    args: argparse.Namespace,
    site: str | None,
    loop: str | None,
    out: Any,
    *,
    wildcard: bool,
) -> tuple[int, Any]:
    """Run a recording for ``record`` and ``tail --csv``: (exit code, stats or None)."""
    import signal as _signal
    import threading

    from .record import RecordError, Recording, check_out

    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        return _fail(prog, f"--duration {args.duration:g}: must be a number of seconds > 0"), None
    if args.count is not None and args.count < 1:
        return _fail(prog, f"--count {args.count}: must be >= 1"), None
    try:
        if isinstance(out, str):
            check_out(out, wildcard)
        console = _open(prog, args)
    except RecordError as exc:
        return _fail(prog, str(exc)), None
    except _Exit as e:
        return e.code, None
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (_signal.SIGINT, _signal.SIGTERM):
            previous[sig] = _signal.signal(sig, lambda *_: stop.set())
    try:
        timeout = _timeout(args, 2.0) or 2.0
        recording = Recording(console.fabric, site, loop, out, state_timeout=timeout)
        stats = recording.run(duration=args.duration, count=args.count, stop=stop)
    except RecordError as exc:
        return _fail(prog, str(exc)), None
    except OSError as exc:
        return _fail(prog, f"cannot write: {exc}"), None
    finally:
        console.close()
        for sig, handler in previous.items():
            _signal.signal(sig, handler)
    return 0, stats


def run_record(args: argparse.Namespace) -> int:
    """``apc-gateway record [SITE/LOOP] --out PATH [--duration S] [--count N]``."""
    from .client import parse_target

    try:
        target = parse_target(args.target, wildcard=True)
    except ValueError as exc:
        return _fail("record", str(exc))
    wildcard = target.site is None or target.loop is None
    code, stats = record_to("record", args, target.site, target.loop, args.out, wildcard=wildcard)
    if stats is None:
        return code
    if args.json:
        print(
            json.dumps(
                {
                    "wall_s": stats.wall_s,
                    "malformed": stats.malformed,
                    "loops": {
                        k: {**vars(r), "path": str(r.path) if r.path else None}
                        for k, r in stats.loops.items()
                    },
                }
            )
        )
    else:
        if not stats.loops:
            print(f"record: no telemetry from {target} in {stats.wall_s:.1f} s", file=sys.stderr)
        for key, r in stats.loops.items():
            seqs = "" if r.first_seq is None else f", seq {r.first_seq}..{r.last_seq}"
            lost = f", {r.missed} missed" if r.missed else ", no gap"
            again = f", {r.restarts} gateway restarts" if r.restarts else ""
            print(f"{key}: {r.rows} rows to {r.path}{seqs}{lost}{again}")
    if not stats.loops:
        return 1
    return 1 if stats.missed or stats.malformed else 0

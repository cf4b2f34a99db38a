"""The console's subcommands: ``cmd``, ``status`` and ``events`` (argument parsing and exit codes).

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

__all__ = ["add_console_parsers", "run_cmd", "run_events", "run_status"]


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
    from .format import format_state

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
    else:
        print("\n".join(format_state(r) for r in replies))
    return 0 if all(r.state is not None for r in replies) else 1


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

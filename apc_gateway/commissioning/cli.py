"""``apc-gateway steptest`` and ``apc-gateway identify``: the commissioning commands.

Exit codes: 0 done; 1 the step test did not finish (aborted, revoked, never granted) or the
identified model fails its checks; 2 bad arguments or unusable files (one line, no
traceback, nothing written to the plant).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from apc_gateway.cli_args import positive_float

__all__ = ["add_commissioning_parsers", "run_identify", "run_steptest"]


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"must be in 0..{2**32 - 1}, got {value}")
    return value


def add_commissioning_parsers(sub: Any) -> None:
    """Add ``steptest`` and ``identify`` to the subparsers of ``apc-gateway``."""
    st = sub.add_parser(
        "steptest",
        help="step test of a loop's inputs through its own adapter, in TEST mode",
        description="Drive the loop's inputs with a PRBS or a step sequence around their "
        "current values, once the operator grants TEST (mode register or cmd/mode, like "
        "AUTO), and record every period to a data file. Revoking TEST (any other mode) stops "
        "it; an output outside its test limits aborts it: the inputs go back to their values "
        "before the test at their rate limits and the loop is handed back in MANUAL.",
    )
    st.add_argument("config", type=Path, metavar="LOOP.toml", help="the loop file")
    st.add_argument(
        "--amplitude",
        action="append",
        required=True,
        metavar="[INPUT=]A",
        help="largest move of the inputs from their operating point, in their unit: one "
        "value for all, or INPUT=A per input (repeatable)",
    )
    st.add_argument(
        "--tau",
        type=positive_float,
        required=True,
        metavar="S",
        help="guess of the plant's dominant time constant, s (PRBS clock tau/3, steps held 4 tau)",
    )
    st.add_argument(
        "--duration", type=positive_float, metavar="S", help="test length, s (default: prbs 40 tau)"
    )
    st.add_argument("--signal", choices=("prbs", "steps"), default="prbs")
    st.add_argument("--seed", type=_seed, default=1, help="PRBS seed (default 1)")
    st.add_argument(
        "--limit",
        action="append",
        default=[],
        metavar="OUTPUT=LO:HI",
        help="test limits of an output (repeatable; default its operating_limits, else its "
        "range): the test aborts the first period an output is outside",
    )
    st.add_argument("--out", type=Path, required=True, metavar="DATA.csv", help="the data file")
    st.add_argument(
        "--speed",
        type=positive_float,
        default=1.0,
        help="plant seconds per wall second (only against an emulator at --speed)",
    )
    st.add_argument(
        "--grant-timeout",
        type=positive_float,
        metavar="S",
        help="give up if TEST is not granted within S plant seconds (default: wait)",
    )
    st.add_argument("--no-telemetry", action="store_true", help="publish nothing on Zenoh")

    idf = sub.add_parser(
        "identify",
        help="fit the loop's model (n, m, offset form) to a data file; --write the prior",
        description="Least-squares fit of the loop's ARX structure to a step test or a "
        "recording, validated by simulation on held-out data; prints the [controller.prior] "
        "block, or writes it into the loop file keeping the rest of the file as it is.",
    )
    idf.add_argument("data", type=Path, metavar="DATA.csv", help="a data file (docs/datafile.md)")
    idf.add_argument("--loop", type=Path, required=True, metavar="LOOP.toml")
    idf.add_argument(
        "--orders",
        action="store_true",
        help="select n and m over 1..3 by the fit on the held-out data (else the loop's)",
    )
    idf.add_argument(
        "--validation",
        type=positive_float,
        default=0.3,
        metavar="SHARE",
        help="share of the data (at its end) held out for validation (default 0.3)",
    )
    idf.add_argument("--from", dest="start", type=_finite, metavar="S", help="use rows from S s")
    idf.add_argument("--to", dest="end", type=_finite, metavar="S", help="use rows up to S s")
    idf.add_argument(
        "--fill-gaps",
        type=int,
        default=0,
        metavar="K",
        help="fill gaps in time of up to K missed cycles (inputs held, outputs interpolated; "
        "a seq jump is never filled); default 0: refuse every gap",
    )
    idf.add_argument("--plot", type=Path, metavar="FILE.png", help="measured vs simulated")
    idf.add_argument("--model-out", type=Path, metavar="MODEL.toml", help="also an ARX model file")
    idf.add_argument("--write", action="store_true", help="write the prior into the loop file")
    idf.add_argument("--json", action="store_true", help="print one JSON object")


# ---------------------------------------------------------------------- steptest
def _parse_amplitudes(items: list[str], inputs: list[str]) -> list[float]:
    if len(items) == 1 and "=" not in items[0]:
        return [_number(items[0], "--amplitude")] * len(inputs)
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--amplitude {item!r}: give INPUT=A for each input, or one A")
        if name not in inputs:
            raise ValueError(
                f"--amplitude {item!r}: no input {name!r} (inputs: {', '.join(inputs)})"
            )
        out[name] = _number(value, f"--amplitude {name}")
    missing = [n for n in inputs if n not in out]
    if missing:
        raise ValueError(f"--amplitude: no amplitude for {', '.join(missing)}")
    return [out[n] for n in inputs]


def _number(text: str, what: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise ValueError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{what}: {text!r} is not finite")
    return x


def _parse_limits(items: list[str], cfg: Any) -> list[tuple[float, float]]:
    names = [o.name for o in cfg.outputs]
    limits = {
        o.name: tuple(o.operating_limits) if o.operating_limits else tuple(o.range)
        for o in cfg.outputs
    }
    for item in items:
        name, sep, span = item.partition("=")
        lo_s, sep2, hi_s = span.partition(":")
        if not sep or not sep2:
            raise ValueError(f"--limit {item!r}: expected OUTPUT=LO:HI, e.g. y1=4.5:6.5")
        if name not in names:
            raise ValueError(f"--limit {item!r}: no output {name!r} (outputs: {', '.join(names)})")
        lo, hi = _number(lo_s, f"--limit {name}"), _number(hi_s, f"--limit {name}")
        if not lo < hi:
            raise ValueError(f"--limit {item!r}: LO must be below HI")
        limits[name] = (lo, hi)
    return [limits[n] for n in names]  # type: ignore[misc]


def _progress_printer(out: TextIO, period_s: float, speed: float) -> Any:
    tty = bool(getattr(out, "isatty", lambda: False)())
    state = {"last": 0.0, "shown": "", "k": -1}

    def show(test: Any, loop: Any) -> None:
        p = test.progress()
        now = time.monotonic()
        left = (p.total - p.done) * period_s
        ys = "  ".join(
            f"{n} {y:.4g} (margin {m:+.3g})"
            for n, y, m in zip(test.outputs, p.y.tolist(), p.margins.tolist(), strict=True)
        )
        us = "  ".join(f"{n} {u:.4g}" for n, u in zip(test.inputs, p.u.tolist(), strict=True))
        head = f"{loop.status.mode.name:<7} {p.state:<8}"
        if p.state == "waiting":
            text = f"{head} waiting for TEST (mode register or cmd/mode)  {ys}  {us}"
        else:
            done = f"{p.done * period_s:7.0f}/{p.total * period_s:.0f} s, {left:.0f} s left"
            text = f"{head} {done}  {ys}  {us}"
        if p.reason:
            text += f"  [{p.reason}]"
        if tty:
            if now - state["last"] >= 0.1 or p.state != state["shown"]:
                out.write("\r\x1b[2K" + text)
                out.flush()
                state["last"] = now
        else:  # a log: a line every 10 % of the test and on every change of state
            step = max(1, p.total // 10)
            if p.state != state["shown"] or (p.state == "running" and p.done // step != state["k"]):
                out.write(text + "\n")
                out.flush()
                state["k"] = p.done // step
        state["shown"] = p.state

    return show


def run_steptest(args: argparse.Namespace) -> int:
    """``apc-gateway steptest LOOP.toml --amplitude A --tau S --out DATA.csv``."""
    import asyncio  # here, not at the top: the parser is built for every command (health)
    import signal as _signal
    import threading

    from apc_gateway.app import build_adapter, build_sinks
    from apc_gateway.config import ConfigError, load_loop_config

    from .signals import SignalDesignError, design_signal
    from .steptest_run import StepTestError, run_step_test

    prog = "apc-gateway steptest"
    try:
        cfg = load_loop_config(args.config)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        return 2
    inputs = [i.name for i in cfg.inputs]
    try:
        amps = _parse_amplitudes(args.amplitude, inputs)
        limits = _parse_limits(args.limit, cfg)
        signal = design_signal(
            args.signal,
            amps,
            tau_s=args.tau,
            period_s=cfg.period_s,
            duration_s=args.duration,
            seed=args.seed,
        )
        adapter = build_adapter(cfg, args.config.parent)
    except (ValueError, SignalDesignError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    for j, inp in enumerate(cfg.inputs):
        lo, hi = inp.range
        if 2 * amps[j] >= hi - lo:
            print(
                f"{prog}: --amplitude {inp.name}: {amps[j]:g} is not below half its range "
                f"[{lo:g}, {hi:g}]",
                file=sys.stderr,
            )
            return 2
    if not args.out.parent.is_dir():
        print(f"{prog}: --out {args.out}: {args.out.parent} is not a directory", file=sys.stderr)
        return 2
    if args.out.is_dir():  # refused before the test moves anything on the plant
        print(f"{prog}: --out {args.out}: is a directory, not a file", file=sys.stderr)
        return 2
    print(
        f"{prog}: {cfg.site}/{cfg.name}: {signal.describe()}; test limits "
        + ", ".join(
            f"{o.name} {lo:g}..{hi:g}" for o, (lo, hi) in zip(cfg.outputs, limits, strict=True)
        )
        + f"; grant TEST (code {cfg.mode.codes['TEST']}) to start",
        file=sys.stderr,
    )

    async def main() -> Any:
        stop, interrupt = asyncio.Event(), asyncio.Event()
        aloop = asyncio.get_running_loop()

        def on_signal() -> None:
            if interrupt.is_set():
                stop.set()  # a second signal: stop now
            interrupt.set()

        if threading.current_thread() is threading.main_thread():  # (not when embedded)
            for sig in (_signal.SIGINT, _signal.SIGTERM):
                aloop.add_signal_handler(sig, on_signal)
        sinks = {} if args.no_telemetry or not cfg.telemetry.enabled else None
        sink = None
        if sinks is None:
            sink = build_sinks([cfg], [args.config.parent])[cfg.name]
        try:
            return await run_step_test(
                cfg,
                signal,
                limits,
                args.out,
                adapter=adapter,
                sink=sink,
                speed=args.speed,
                grant_timeout_s=args.grant_timeout,
                stop=stop,
                interrupt=interrupt,
                progress=_progress_printer(sys.stderr, cfg.period_s, args.speed),
                meta={"loop_file": str(args.config)},
            )
        finally:
            if sink is not None:
                sink.close()

    try:
        result = asyncio.run(main())
    except StepTestError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # e.g. the zenoh listener cannot open
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{prog}: cannot write {args.out}: {exc}", file=sys.stderr)
        return 2
    print("", file=sys.stderr)
    print(
        f"{args.out}: {result.rows} rows ({result.plant_s:g} plant s, {result.wall_s:.1f} wall s); "
        f"test {result.state}{': ' + result.reason if result.reason else ''}"
        + (f"; held {result.held} periods on bad data" if result.held else "")
    )
    if result.state == "finished":
        print(f"next: apc-gateway identify {args.out} --loop {args.config}")
        return 0
    return 1


def run_identify(args: argparse.Namespace) -> int:
    """``apc-gateway identify DATA --loop LOOP.toml [--orders] [--write]``."""
    from .identify_cli import identify_command

    return identify_command(args)

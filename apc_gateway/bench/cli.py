"""``apc-gateway bench``: controller, quality, gateway and fleet benchmarks (figures, not tests)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from apc_gateway.cli_args import Parser, non_negative_int, positive_float, positive_int
from apc_gateway.scenarios import help_epilog, unknown_scenario_message


def _whole_in(low: int, high: int) -> Any:
    """An argparse type: a whole number in ``[low, high]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be in {low}..{high}, got {value}")
        return value

    return parse


def _bounded(low: float, high: float, unit: str) -> Any:
    """An argparse type: a finite number in ``[low, high]`` (``unit`` for the message)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        if not low <= value <= high:  # also NaN
            raise argparse.ArgumentTypeError(
                f"must be a number in {low:g}..{high:g} {unit}, got {text}"
            )
        return value

    return parse


__all__ = ["add_bench_parsers", "run_bench"]


def add_bench_parsers(sub: Any) -> None:
    """Add ``bench controller|quality|gateway|fleet`` to the subcommands ``sub``."""
    bench = sub.add_parser("bench", help="benchmarks (figures, not tests)")
    bsub = bench.add_subparsers(dest="bench", required=True, parser_class=Parser)
    ctrl = bsub.add_parser("controller", help="median time of one full adaptive step")
    ctrl.add_argument("--samples", type=positive_int, default=5000, help="timed steps per case")
    ctrl.add_argument("--no-mpc", action="store_true", help="skip the OSQP reference MPC")
    ctrl.add_argument("--json", action="store_true", help="print one JSON object")
    quality = bsub.add_parser(
        "quality",
        help="control quality against the baselines",
        epilog=help_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    quality.add_argument("--json", action="store_true", help="print one JSON object")
    quality.add_argument(
        "--write-results",
        type=Path,
        metavar="FILE",
        help="also write the Markdown tables (docs/results.md)",
    )
    quality.add_argument(
        "--report",
        type=Path,
        metavar="DIR",
        help="write results.md with the tables and one PNG plot per scenario here",
    )
    quality.add_argument(
        "--scenario",
        action="append",
        metavar="NAME",
        help="run only this bench quality scenario of the list below (repeatable; default "
        "all; the sweep then needs --draws)",
    )
    quality.add_argument(
        "--draws",
        type=non_negative_int,
        metavar="N",
        help="robustness draws (default 100 for all scenarios, 0 with --scenario)",
    )
    gw = bsub.add_parser(
        "gateway", help="what a cycle of N tank loops costs the gateway, beside the raw floor"
    )
    gw.add_argument(
        "--loops",
        type=positive_int,
        action="append",
        help="loop count of a run (repeatable; default 1, 10 and 100)",
    )
    gw.add_argument("--duration", type=positive_float, default=10.0, help="measured s per block")
    gw.add_argument(
        "--warmup",
        type=positive_float,
        default=8.0,
        help=(
            "settling s per block (8: past the controller noise estimator's first block, "
            "64 cycles = 6.4 s at the 100 ms period, which costs more per cycle)"
        ),
    )
    gw.add_argument(
        "--blocks", type=positive_int, default=3, help="interleaved gateway/floor blocks"
    )
    gw.add_argument(
        "--layout",
        choices=("3req", "fc23", "1req"),
        default="3req",
        help="3req: the tank file as shipped; fc23: write_read = 'fc23' (2 requests); "
        "1req: measurements mirrored into holding registers (1 request)",
    )
    gw.add_argument(
        "--baseline",
        type=Path,
        metavar="DIR",
        help="also run the gateway of another checkout (its apc_gateway on PYTHONPATH)",
    )
    gw.add_argument("--no-telemetry", action="store_true", help="no Zenoh session")
    fleet = bsub.add_parser(
        "fleet", help="G gateways of L loops behind one router, in network namespaces (root)"
    )
    fleet.add_argument(
        "--gateways",
        type=_whole_in(1, 90),
        default=10,
        help="gateway processes (1..90: one /24 holds their and their PLCs' addresses)",
    )
    fleet.add_argument("--loops", type=positive_int, default=10, help="loops per gateway")
    fleet.add_argument("--duration", type=positive_float, default=30.0, help="measured s")
    fleet.add_argument(
        "--outage", type=positive_float, default=3.0, help="s the router stays killed"
    )
    fleet.add_argument(
        "--delay-ms",
        type=_bounded(0.0, 10_000.0, "ms"),
        default=0.0,
        help="netem delay on the router's link, each way",
    )
    fleet.add_argument(
        "--loss-pct",
        type=_bounded(0.0, 100.0, "%"),
        default=0.0,
        help="netem loss on the router's link, each way",
    )
    fleet.add_argument("--layout", choices=("3req", "fc23"), default="fc23")
    fleet.add_argument("--json", action="store_true", help="print one JSON object")
    gw.add_argument("--json", action="store_true", help="print one JSON object")


def run_bench(args: argparse.Namespace) -> int:
    """Run the benchmark ``args.bench``; return the exit code."""
    return {
        "controller": _controller,
        "quality": _quality,
        "gateway": _gateway,
        "fleet": _fleet,
    }[args.bench](args)


def _controller(args: argparse.Namespace) -> int:
    from apc_gateway.bench.controller import run_controller_bench

    results = run_controller_bench(args.samples, with_mpc=not args.no_mpc)
    if args.json:
        print(json.dumps({"cases": [c.as_json() for c in results]}))
        return 0
    print("One full adaptive MIMO-APC step (MRLS + supervision, E/G/H, driver, law, limits),")
    print("closed loop, median over the timed samples (first 10 % dropped as warm-up).")
    head = ("case", "APC us", "APC p90", "MPC us", "MPC public", "APC/MPC")
    print("{:34s} {:>8s} {:>8s} {:>8s} {:>10s} {:>8s}".format(*head))
    for c in results:
        mpc = "-" if c.mpc_step_us_median is None else f"{c.mpc_step_us_median:8.2f}"
        pub = (
            "-"
            if c.mpc_public_api_step_us_median is None
            else f"{c.mpc_public_api_step_us_median:10.2f}"
        )
        ratio = "-" if c.ratio is None else f"{c.ratio:8.3f}"
        apc, p90 = c.apc_step_us_median, c.apc_step_us_p90
        print(f"{c.name:34s} {apc:8.2f} {p90:8.2f} {mpc:>8s} {pub:>10s} {ratio:>8s}")
    print("MPC: condensed QP, horizon 10, same box, OSQP warm-started; 'MPC us' drives OSQP's")
    print("compiled solver directly, 'MPC public' goes through osqp's public API; the ratio is")
    print("against the faster one.")
    return 0


def _quality(args: argparse.Namespace) -> int:
    from apc_gateway.offline.quality import (
        SCENARIOS,
        render_results_md,
        run_quality,
        scenario_events,
    )
    from apc_gateway.offline.report import write_quality_report

    unknown = [n for n in args.scenario or () if n not in SCENARIOS]
    if unknown:
        message = unknown_scenario_message(unknown[0], "bench quality")
        print(f"apc-gateway bench quality: {message}", file=sys.stderr)
        return 2
    scenarios = list(dict.fromkeys(args.scenario)) if args.scenario else None
    try:  # fail before the long run, not after it
        if args.report is not None:
            args.report.mkdir(parents=True, exist_ok=True)
        if args.write_results is not None and args.write_results.is_dir():
            raise IsADirectoryError(f"{args.write_results} is a directory")
    except OSError as exc:
        print(f"apc-gateway bench quality: cannot write the report: {exc}", file=sys.stderr)
        return 2
    traces: dict | None = {} if args.report is not None else None
    details: dict = {}
    started = time.monotonic()

    def progress(line: str) -> None:
        print(f"[{time.monotonic() - started:6.0f} s] {line}", file=sys.stderr, flush=True)

    result = run_quality(
        scenarios, robustness_draws=args.draws, traces=traces, details=details, progress=progress
    )
    markdown = render_results_md(result, details)
    try:
        if args.report is not None and traces is not None:
            written = write_quality_report(args.report, markdown, traces, scenario_events())
            print(f"report written to {written}", file=sys.stderr)
        if args.write_results is not None:
            args.write_results.write_text(markdown, encoding="utf-8")
    except OSError as exc:
        print(f"apc-gateway bench quality: cannot write the report: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(markdown)
    return 0


def _gateway(args: argparse.Namespace) -> int:
    from apc_gateway.bench.gateway import run_gateway_bench

    counts = tuple(args.loops or (1, 10, 100))
    if args.baseline is not None and not (args.baseline / "apc_gateway").is_dir():
        print(
            f"apc-gateway bench gateway: --baseline {args.baseline}: not a checkout (no "
            "apc_gateway directory in it)",
            file=sys.stderr,
        )
        return 2
    runs = run_gateway_bench(
        counts,
        args.duration,
        telemetry=not args.no_telemetry,
        layout=args.layout,
        warmup_s=args.warmup,
        blocks=args.blocks,
        baseline=args.baseline,
    )
    if args.json:
        print(json.dumps({"runs": [r.as_json() for r in runs]}))
        return 0
    print(
        f"N tank loops in AUTO at a 100 ms period, layout {args.layout}, telemetry "
        f"{'off' if args.no_telemetry else 'on'}; the gateway and the raw-client floor (same "
        f"requests) pinned to one core in {args.blocks} interleaved blocks, the responders "
        "to another; CPU per cycle = process CPU / cycles (medians over the blocks)"
    )
    head = ["loops", "req/cyc", "CPU us", "floor us", "x floor", "I/O us", "I/O x fl"]
    head += ["loops/core", "missed"]
    head += ["lat p50", "lat p99", "jit p50", "jit p99"]
    if args.baseline is not None:
        head += ["before us", "x before"]
    print(" ".join(f"{h:>10s}" for h in head))
    for r in runs:
        row = [f"{r.loops:10d}", f"{r.requests_per_cycle:10.2f}", f"{r.cpu_us_per_cycle:10.0f}"]
        row += [f"{r.floor_cpu_us_per_cycle:10.0f}", f"{r.ratio:10.2f}"]
        row += [f"{r.io_cpu_us_per_cycle:10.0f}", f"{r.io_ratio:10.2f}"]
        row += [f"{r.loops_per_core:10.0f}", f"{r.missed_cycles:10d}"]
        row += [f"{v:10.2f}" for v in (r.latency_p50_ms, r.latency_p99_ms)]
        row += [f"{v:10.2f}" for v in (r.jitter_p50_ms, r.jitter_p99_ms)]
        if r.baseline_cpu_us_per_cycle is not None:
            b = r.baseline_cpu_us_per_cycle
            row += [f"{b:10.0f}", f"{r.cpu_us_per_cycle / b:10.2f}"]
        print(" ".join(row))
    print("(ms for latency = read -> compute -> write, jitter = start after the deadline;")
    print(" I/O = the loops' adapters alone: the same requests on the same deadlines, no")
    print(" validation, controller or telemetry; loops/core = 100 ms / CPU per cycle;")
    print(" a shared machine: compare within a run)")
    return 0


def _fleet(args: argparse.Namespace) -> int:
    from apc_gateway.bench.fleet import run_fleet_bench

    try:
        result = run_fleet_bench(
            args.gateways,
            args.loops,
            duration_s=args.duration,
            outage_s=args.outage,
            delay_ms=args.delay_ms,
            loss_pct=args.loss_pct,
            layout=args.layout,
        )
    except KeyboardInterrupt:
        print("apc-gateway bench fleet: interrupted (namespaces removed)", file=sys.stderr)
        return 130
    except RuntimeError as exc:  # a process of the fleet did not start
        print(f"apc-gateway bench fleet: {exc}", file=sys.stderr)
        return 1
    except subprocess.CalledProcessError as exc:  # ip/tc refused (e.g. no netem module)
        command = " ".join(str(a) for a in exc.cmd)
        print(
            f"apc-gateway bench fleet: {command!r} failed (exit {exc.returncode})",
            file=sys.stderr,
        )
        return 1
    if "skipped" in result:
        print(f"apc-gateway bench fleet: skipped: {result['skipped']}", file=sys.stderr)
        if args.json:
            print(json.dumps(result))
        return 0
    if args.json:
        print(json.dumps(result))
        return 0
    width = max(len(k) for k in result)
    for key, value in result.items():
        shown = f"{value:.2f}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {shown}")
    return 0

"""Command line of apc-gateway (the composition root that picks concrete classes).

``apc-gateway simulate``          offline closed loop against in-process plant models
``apc-gateway bench controller``  time one adaptive MIMO-APC step (and a reference MPC)

A user mistake (a bad argument) prints one line naming what was wrong and exits 2; no
traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

__all__ = ["main"]


class UsageError(ValueError):
    """A command-line argument is wrong (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message}")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="apc-gateway", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sim = sub.add_parser(
        "simulate",
        help="offline closed loop: MIMO-APC against the drone and a coupled ARX plant",
    )
    sim.add_argument(
        "--plant", choices=("drone", "arx", "all"), default="all", help="which plant (default all)"
    )
    sim.add_argument("--json", action="store_true", help="print one JSON object")

    bench = sub.add_parser("bench", help="benchmarks (figures, not tests)")
    bsub = bench.add_subparsers(dest="bench", required=True, parser_class=_Parser)
    ctrl = bsub.add_parser("controller", help="median time of one full adaptive step")
    ctrl.add_argument("--samples", type=_positive_int, default=5000, help="timed steps per case")
    ctrl.add_argument("--no-mpc", action="store_true", help="skip the OSQP reference MPC")
    ctrl.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _cmd_simulate(args: argparse.Namespace) -> int:
    from apc_gateway.offline import arx_scenario, drone_scenario, run_closed_loop, summarize

    scenarios = {
        "drone": (
            "drone flight, 4 waypoints x 12 s, fixed paper model (eqs. 43-47)",
            drone_scenario,
        ),
        "arx": (
            "coupled 2x2 ARX plant, 5 setpoint steps x 60 s, adaptive from a 30 %-wrong prior",
            arx_scenario,
        ),
    }
    chosen = list(scenarios) if args.plant == "all" else [args.plant]
    report: dict[str, object] = {}
    for key in chosen:
        title, factory = scenarios[key]
        ctrl, plant, setpoints = factory()
        result = run_closed_loop(ctrl, plant, setpoints)
        rows = summarize(result)
        report[key] = {
            "scenario": title,
            "duration_s": float(result.t[-1] + result.sample_time),
            "sample_time_s": result.sample_time,
            "covariance_resets": result.resets,
            "outputs": [row.__dict__ for row in rows],
        }
        if not args.json:
            print(f"{key}: {title}")
            print(
                f"  T = {result.sample_time:g} s, {len(result.t)} samples, "
                f"covariance resets {result.resets}; indices are T*sum over the whole run"
            )
            head = ("output", "ISE", "IAE", "ITAE", "overshoot %", "final |e|")
            print("  {:8s} {:>10s} {:>10s} {:>11s} {:>12s} {:>10s}".format(*head))
            for row in rows:
                print(
                    f"  {row.name:8s} {row.ise:10.4f} {row.iae:10.4f} {row.itae:11.3f} "
                    f"{row.overshoot_pct:12.3f} {row.final_error:10.2e}"
                )
    if args.json:
        print(json.dumps(report))
    return 0


def _cmd_bench_controller(args: argparse.Namespace) -> int:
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    if args.command == "simulate":
        return _cmd_simulate(args)
    if args.command == "bench" and args.bench == "controller":
        return _cmd_bench_controller(args)
    print(f"apc-gateway: unknown command {args.command!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

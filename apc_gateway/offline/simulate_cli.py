"""``apc-gateway simulate``: a loop file (or the built-in demo) against an in-process plant."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from apc_gateway.scenarios import names_for, unknown_scenario_message
from apc_gateway.simulate_parser import add_simulate_parser

__all__ = ["add_simulate_parser", "run_simulate"]


def _cmd_simulate_config(args: argparse.Namespace) -> int:
    import asyncio

    from apc_gateway.config import ConfigError, load_loop_config
    from apc_gateway.offline import summarize
    from apc_gateway.offline.loop_sim import simulate_loop
    from apc_gateway.offline.report import write_report
    from apc_gateway.offline.scenario import load_scenario

    if args.scenario is None:
        print("apc-gateway simulate: a loop file needs --scenario NAME", file=sys.stderr)
        return 2
    is_file = args.scenario.endswith(".toml") or Path(args.scenario).exists()
    if not is_file and args.scenario not in names_for("simulate"):
        message = unknown_scenario_message(args.scenario, "simulate")
        print(f"apc-gateway simulate: {message}", file=sys.stderr)
        return 2
    try:
        cfg = load_loop_config(args.config)
        scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        return 2
    plant = args.plant or scenario.plant
    model = None
    notes: list[str] = []
    linear = plant == "identified" or plant.startswith("arx:")
    if linear:
        from apc_gateway.offline.loop_sim import arx_plant_for

        try:
            model = arx_plant_for(
                cfg,
                "identified" if plant == "identified" else plant[4:],
                noise_std=scenario.noise_std if plant == "identified" else None,
                seed=scenario.seed,
            )
        except ValueError as exc:
            print(f"apc-gateway simulate: {exc}", file=sys.stderr)
            return 2
        valves = [ev for ev in scenario.events if ev.flow_ratios]
        if valves:  # a linear model has no valves: the scenario's other events still apply
            scenario = scenario.model_copy(
                update={"events": [ev for ev in scenario.events if not ev.flow_ratios]}
            )
            notes.append(f"{len(valves)} flow-ratio event(s) left out: the plant is a linear model")
    elif plant != scenario.plant:
        print(
            f"apc-gateway simulate: --plant {plant} does not match scenario "
            f"{scenario.name!r}, which is for the {scenario.plant}",
            file=sys.stderr,
        )
        return 2
    if cfg.controller.prior is None and any(ev.mode == "AUTO" for ev in scenario.events):
        notes.append(
            "the loop file has no [controller.prior]: AUTO is refused (apc-gateway steptest, "
            "then apc-gateway identify --write)"
        )
    try:
        result, loop = asyncio.run(simulate_loop(cfg, scenario, model))
    except ValueError as exc:  # e.g. the loop file's signals do not fit the plant
        print(f"apc-gateway simulate: {exc}", file=sys.stderr)
        return 2
    rows = summarize(result)
    report = {
        "config": str(args.config),
        "scenario": scenario.name,
        "plant": plant,
        "notes": notes,
        "duration_s": scenario.duration_s,
        "sample_time_s": result.sample_time,
        "final_mode": loop.status.mode.name,
        "covariance_resets": result.resets,
        "outputs": [row.__dict__ for row in rows],
    }
    if args.report is not None:
        try:
            marks = [
                (ev.t, ", ".join(f"{k} {v:g}" for k, v in ev.flow_ratios.items()))
                for ev in scenario.sorted_events()
                if ev.flow_ratios
            ] + [
                (
                    ev.t,
                    ", ".join(
                        f"{k} {v:+g}" if v else f"{k} offset cleared"
                        for k, v in ev.output_disturbance.items()
                    ),
                )
                for ev in scenario.sorted_events()
                if ev.output_disturbance
            ]
            report["report"] = str(write_report(args.report, report, result, marks))
        except OSError as exc:
            print(f"apc-gateway simulate: cannot write the report: {exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(report))
        return 0
    print(
        f"{args.config} on {plant}, scenario {scenario.name!r}: "
        f"{len(result.t)} cycles of {result.sample_time:g} s, final mode "
        f"{loop.status.mode.name}, covariance resets {result.resets}"
    )
    head = ("output", "ISE", "IAE", "ITAE", "overshoot %", "final |e|")
    print("  {:8s} {:>10s} {:>10s} {:>11s} {:>12s} {:>10s}".format(*head))
    for row in rows:
        print(
            f"  {row.name:8s} {row.ise:10.4f} {row.iae:10.4f} {row.itae:11.3f} "
            f"{row.overshoot_pct:12.3f} {row.final_error:10.2e}"
        )
    for note in notes:
        print(f"note: {note}")
    if args.report is not None:
        print(f"report written to {report['report']}")
    return 0


def run_simulate(args: argparse.Namespace) -> int:
    """Run ``simulate``: a loop file with ``--scenario``, or the built-in demo; exit code."""
    from apc_gateway.offline import arx_scenario, drone_scenario, run_closed_loop, summarize

    if args.config is not None:
        return _cmd_simulate_config(args)
    if args.plant == "quadtank" or args.scenario or args.report:
        print(
            "apc-gateway simulate: --scenario, --report and --plant quadtank need a loop file",
            file=sys.stderr,
        )
        return 2
    if args.plant is not None and (args.plant == "identified" or args.plant.startswith("arx:")):
        print(
            f"apc-gateway simulate: --plant {args.plant} needs a loop file (and --scenario): "
            "without one the plant is drone, arx or all",
            file=sys.stderr,
        )
        return 2
    args.plant = args.plant or "all"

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

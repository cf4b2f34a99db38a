"""Command line of apc-gateway.

``apc-gateway run FILE...``       run control loops (one loop file each) until SIGTERM
``apc-gateway health --file F``   exit 0 if a running gateway's health file is fresh
``apc-gateway check FILE...``     validate loop files without connecting
``apc-gateway schema``            JSON Schema of the loop file format
``apc-gateway demo``              the quadruple tank, emulated, under MIMO-APC control
``apc-gateway tail``              live table of the loops' Zenoh telemetry
``apc-gateway router``            the Zenoh router of a fleet of gateways
``apc-gateway cmd SITE/LOOP ...``  operator command (mode, setpoint, ack, reset-covariance)
``apc-gateway status [SITE/LOOP]`` state of loops (mode, setpoints, CV/MV, model health)
``apc-gateway events [SITE/LOOP]`` recent events the gateways still buffer
``apc-gateway historian``         record every loop's telemetry and events (SQLite, PostgreSQL)
``apc-gateway export SITE/LOOP``  a loop's history as a data file (CSV with units)
``apc-gateway hmi``               the web HMI (overview, faceplates, alarms, audit log)
``apc-gateway hmi-user add NAME`` the HMI's users file (roles, hashed passwords)
``apc-gateway simulate``          offline closed loop against in-process plant models
``apc-gateway steptest LOOP``     step test of a loop's inputs in TEST mode, to a data file
``apc-gateway identify DATA``     fit the loop's model to a data file; --write the prior
``apc-gateway record SITE/LOOP``  a running loop's telemetry to a data file
``apc-gateway bench controller``  time one adaptive MIMO-APC step (and a reference MPC)
``apc-gateway bench gateway``     gateway CPU per cycle beside the raw-client floor

A user mistake (a bad argument) prints one line naming what was wrong and exits 2; no
traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from apc_gateway.scenarios import help_epilog, names_for, unknown_scenario_message

__all__ = ["main"]


class UsageError(ValueError):
    """A command-line argument is wrong (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message}")


def _int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: a whole number ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


_positive_int = _int_at_least(1)
_non_negative_int = _int_at_least(0)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("apc-gateway")
    except PackageNotFoundError:  # running from a checkout without an install
        return "unknown"


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="apc-gateway", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"apc-gateway {_version()}")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="log level (logs go to stderr)",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run control loops until SIGTERM/SIGINT")
    run.add_argument("files", nargs="+", metavar="FILE", help="loop files (TOML)")
    run.add_argument(
        "--speed",
        type=_positive_float,
        default=1.0,
        help="plant seconds per wall second (only against an emulator at --speed)",
    )
    run.add_argument("--state-dir", type=Path, help="directory for persisted controller states")
    run.add_argument("--no-telemetry", action="store_true", help="publish nothing")
    run.add_argument(
        "--metrics",
        metavar="HOST:PORT",
        help="serve Prometheus metrics on this loopback address, e.g. 127.0.0.1:9108 "
        "(off by default; docs/metrics.md)",
    )
    run.add_argument(
        "--health-file",
        "--file",
        dest="health_file",
        type=Path,
        metavar="PATH",
        help="touch PATH while every loop completes on-time cycles with its PLC "
        "(checked by 'apc-gateway health'; systemd's NOTIFY_SOCKET is used when set)",
    )

    health = sub.add_parser(
        "health",
        help="exit 0 if the health file of a running gateway is fresh (container HEALTHCHECK)",
    )
    health.add_argument(
        "--health-file",
        "--file",
        dest="file",
        type=Path,
        required=True,
        metavar="PATH",
        help="the --health-file of 'run' (--file is the same option)",
    )
    health.add_argument(
        "--max-age",
        type=_positive_float,
        default=10.0,
        metavar="S",
        help="largest accepted age of the file in seconds (default 10)",
    )

    check = sub.add_parser("check", help="validate loop files without connecting")
    check.add_argument("files", nargs="+", metavar="FILE")

    sub.add_parser("schema", help="print the JSON Schema of the loop file format")

    certs = sub.add_parser("certs", help="create an OPC UA client certificate and key")
    certs.add_argument("--cert", type=Path, required=True, help="certificate file (.der or .pem)")
    certs.add_argument("--key", type=Path, required=True, help="private key file (PEM, 0600)")
    certs.add_argument("--uri", required=True, help="application URI (the loop file's)")
    certs.add_argument(
        "--host", default=None, help="host name in the certificate (default: this host)"
    )
    certs.add_argument("--days", type=_positive_int, default=365, help="validity in days")
    certs.add_argument("--force", action="store_true", help="overwrite existing files")

    demo = sub.add_parser("demo", help="quadruple tank (emulated) under MIMO-APC control")
    demo.add_argument("--speed", type=_positive_float, default=25.0, help="emulator speed")
    demo.add_argument("--out", type=Path, default=Path("out"), help="where the plot goes")
    demo.add_argument("--no-plot", action="store_true", help="skip the PNG plot")

    tail = sub.add_parser("tail", help="print live telemetry of the loops")
    tail.add_argument("--site", help="only this site")
    tail.add_argument("--loop", help="only this loop")
    tail.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint of a gateway (default tcp/127.0.0.1:7447; repeatable)",
    )
    tail.add_argument("--count", type=_positive_int, help="stop after this many records")
    tail.add_argument("--duration", type=_positive_float, help="stop after this many seconds")
    tail_fmt = tail.add_mutually_exclusive_group()
    tail_fmt.add_argument(
        "--json", action="store_true", help="one JSON object a line (telemetry, events, alive)"
    )
    tail_fmt.add_argument(
        "--csv",
        action="store_true",
        help="the telemetry of one loop (--site and --loop) as a data file on stdout "
        "(docs/datafile.md; like 'record --out -')",
    )
    tail.add_argument("--config", metavar="FILE", help="zenoh client configuration (TLS, identity)")

    router = sub.add_parser(
        "router", help="a Zenoh router the gateways and the consoles connect to (the fleet)"
    )
    router.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (default tcp/0.0.0.0:7447, or the config file's; repeatable)",
    )
    router.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="another router (repeatable)"
    )
    router.add_argument(
        "--config",
        metavar="FILE",
        help="a Zenoh JSON5 file: TLS, mTLS, access control (deploy/zenoh/router-tls-acl.json5)",
    )
    router.add_argument(
        "--multicast-scouting", action="store_true", help="announce the router by UDP multicast"
    )
    from apc_gateway.console.cli import add_console_parsers

    add_console_parsers(sub)
    from apc_gateway.historian.cli import add_historian_parsers

    add_historian_parsers(sub)
    from apc_gateway.hmi.cli import add_hmi_parsers

    add_hmi_parsers(sub)
    from apc_gateway.commissioning.cli import add_commissioning_parsers

    add_commissioning_parsers(sub)

    sim = sub.add_parser(
        "simulate",
        help="offline closed loop: a loop file against an in-process plant model",
        epilog=help_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sim.add_argument(
        "config",
        nargs="?",
        type=Path,
        help="loop file to try (with --scenario); without it the built-in demo runs",
    )
    sim.add_argument(
        "--plant",
        type=_plant_choice,
        default=None,
        metavar="PLANT",
        help="plant model. With a loop file: quadtank or drone (default the scenario's), "
        "identified (the loop file's [controller.prior] as the plant) or arx:MODEL.toml (an "
        "ARX model file, e.g. a pessimistic one); without: drone, arx or all",
    )
    sim.add_argument(
        "--scenario",
        metavar="NAME",
        help="a simulate scenario of the list below, or a scenario file (.toml)",
    )
    sim.add_argument("--report", type=Path, help="write a Markdown report and a PNG plot here")
    sim.add_argument("--json", action="store_true", help="print one JSON object")

    bench = sub.add_parser("bench", help="benchmarks (figures, not tests)")
    bsub = bench.add_subparsers(dest="bench", required=True, parser_class=_Parser)
    ctrl = bsub.add_parser("controller", help="median time of one full adaptive step")
    ctrl.add_argument("--samples", type=_positive_int, default=5000, help="timed steps per case")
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
        type=_non_negative_int,
        metavar="N",
        help="robustness draws (default 100 for all scenarios, 0 with --scenario)",
    )
    gw = bsub.add_parser(
        "gateway", help="what a cycle of N tank loops costs the gateway, beside the raw floor"
    )
    gw.add_argument(
        "--loops",
        type=_positive_int,
        action="append",
        help="loop count of a run (repeatable; default 1, 10 and 100)",
    )
    gw.add_argument("--duration", type=_positive_float, default=10.0, help="measured s per block")
    gw.add_argument("--warmup", type=_positive_float, default=3.0, help="settling s per block")
    gw.add_argument(
        "--blocks", type=_positive_int, default=3, help="interleaved gateway/floor blocks"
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
    fleet.add_argument("--gateways", type=_positive_int, default=10, help="gateway processes")
    fleet.add_argument("--loops", type=_positive_int, default=10, help="loops per gateway")
    fleet.add_argument("--duration", type=_positive_float, default=30.0, help="measured s")
    fleet.add_argument(
        "--outage", type=_positive_float, default=3.0, help="s the router stays killed"
    )
    fleet.add_argument(
        "--delay-ms", type=float, default=0.0, help="netem delay on the router's link, each way"
    )
    fleet.add_argument(
        "--loss-pct", type=float, default=0.0, help="netem loss on the router's link, each way"
    )
    fleet.add_argument("--layout", choices=("3req", "fc23"), default="fc23")
    fleet.add_argument("--json", action="store_true", help="print one JSON object")
    gw.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _plant_choice(text: str) -> str:
    if text in ("quadtank", "drone", "arx", "all", "identified"):
        return text
    if text.startswith("arx:") and len(text) > 4:
        return text
    raise argparse.ArgumentTypeError(
        f"{text!r}: expected quadtank, drone, arx, all, identified or arx:MODEL.toml"
    )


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


def _cmd_simulate(args: argparse.Namespace) -> int:
    from apc_gateway.offline import arx_scenario, drone_scenario, run_closed_loop, summarize

    if args.config is not None:
        return _cmd_simulate_config(args)
    if args.plant == "quadtank" or args.scenario or args.report:
        print(
            "apc-gateway simulate: --scenario, --report and --plant quadtank need a loop file",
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


def _cmd_check(args: argparse.Namespace) -> int:
    from apc_gateway.config import ConfigError, load_loop_config
    from apc_gateway.config.checks import conflicts, errors_for, notes_for
    from apc_gateway.config.loader import cut

    bad = False
    loaded = []
    for path in args.files:
        try:
            cfg = load_loop_config(path)
        except ConfigError as exc:
            bad = True
            for line in exc.errors:
                print(line, file=sys.stderr)
            continue
        from apc_gateway.app import build_adapter

        problems = errors_for(cfg, path=path)
        try:
            build_adapter(cfg, Path(path).parent)  # request plan and node ids; no connection
        except ValueError as exc:
            problems.append(f"{path}: plant: {cut(str(exc), 300)}")
        if problems:
            bad = True
            print("\n".join(problems), file=sys.stderr)
            continue
        loaded.append((cfg, Path(path)))
        print(
            f"{path}: ok (loop {cfg.name!r}, {len(cfg.outputs)} outputs, {len(cfg.inputs)} "
            f"inputs, {cfg.plant.protocol}, period {cfg.period_s:g} s)"
        )
        for line in notes_for(cfg, path=path):
            print(line)
        for line in _warnings(cfg, Path(path), 1.0, files=True):
            print(line, file=sys.stderr)
    for line in conflicts(loaded):
        bad = True
        print(line, file=sys.stderr)
    return 2 if bad else 0


def _warnings(cfg: object, path: Path, speed: float, *, files: bool) -> list[str]:
    """The risk warnings of a loop file; with ``files`` also its unusable secrets/certs."""
    from apc_gateway.config.checks import warnings_for

    lines = warnings_for(cfg, path=path, speed=speed)  # type: ignore[arg-type]
    if files:  # run refuses to start on these; check only says so (files may be elsewhere)
        from apc_gateway.certs import check_certificates
        from apc_gateway.config.loader import cut
        from apc_gateway.secrets import check_secrets

        for problem in check_secrets(cfg, path.parent) + check_certificates(cfg, path.parent):  # type: ignore[arg-type]
            lines.append(f"{path}: warning: {cut(problem, 300)} (run refuses to start)")
    return lines


def _cmd_certs(args: argparse.Namespace) -> int:
    import socket

    from apc_gateway.certs import create_client_certificate

    try:
        create_client_certificate(
            args.cert,
            args.key,
            application_uri=args.uri,
            hostname=args.host or socket.gethostname(),
            days=args.days,
            overwrite=args.force,
        )
    except FileExistsError as exc:
        there = next((p for p in (args.cert, args.key) if p.exists()), None)
        message = f"{there} exists (add --force to replace it)" if there else str(exc)
        print(f"apc-gateway certs: {message}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"apc-gateway certs: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.cert} and {args.key} (0600) for {args.uri}")
    return 0


def _preflight(specs: Sequence[object]) -> list[str]:
    """Problems that must stop a start: unusable secrets and certificates, bad node ids."""
    from apc_gateway.app import build_adapter
    from apc_gateway.certs import check_certificates
    from apc_gateway.secrets import check_secrets

    problems: list[str] = []
    for spec in specs:
        cfg, path = spec.config, spec.path  # type: ignore[attr-defined]
        base = path.parent
        problems += [f"{path}: {p}" for p in check_secrets(cfg, base)]
        problems += [f"{path}: {p}" for p in check_certificates(cfg, base)]
        try:
            build_adapter(cfg, base)  # builds the request plan; connects nothing
        except ValueError as exc:
            problems.append(f"{path}: plant: {exc}")
    return problems


def _cmd_schema(args: argparse.Namespace) -> int:
    from apc_gateway.config import config_json_schema

    print(json.dumps(config_json_schema(), indent=2))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    import asyncio

    from apc_gateway.app import LoopSpec, install_stop_handlers, run_service
    from apc_gateway.config import ConfigError, load_loop_configs
    from apc_gateway.metrics import compose
    from apc_gateway.service_health import ServiceHealth

    try:
        configs = load_loop_configs(args.files)
    except ConfigError as exc:
        for line in exc.errors:
            print(line, file=sys.stderr)
        return 2
    if args.state_dir is not None:
        try:
            args.state_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        except FileExistsError:
            print(f"apc-gateway: --state-dir {args.state_dir}: not a directory", file=sys.stderr)
            return 2
        except OSError as exc:
            print(
                f"apc-gateway: --state-dir {args.state_dir}: cannot create it "
                f"({exc.strerror or exc})",
                file=sys.stderr,
            )
            return 2
        if not args.state_dir.is_dir():
            print(f"apc-gateway: --state-dir {args.state_dir}: not a directory", file=sys.stderr)
            return 2
    if args.health_file is not None and not args.health_file.parent.is_dir():
        print(
            f"apc-gateway: --health-file {args.health_file}: "
            f"{args.health_file.parent} is not a directory",
            file=sys.stderr,
        )
        return 2
    specs = [LoopSpec(c, Path(p)) for c, p in zip(configs, args.files, strict=True)]
    from apc_gateway.config.checks import conflicts, errors_for

    problems = [e for sp in specs for e in errors_for(sp.config, path=sp.path)]
    problems += [
        f"{sp.path}: controller.prior: missing: the loop has no model to control with "
        "(apc-gateway steptest, then apc-gateway identify --write; docs/commissioning.md)"
        for sp in specs
        if sp.config.controller.prior is None
    ]
    problems += conflicts([(sp.config, sp.path) for sp in specs]) + _preflight(specs)
    if problems:
        for line in problems:
            print(line, file=sys.stderr)
        return 2
    for spec in specs:  # legal but risky: logged at every start, judged at this --speed
        for line in _warnings(spec.config, spec.path, args.speed, files=False):
            logging.getLogger("apc_gateway.cli").warning("%s", line.replace(": warning: ", ": ", 1))
    metrics = server = None
    loops_out: list = []
    if args.metrics is not None:
        from apc_gateway.metrics import GatewayMetrics, MetricsServer, parse_listen

        try:
            host, port = parse_listen(args.metrics)
        except ValueError as exc:
            print(f"apc-gateway: --metrics {exc}", file=sys.stderr)
            return 2
        metrics = GatewayMetrics(loops_out)
        try:
            server = MetricsServer(metrics, host, port)
        except OSError as exc:
            print(
                f"apc-gateway: --metrics {args.metrics}: cannot listen ({exc.strerror or exc})",
                file=sys.stderr,
            )
            return 2
        logging.getLogger("apc_gateway.cli").info(
            "Prometheus metrics on http://%s:%d/metrics", *server.address
        )
    health = ServiceHealth.from_environment(
        {c.name: c.period_s / args.speed for c in configs}, health_file=args.health_file
    )

    class _StopEvent(asyncio.Event):
        """Sends STOPPING=1 before the loops see the stop (set from the signal handler)."""

        def set(self) -> None:
            if not self.is_set():
                health.stopping()
            super().set()

    async def main_async() -> None:
        stop = _StopEvent()
        install_stop_handlers(stop)
        await run_service(
            specs,
            stop=stop,
            speed=args.speed,
            state_dir=args.state_dir,
            telemetry=not args.no_telemetry,
            on_cycle=compose(
                health.on_cycle if health.active else None,
                metrics.observe if metrics is not None else None,
            ),
            loops_out=loops_out,
        )

    health.start()
    try:
        asyncio.run(main_async())
    except RuntimeError as exc:  # e.g. TelemetryError: the zenoh listener cannot open
        print(f"apc-gateway: {exc}", file=sys.stderr)
        return 1
    finally:
        health.stopping()
        health.close()
        if server is not None:
            server.close()
    return 0


def _cmd_health(args: argparse.Namespace) -> int:
    from apc_gateway.service_health import check_health_file

    report = check_health_file(args.file, args.max_age)
    print(report.message, file=sys.stdout if report.ok else sys.stderr)
    return 0 if report.ok else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from apc_gateway.demo import run_demo

    return run_demo(speed=args.speed, out_dir=args.out, plot_png=not args.no_plot)


def _cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from apc_gateway.telemetry.router import RouterSettings, run_router
    from apc_gateway.telemetry.zenoh_sink import TelemetryError

    listen = tuple(args.listen) if args.listen else None
    try:
        settings = RouterSettings(
            listen=listen if listen or args.config else ("tcp/0.0.0.0:7447",),
            connect=tuple(args.connect or ()),
            config_file=args.config,
            multicast_scouting=args.multicast_scouting,
        )
    except ValueError as exc:
        print(f"apc-gateway router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        run_router(settings, stop)
    except TelemetryError as exc:
        print(f"apc-gateway router: {exc}", file=sys.stderr)
        return 1
    return 0


def _cmd_tail(args: argparse.Namespace) -> int:
    import asyncio

    if args.csv:
        from apc_gateway.console.cli import record_to

        if args.site is None or args.loop is None:
            print("apc-gateway tail: --csv needs --site and --loop (one loop)", file=sys.stderr)
            return 2
        args.timeout = None
        code, stats = record_to("tail", args, args.site, args.loop, sys.stdout, wildcard=False)
        return code if stats is None else (0 if not stats.missed else 1)

    from apc_gateway.telemetry.tail import tail
    from apc_gateway.telemetry.zenoh_sink import ZenohSettings

    try:
        default = [] if args.config else ["tcp/127.0.0.1:7447"]
        settings = ZenohSettings(
            mode="client",
            connect=tuple(args.connect or default),
            listen=(),
            config_file=args.config,
        )
    except ValueError as exc:
        print(f"apc-gateway tail: --connect: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(
            tail(
                settings,
                args.site,
                args.loop,
                max_records=args.count,
                duration=args.duration,
                json_lines=args.json,
                out=sys.stdout,
            )
        )
    except KeyboardInterrupt:
        return 0
    except ValueError as exc:  # e.g. a --site or --loop that is not a valid name
        print(f"apc-gateway tail: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"apc-gateway tail: {exc}", file=sys.stderr)
        return 1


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


def _cmd_bench_quality(args: argparse.Namespace) -> int:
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


def _cmd_bench_gateway(args: argparse.Namespace) -> int:
    from apc_gateway.bench.gateway import run_gateway_bench

    counts = tuple(args.loops or (1, 10, 100))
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


def _cmd_bench_fleet(args: argparse.Namespace) -> int:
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


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help, --version
        return exc.code if isinstance(exc.code, int) else 0
    logging.basicConfig(
        level=args.log_level,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if args.log_level != "DEBUG":
        # the libraries log every refused request and reconnection attempt themselves;
        # our adapters log those once, on the edge
        for noisy in ("asyncua", "pymodbus"):
            logging.getLogger(noisy).setLevel(logging.ERROR)
    commands = {
        "run": _cmd_run,
        "health": _cmd_health,
        "check": _cmd_check,
        "schema": _cmd_schema,
        "certs": _cmd_certs,
        "demo": _cmd_demo,
        "tail": _cmd_tail,
        "router": _cmd_router,
        "simulate": _cmd_simulate,
    }
    if args.command in ("historian", "export"):
        from apc_gateway.historian import cli as historian_cli

        run = (
            historian_cli.run_historian if args.command == "historian" else historian_cli.run_export
        )
        return run(args)
    if args.command in ("hmi", "hmi-user"):
        from apc_gateway.hmi import cli as hmi_cli

        return (hmi_cli.run_hmi if args.command == "hmi" else hmi_cli.run_hmi_user)(args)
    if args.command in ("steptest", "identify"):
        from apc_gateway.commissioning import cli as commissioning_cli

        return getattr(commissioning_cli, f"run_{args.command}")(args)
    if args.command in ("cmd", "status", "events", "record"):
        from apc_gateway.console import cli as console_cli

        return {
            "cmd": console_cli.run_cmd,
            "status": console_cli.run_status,
            "events": console_cli.run_events,
            "record": console_cli.run_record,
        }[args.command](args)
    if args.command in commands:
        return commands[args.command](args)
    if args.command == "bench" and args.bench == "controller":
        return _cmd_bench_controller(args)
    if args.command == "bench" and args.bench == "gateway":
        return _cmd_bench_gateway(args)
    if args.command == "bench" and args.bench == "quality":
        return _cmd_bench_quality(args)
    if args.command == "bench" and args.bench == "fleet":
        return _cmd_bench_fleet(args)
    print(f"apc-gateway: unknown command {args.command!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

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
from collections.abc import Sequence
from pathlib import Path

from apc_gateway.cli_args import (
    Parser,
    UsageError,
    positive_float,
    positive_int,
)

__all__ = ["main"]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("apc-gateway")
    except PackageNotFoundError:  # running from a checkout without an install
        return "unknown"


def _build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="apc-gateway", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"apc-gateway {_version()}")
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="log level (logs go to stderr)",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    run = sub.add_parser("run", help="run control loops until SIGTERM/SIGINT")
    run.add_argument("files", nargs="+", metavar="FILE", help="loop files (TOML)")
    run.add_argument(
        "--speed",
        type=positive_float,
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
        type=positive_float,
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
    certs.add_argument("--days", type=positive_int, default=365, help="validity in days")
    certs.add_argument("--force", action="store_true", help="overwrite existing files")

    demo = sub.add_parser("demo", help="quadruple tank (emulated) under MIMO-APC control")
    demo.add_argument("--speed", type=positive_float, default=25.0, help="emulator speed")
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
    tail.add_argument("--count", type=positive_int, help="stop after this many records")
    tail.add_argument("--duration", type=positive_float, help="stop after this many seconds")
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

    from apc_gateway.simulate_parser import add_simulate_parser  # light: not apc_gateway.offline

    add_simulate_parser(sub)

    from apc_gateway.bench.cli import add_bench_parsers

    add_bench_parsers(sub)
    return parser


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
    from apc_gateway.telemetry.zenoh_sink import TelemetryError, ZenohConfigError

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
    except ZenohConfigError as exc:  # --config: missing or invalid (a user mistake)
        print(f"apc-gateway router: --config: {exc}", file=sys.stderr)
        return 2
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
    if args.command == "simulate":
        from apc_gateway.offline.simulate_cli import run_simulate

        return run_simulate(args)
    if args.command == "bench":
        from apc_gateway.bench.cli import run_bench

        return run_bench(args)
    if args.command in commands:
        return commands[args.command](args)
    print(f"apc-gateway: unknown command {args.command!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""``plant-emulator``: run a plant as a Modbus TCP and/or OPC UA server.

Examples::

    plant-emulator quadtank --modbus 127.0.0.1:5020 --speed 20
    plant-emulator drone --opcua opc.tcp://127.0.0.1:4840/apc/drone --control 127.0.0.1:5021
    plant-emulator quadtank --print-map --json
    plant-emulator arx --model mixer.toml --modbus 127.0.0.1:5022 --noise 0.01

When every server listens, one line goes to stdout::

    ready plant=quadtank modbus=127.0.0.1:5020 opcua=opc.tcp://... control=127.0.0.1:5021

SIGINT or SIGTERM stops it cleanly (exit 0). Bad arguments print one error line naming
the argument and exit 2; a server that cannot bind its address exits 1. Logs go to
stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn
from urllib.parse import urlparse

__all__ = ["main"]

_log = logging.getLogger(__name__)

PROG = "plant-emulator"


class _UsageError(Exception):
    """A command-line argument is invalid (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise _UsageError(message)


# ----------------------------------------------------------------- arg types
def _host_port(text: str) -> tuple[str, int]:
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {port_s!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {port}")
    return host, port


def _opcua_url(text: str) -> str:
    url = urlparse(text)
    try:
        port = url.port
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad port in {text!r}") from None
    if url.scheme != "opc.tcp" or not url.hostname or port is None:
        raise argparse.ArgumentTypeError(f"expected opc.tcp://HOST:PORT[/PATH], got {text!r}")
    return text


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x) or x <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return x


def _non_negative(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x) or x < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return x


def _device_id(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= n <= 247:
        raise argparse.ArgumentTypeError(f"must be in 1..247, got {n}")
    return n


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("apc-gateway")
    except PackageNotFoundError:  # running from a checkout without an install
        return "unknown"


def _parser() -> _Parser:
    from .servers.signal_map import PLANTS

    p = _Parser(
        prog=PROG,
        description="Run a plant emulator (quadruple tank or drone) as a Modbus TCP and/or "
        "OPC UA server.",
    )
    p.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    p.add_argument("plant", choices=PLANTS, help="which plant to emulate")
    p.add_argument(
        "--modbus",
        type=_host_port,
        metavar="HOST:PORT",
        help="serve Modbus TCP on this address (port 0: any free port)",
    )
    p.add_argument(
        "--device-id",
        type=_device_id,
        default=1,
        metavar="N",
        help="Modbus unit id, 1-247 (default 1)",
    )
    p.add_argument(
        "--holding-mirror",
        action="store_true",
        help="Modbus: also serve the measurements and applied commands as read-only holding "
        "registers after the writable ones (one Read/Write Multiple Registers request per "
        "cycle; docs/performance.md)",
    )
    p.add_argument(
        "--opcua", type=_opcua_url, metavar="URL", help="serve OPC UA on opc.tcp://HOST:PORT/PATH"
    )
    sec = p.add_argument_group(
        "OPC UA security (all four together: Basic256Sha256 "
        "SignAndEncrypt, user+password, no NoSecurity endpoint)"
    )
    sec.add_argument("--opcua-cert", type=Path, metavar="FILE", help="server certificate")
    sec.add_argument("--opcua-key", type=Path, metavar="FILE", help="server private key")
    sec.add_argument(
        "--opcua-trust", type=Path, metavar="DIR", help="directory of trusted client certificates"
    )
    sec.add_argument(
        "--opcua-users", type=Path, metavar="FILE", help="file of 'user:password' lines"
    )
    p.add_argument(
        "--speed",
        type=_positive,
        default=1.0,
        metavar="X",
        help="plant seconds per wall second (default 1)",
    )
    p.add_argument(
        "--model",
        type=Path,
        metavar="MODEL.toml",
        help="arx: the ARX model file (outputs, inputs, A, B, operating point, noise_std)",
    )
    p.add_argument(
        "--params",
        metavar="NAME|FILE",
        help="quadruple-tank parameter set (paper, johansson-minus, johansson-plus) "
        "or TOML file (default paper)",
    )
    p.add_argument(
        "--noise",
        type=_non_negative,
        default=None,
        metavar="STD",
        help="gaussian sensor noise on the measurements, in their unit (default 0; arx: "
        "the model file's noise_std)",
    )
    p.add_argument("--seed", type=int, metavar="N", help="seed of the noise generator")
    p.add_argument(
        "--heartbeat-timeout",
        type=_non_negative,
        default=2.0,
        metavar="S",
        help="wall seconds without heartbeat change before the safe output applies "
        "(0 disables; default 2)",
    )
    p.add_argument(
        "--safe-output",
        metavar="SPEC",
        help="fallback commands: 'v1=0,v2=0' or '0,0' (default: tank pumps 0 V, drone commands 0)",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="fault active from the start, repeatable: nan:SIG, freeze:SIG, "
        "noise:SIG:STD, silence[:S], exception:CODE, delay:MS, drop",
    )
    p.add_argument(
        "--control",
        type=_host_port,
        metavar="HOST:PORT",
        help="line-based JSON control socket (use a loopback address)",
    )
    p.add_argument("--print-map", action="store_true", help="print the signal map and exit")
    p.add_argument("--json", action="store_true", help="with --print-map: print JSON")
    p.add_argument(
        "--log-level",
        default="INFO",
        type=str.upper,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="default INFO",
    )
    return p


def _parse_safe_output(text: str, commands: Sequence[str]) -> list[float] | dict[str, float]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ValueError("empty")
    try:
        if all("=" in t for t in items):
            out: dict[str, float] = {}
            for t in items:
                name, _, val = t.partition("=")
                out[name.strip()] = float(val)
            return out
        if any("=" in t for t in items):
            raise ValueError("mix of NAME=VALUE and plain values")
        return [float(t) for t in items]
    except ValueError as exc:
        raise ValueError(
            f"expected {','.join(f'{c}=X' for c in commands)} or {len(commands)} numbers ({exc})"
        ) from None


def _parse_users(path: Path) -> dict[str, str]:
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ValueError(f"cannot read {str(path)!r}: {exc.strerror}") from None
    users: dict[str, str] = {}
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, pw = line.partition(":")
        if not sep or not name or not pw:
            raise ValueError(f"{path}:{n}: expected 'user:password'")
        users[name] = pw
    if not users:
        raise ValueError(f"{path}: no users")
    return users


def _print_map(plant: Any, as_json: bool) -> None:
    sm = plant.signal_map
    if as_json:
        print(json.dumps(sm.to_dict(), indent=2))
        return
    print(
        f"# {sm.plant}: Modbus float32 = 2 registers, big-endian word order; "
        f"OPC UA namespace {sm.namespace_uri}"
    )
    print(
        f"{'signal':<14}{'role':<16}{'table':<18}{'addr':>5}  {'type':<8}{'unit':<5}"
        f"{'range':<22}opcua"
    )
    for s in sm:
        rng = f"[{s.low:g}, {s.high:g}]"
        print(
            f"{s.name:<14}{s.role:<16}{s.table:<18}{s.address:>5}  {s.dtype:<8}{s.unit:<5}"
            f"{rng:<22}{s.node_id()}"
        )
    bits = ", ".join(f"{b}={name}" for b, (name, _) in sorted(sm.status_bits.items()))
    print(f"# status bits: {bits}")
    from .servers.signal_map import Mode

    print("# mode_request: " + ", ".join(f"{m.name}={int(m)}" for m in Mode))


def _configure_logging(level: str) -> None:
    logging.basicConfig(
        stream=sys.stderr,
        level=getattr(logging, level),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
    )
    if level != "DEBUG":  # the libraries are chatty at INFO
        logging.getLogger("pymodbus").setLevel(logging.WARNING)
        logging.getLogger("asyncua").setLevel(logging.WARNING)


async def _serve(emulator: Any) -> int:
    try:
        await emulator.start()
    except OSError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        print(emulator.ready_line(), flush=True)
        await stop.wait()
        _log.info("stopping")
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await emulator.stop()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 ok, 1 runtime error, 2 bad arguments)."""
    parser = _parser()

    def usage_error(message: str) -> int:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return 2

    try:
        args = parser.parse_args(argv)
    except _UsageError as exc:
        return usage_error(str(exc))
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0

    from .models.base import ModelError
    from .servers.faults import FaultSpecError, parse_fault
    from .servers.plants import make_plant

    if args.params is not None and args.plant != "quadtank":
        return usage_error("argument --params: only the quadtank has parameter sets")
    if (args.model is not None) != (args.plant == "arx"):
        return usage_error("argument --model: the arx plant needs one, the others take none")
    try:
        plant = make_plant(args.plant, args.model if args.plant == "arx" else args.params)
    except (ModelError, ValueError) as exc:
        return usage_error(f"argument {'--model' if args.plant == 'arx' else '--params'}: {exc}")
    if args.noise is None:
        args.noise = getattr(getattr(plant, "spec", None), "noise_std", 0.0)
    if args.print_map:
        try:
            _print_map(plant, args.json)
            sys.stdout.flush()
        except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    if args.json:
        return usage_error("argument --json: only with --print-map")
    if args.modbus is None and args.opcua is None:
        return usage_error("at least one of the arguments --modbus --opcua is required")
    sec_args = (args.opcua_cert, args.opcua_key, args.opcua_trust, args.opcua_users)
    if any(a is not None for a in sec_args) and (
        args.opcua is None or any(a is None for a in sec_args)
    ):
        return usage_error(
            "argument --opcua-cert: --opcua-cert, --opcua-key, --opcua-trust and "
            "--opcua-users go together, with --opcua"
        )

    from .servers.plant_runner import PlantRunner
    from .servers.signal_map import SignalError

    safe: list[float] | dict[str, float] | None = None
    if args.safe_output is not None:
        try:
            safe = _parse_safe_output(args.safe_output, plant.command_names)
        except ValueError as exc:
            return usage_error(f"argument --safe-output: {exc}")
    faults = []
    for spec in args.fault:
        try:
            faults.append(parse_fault(spec, plant.measurement_names + plant.diagnostic_names))
        except FaultSpecError as exc:
            return usage_error(f"argument --fault: {exc}")
    try:
        runner = PlantRunner(
            plant,
            speed=args.speed,
            heartbeat_timeout=args.heartbeat_timeout,
            safe_output=safe,
            noise_std=args.noise,
            seed=args.seed,
        )
    except SignalError as exc:
        return usage_error(f"argument --safe-output: {exc}")

    security = None
    if args.opcua_cert is not None:
        from .servers.opcua_server import OpcUaSecurity

        try:
            users = _parse_users(args.opcua_users)
        except ValueError as exc:
            return usage_error(f"argument --opcua-users: {exc}")
        try:
            security = OpcUaSecurity(args.opcua_cert, args.opcua_key, args.opcua_trust, users)
        except OSError as exc:
            return usage_error(f"argument --opcua-cert/--opcua-key/--opcua-trust: {exc}")

    _configure_logging(args.log_level)
    from .servers.emulator import PlantEmulator

    for fault in faults:
        runner.inject(fault)

    emulator = PlantEmulator(
        runner,
        modbus=args.modbus,
        device_id=args.device_id,
        holding_mirror=args.holding_mirror,
        opcua=args.opcua,
        opcua_security=security,
        control=args.control,
    )
    try:
        return asyncio.run(_serve(emulator))
    except KeyboardInterrupt:  # a second Ctrl-C during shutdown
        return 130

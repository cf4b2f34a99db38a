"""The ``simulate`` subcommand's arguments, apart from the simulator.

Building the parser must stay light (``apc-gateway health`` builds it too, in a container
HEALTHCHECK): importing :mod:`apc_gateway.offline` would import numpy and the controller.
The command itself is :func:`apc_gateway.offline.simulate_cli.run_simulate`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from apc_gateway.scenarios import help_epilog

__all__ = ["add_simulate_parser"]


def add_simulate_parser(sub: Any) -> None:
    """Add ``simulate`` to the subcommands ``sub``."""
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


def _plant_choice(text: str) -> str:
    if text in ("quadtank", "drone", "arx", "all", "identified"):
        return text
    if text.startswith("arx:") and len(text) > 4:
        return text
    raise argparse.ArgumentTypeError(
        f"{text!r}: expected quadtank, drone, arx, all, identified or arx:MODEL.toml"
    )

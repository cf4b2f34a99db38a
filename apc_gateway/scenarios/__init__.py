"""The one list of named scenarios, shared by ``simulate`` and ``bench quality``.

What ``--scenario`` takes in both commands, with the plant, a summary and the wall-clock
run time.

Two kinds share one name space:

- ``simulate`` scenarios are the TOML files beside this module (a schedule of mode
  requests, setpoints, valve changes and disturbances): ``apc-gateway simulate LOOP.toml
  --scenario NAME`` drives *your* loop file through it;
- ``bench quality`` scenarios are the benchmark's controller comparisons (MIMO-APC against
  the baselines on the paper's plants, :mod:`apc_gateway.offline.quality`).

Both commands print this list in ``--help`` (:func:`help_epilog`); a name of the other
kind, or a misspelt one, gets a message naming the command that runs it or the closest
names (:func:`unknown_scenario_message`). This module imports nothing heavy, so the
command line can build its help from it.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Final, Literal

__all__ = [
    "CATALOG",
    "COMMANDS",
    "ScenarioInfo",
    "help_epilog",
    "names_for",
    "unknown_scenario_message",
]

Command = Literal["simulate", "bench quality"]
COMMANDS: Final[tuple[Command, ...]] = ("simulate", "bench quality")


@dataclass(frozen=True)
class ScenarioInfo:
    """One named scenario.

    Attributes
    ----------
    name : str
        What ``--scenario`` takes.
    command : {"simulate", "bench quality"}
        The command that runs it.
    plant : str
        ``quadtank``, ``drone`` or ``arx``.
    run_s : float
        Wall-clock run time in seconds, measured on the 2-core development VM (start-up
        included; ``nmp-johansson-plus`` from the benchmark's documentation); a guide,
        not a promise.
    summary : str
        One line.
    """

    name: str
    command: Command
    plant: str
    run_s: float
    summary: str


CATALOG: Final[tuple[ScenarioInfo, ...]] = (
    ScenarioInfo(
        "tank-min-phase",
        "simulate",
        "quadtank",
        2,
        "tank: level steps, valve change at 280 s, double step",
    ),
    ScenarioInfo(
        "tank-valve-30s",
        "simulate",
        "quadtank",
        3,
        "tank: the paper's valve change at 30 s, then steps",
    ),
    ScenarioInfo(
        "tank-disturbance",
        "simulate",
        "quadtank",
        2,
        "tank: +0.3 V y1 sensor offset and back, 5 mV noise",
    ),
    ScenarioInfo(
        "drone-waypoints",
        "simulate",
        "drone",
        2,
        "drone: our four-waypoint flight, 12 s each",
    ),
    ScenarioInfo(
        "mixer-steps",
        "simulate",
        "arx",
        2,
        "2x3 mixer (an ARX model as the plant: --plant arx:FILE or identified)",
    ),
    ScenarioInfo(
        "drone-waypoints",
        "bench quality",
        "drone",
        33,
        "drone flight: MIMO-APC, tuned PD, oracle MPC",
    ),
    ScenarioInfo(
        "drone-waypoints-tuned-driver",
        "bench quality",
        "drone",
        10,
        "the same, MIMO-APC's driver tuned like the PD",
    ),
    ScenarioInfo(
        "min-phase-paper",
        "bench quality",
        "quadtank",
        4,
        "tank, minimum phase, Table 3: PI, SISO-APC, MPC",
    ),
    ScenarioInfo(
        "min-phase-johansson",
        "bench quality",
        "quadtank",
        32,
        "tank, minimum phase, Johansson's P-",
    ),
    ScenarioInfo(
        "min-phase-paper-30s",
        "bench quality",
        "quadtank",
        6,
        "tank: the paper's valve change at 30 s, steps",
    ),
    ScenarioInfo(
        "nmp-johansson-plus",
        "bench quality",
        "quadtank",
        160,
        "tank, non-minimum phase, Johansson's P+",
    ),
    ScenarioInfo(
        "nmp-paper",
        "bench quality",
        "quadtank",
        6,
        "tank, non-minimum phase, Table 3",
    ),
    ScenarioInfo(
        "nmp-paper-2mV",
        "bench quality",
        "quadtank",
        6,
        "the same with 2 mV level-sensor noise",
    ),
    ScenarioInfo(
        "field-behaviour",
        "bench quality",
        "quadtank",
        18,
        "tank: drift, noise gain, saturation, filter",
    ),
)
"""Every named scenario, simulate's first, in the order ``--help`` shows them."""


def names_for(command: Command) -> list[str]:
    """The scenario names `command` takes, in catalogue order."""
    return [s.name for s in CATALOG if s.command == command]


def _fmt_time(seconds: float) -> str:
    return f"~{seconds:.0f} s" if seconds < 90 else f"~{seconds / 60:.0f} min"


def help_epilog() -> str:
    """The scenario list for ``--help`` (both commands print the same text)."""
    lines = ["scenarios (--scenario NAME; run time on 2 cores):"]
    for command in COMMANDS:
        lines.append(f"  {command}:")
        for s in CATALOG:
            if s.command == command:
                lines.append(f"    {s.name:28s} {_fmt_time(s.run_s):>6s}  {s.summary}")
    lines.append("  bench quality without --scenario runs all of its scenarios and a 100-draw")
    lines.append("  robustness sweep (6-10 min on 2 cores).")
    return "\n".join(lines)


def unknown_scenario_message(name: str, command: Command) -> str:
    """Why `command` does not take `name`: the command that does, or the closest names."""
    other = [s for s in CATALOG if s.name == name and s.command != command]
    known = names_for(command)
    if other:
        return (
            f"{name!r} is a scenario of 'apc-gateway {other[0].command}', not of "
            f"'{command}'; {command} takes: {', '.join(known)}"
        )
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
    return f"unknown scenario {name!r}; {hint}{command} takes: {', '.join(known)}"

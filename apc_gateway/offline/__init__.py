"""Offline closed-loop simulation: the controller against in-process plant models.

A composition root (like the CLI): it may import :mod:`plant_emulators.models`, which the
gateway's runtime layers never do.
"""

from .closed_loop import ClosedLoopResult, OutputIndices, run_closed_loop, summarize
from .scenarios import DRONE_WAYPOINTS, arx_scenario, drone_scenario

__all__ = [
    "DRONE_WAYPOINTS",
    "ClosedLoopResult",
    "OutputIndices",
    "arx_scenario",
    "drone_scenario",
    "run_closed_loop",
    "summarize",
]

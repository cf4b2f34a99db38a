"""The control loop and what it needs: timing, validation, modes, persistence.

It sees only the interfaces of :mod:`apc_gateway.fieldbus` and :mod:`apc_gateway.telemetry`,
never a concrete adapter (import contract in pyproject.toml).
"""

from .clock import Clock, ManualClock, MonotonicClock
from .loop import ControlLoop, LoopStatus
from .modes import Mode, ModeMachine
from .persistence import StateFileError, load_state, remove_stale_temp_files, save_state
from .plan import SignalPlan
from .schedule import PeriodicSchedule
from .validation import MeasurementCheck, SignalValidator

__all__ = [
    "Clock",
    "ControlLoop",
    "LoopStatus",
    "ManualClock",
    "MeasurementCheck",
    "Mode",
    "ModeMachine",
    "MonotonicClock",
    "PeriodicSchedule",
    "SignalPlan",
    "SignalValidator",
    "StateFileError",
    "load_state",
    "remove_stale_temp_files",
    "save_state",
]

"""The active setpoints of a loop and the two paths that change them (PLC, command).

The PLC's setpoint registers (the HMI path) are read every cycle; a good, in-range value
that differs from the active setpoint becomes it (logged and published: the operator's
audit trail), a refused one is logged and published once, and the active setpoint is
written back so the HMI shows it. A command's setpoint holds until the register changes
(:class:`~apc_gateway.runtime.commands.SetpointOverrides`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.fieldbus.base import Quality, Reading

from .commands import SetpointOverrides
from .fault_book import FaultBook
from .plan import SignalPlan

__all__ = ["Setpoints"]

_log = logging.getLogger(__name__)

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]


class Setpoints:
    """Active setpoints of a loop, shape ``(r,)``, in output units.

    Parameters
    ----------
    config : LoopConfig
    plan : SignalPlan
    faults : FaultBook
        The loop's faults (a refused register is an entry, not an error).
    event : callable
        ``event(kind, severity, message, data)`` of the loop.
    now : callable
        Monotonic clock (s).
    """

    def __init__(
        self,
        config: LoopConfig,
        plan: SignalPlan,
        faults: FaultBook,
        event: EventFn,
        now: Callable[[], float],
    ) -> None:
        self.name = config.name
        self.plan = plan
        self.values = np.array([o.setpoint_default for o in config.outputs], dtype=float)
        self.ranges = [o.setpoint_range or o.range for o in config.outputs]
        self._faults = faults
        self._event = event
        self._now = now
        self.overrides = SetpointOverrides()

    def as_dict(self) -> dict[str, float]:
        """Output name -> active setpoint."""
        return dict(zip(self.plan.outputs, self.values.tolist(), strict=True))

    def read_registers(self, reading: Reading, writes: dict[str, float], write_back: bool) -> None:
        """Take this cycle's setpoint registers; stage write-backs of refused ones.

        Parameters
        ----------
        reading : Reading
        writes : dict
            This cycle's writes (the active setpoint goes back into a refused register).
        write_back : bool
            Whether the loop writes this cycle (not in MONITOR).
        """
        for i, name in enumerate(self.plan.outputs):
            sig = self.plan.setpoints.get(name)
            if sig is None:
                continue
            sample = reading.get(sig)
            lo, hi = self.ranges[i]
            v = sample.value
            key = f"setpoint:{name}"
            if sample.quality is Quality.GOOD and math.isfinite(v) and lo <= v <= hi:
                # a command's setpoint holds until the register changes (runtime.commands)
                if self.overrides.register_in_charge(name, v) and v != self.values[i]:
                    self._change(i, v, "PLC register")
                self._faults.clear(key)
                continue
            if key not in self._faults.active:
                text = (
                    f"setpoint {name} = {v!r} refused (range [{lo:g}, {hi:g}]); "
                    f"keeping {self.values[i]:g}"
                )
                _log.warning("%s: %s", self.name, text)
                self._event(
                    "setpoint_refused",
                    "warning",
                    text,
                    {
                        "output": name,
                        "value": v,
                        "active": float(self.values[i]),
                        "range": [lo, hi],
                        "quality": sample.quality.name,
                        "who": "PLC register",
                        "reason": f"outside [{lo:g}, {hi:g}]"
                        if sample.quality is Quality.GOOD and math.isfinite(v)
                        else f"not a usable value ({sample.quality.name}, {v!r})",
                    },
                )
            self._faults.active.setdefault(key, (f"setpoint {name} refused", self._now()))
            if write_back:
                writes[sig] = float(self.values[i])  # show the active setpoint

    def command(self, index: int, value: float, *, who: str | None = None) -> str:
        """A command sets output ``index`` to ``value`` (validated); return what changed.

        ``who`` sent it (audit trail; default ``"command"``).
        """
        name = self.plan.outputs[index]
        old = float(self.values[index])
        self._change(index, value, "command", who=who)
        self.overrides.hold(name)
        return f"setpoint {name} {old:g} -> {value:g}"

    def _change(self, index: int, value: float, source: str, *, who: str | None = None) -> None:
        name = self.plan.outputs[index]
        old = float(self.values[index])
        self.values[index] = value
        _log.info("%s: setpoint %s %g -> %g (%s)", self.name, name, old, value, source)
        self._event(
            "setpoint_change",
            "info",
            f"setpoint {name} {old:g} -> {value:g} ({source})",
            {"output": name, "from": old, "to": value, "source": source, "who": who or source},
        )

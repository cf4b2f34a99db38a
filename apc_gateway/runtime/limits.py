"""The operator's CV limits of a loop and the paths that change them (PLC, command).

Each output may have an operator low and high limit (``operating_limits`` in the loop
file, none by default). Setpoints are clamped into them: the controller tracks the clamped
value and, when a limit and another output's setpoint cannot both be met, the outputs'
``priority`` weights decide which gives way (:mod:`apc_gateway.control`). An output
becoming clamped, or released, is an event.

The HMI path (``low_limit_modbus``/``high_limit_modbus`` or ``..._node``) works like the
mode register: at start, and whenever the gateway refuses a value, it writes the active
limit into the register (the range bound when there is none); a *change* of the register
is a request. A request outside the output's range, not finite, or crossing the other
limit is refused with an event and the active limit is written back. ``cmd/limits``
(:mod:`apc_gateway.runtime.commands`) changes the same limits. Every change is logged and
published (the operator's audit trail).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.control import clamp_setpoints
from apc_gateway.fieldbus.base import Quality, Reading

from .plan import SignalPlan

__all__ = ["OperatorLimits"]

_log = logging.getLogger(__name__)

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]

_WHICH = {"lo": "low", "hi": "high"}


class OperatorLimits:
    """Operator low/high limits of a loop's outputs, shape ``(r,)`` each (output units).

    Parameters
    ----------
    config : LoopConfig
    plan : SignalPlan
    event : callable
        ``event(kind, severity, message, data)`` of the loop.
    """

    def __init__(self, config: LoopConfig, plan: SignalPlan, event: EventFn) -> None:
        self.name = config.name
        self.plan = plan
        self.ranges = [o.range for o in config.outputs]
        self.low = np.array(
            [o.operating_limits[0] if o.operating_limits else -np.inf for o in config.outputs]
        )
        self.high = np.array(
            [o.operating_limits[1] if o.operating_limits else np.inf for o in config.outputs]
        )
        self.clamped = np.zeros(len(config.outputs), dtype=bool)
        self._last_key: tuple[bytes, bytes, bytes] | None = None
        self._last_values: np.ndarray | None = None
        self.changed = True
        """Whether the limits changed since the controller last took them."""
        self._event = event
        self._seen: dict[tuple[str, str], float | None] = dict.fromkeys(plan.limits)
        self._assert = set(plan.limits)

    def as_dict(self) -> dict[str, list[float | None]]:
        """Output name -> ``[low, high]`` (None where there is no limit)."""
        return {
            name: [None if math.isinf(lo) else float(lo), None if math.isinf(hi) else float(hi)]
            for name, lo, hi in zip(self.plan.outputs, self.low, self.high, strict=True)
        }

    # ------------------------------------------------------------- changes
    def request(
        self, index: int, low: float | None, high: float | None, source: str
    ) -> tuple[bool, str]:
        """Set output ``index``'s limits (None: unchanged; ``nan``: remove); say why not.

        Returns
        -------
        (bool, str)
            Whether the limits were changed, and a one-line description or the reason of
            the refusal.
        """
        name = self.plan.outputs[index]
        rlo, rhi = self.ranges[index]
        lo = self.low[index] if low is None else (-np.inf if math.isnan(low) else low)
        hi = self.high[index] if high is None else (np.inf if math.isnan(high) else high)
        for label, v in (("low", lo), ("high", hi)):
            if math.isfinite(v) and not rlo <= v <= rhi:
                return False, f"{name}: {label} limit {v:g} is outside the range [{rlo:g}, {rhi:g}]"
        if not lo < hi:
            return False, f"{name}: low limit {lo:g} must be below the high limit {hi:g}"
        old = self._text(index)
        if lo == self.low[index] and hi == self.high[index]:
            return True, f"{name} limits already {old}"
        self.low[index], self.high[index] = lo, hi
        self.changed = True
        self._assert.update(k for k in self.plan.limits if k[0] == name)
        new = self._text(index)
        text = f"limits of {name} {old} -> {new} ({source})"
        _log.info("%s: %s", self.name, text)
        self._event(
            "limits_change",
            "info",
            text,
            {"output": name, "from": old, "to": new, "source": source},
        )
        return True, text

    def _text(self, index: int) -> str:
        lo, hi = self.low[index], self.high[index]
        return f"[{'-' if math.isinf(lo) else f'{lo:g}'}, {'-' if math.isinf(hi) else f'{hi:g}'}]"

    def read_registers(self, reading: Reading, writes: dict[str, float], write_back: bool) -> None:
        """Take the HMI's limit registers; stage what must be written back to them.

        Parameters
        ----------
        reading : Reading
        writes : dict
            This cycle's writes (the active limits go into the registers at start and
            after a refusal).
        write_back : bool
            Whether the loop writes this cycle (not in MONITOR).
        """
        for key, sig in self.plan.limits.items():
            name, which = key
            sample = reading.get(sig)
            v = sample.value
            good = sample.quality is Quality.GOOD and math.isfinite(v)
            seen = self._seen[key]
            if good and seen is None:
                self._seen[key] = v  # the first value read is the reference, not a request
            elif good and v != seen:
                index = self.plan.outputs.index(name)
                ok, reason = self.request(
                    index,
                    v if which == "lo" else None,
                    v if which == "hi" else None,
                    "PLC register",
                )
                self._seen[key] = v
                if not ok:
                    text = f"{_WHICH[which]} limit of {name} = {v!r} refused: {reason}"
                    _log.warning("%s: %s", self.name, text)
                    self._event("limits_refused", "warning", text, {"output": name, "value": v})
                    self._assert.add(key)
            if write_back and key in self._assert:
                shown = self._shown(name, which)
                writes[sig] = shown
                self._seen[key] = shown
                self._assert.discard(key)

    def _shown(self, name: str, which: str) -> float:
        """The value an HMI register shows: the limit, or the range bound when none."""
        index = self.plan.outputs.index(name)
        value = self.low[index] if which == "lo" else self.high[index]
        if math.isinf(value):
            value = self.ranges[index][0 if which == "lo" else 1]
        return float(value)

    # ------------------------------------------------------------- clamping
    def clamp(self, ysp: np.ndarray) -> np.ndarray:
        """Clamp the active setpoints into the limits; publish clamping edges; ``(r,)``.

        Called every cycle with mostly the same setpoints and limits: the result of the
        last call is reused while both are unchanged (no edge can occur then).
        """
        key = (np.asarray(ysp, dtype=float).tobytes(), self.low.tobytes(), self.high.tobytes())
        if key == self._last_key and self._last_values is not None:
            return self._last_values.copy()
        values = self._clamp(ysp)
        self._last_key, self._last_values = key, values
        return values.copy()

    def _clamp(self, ysp: np.ndarray) -> np.ndarray:
        result = clamp_setpoints(ysp, self.low, self.high)
        for i in np.flatnonzero(result.clamped != self.clamped):
            name = self.plan.outputs[i]
            if result.clamped[i]:
                text = (
                    f"setpoint {name} {result.requested[i]:g} clamped to {result.values[i]:g} "
                    f"(operator limits {self._text(i)})"
                )
                _log.warning("%s: %s", self.name, text)
                self._event(
                    "setpoint_clamped",
                    "warning",
                    text,
                    {
                        "output": name,
                        "requested": float(result.requested[i]),
                        "value": float(result.values[i]),
                        "limits": self._text(i),
                    },
                )
            else:
                text = f"setpoint {name} {result.values[i]:g} is inside its limits again"
                _log.info("%s: %s", self.name, text)
                self._event(
                    "setpoint_clamp_released",
                    "info",
                    text,
                    {"output": name, "value": float(result.values[i])},
                )
        self.clamped = np.array(result.clamped, dtype=bool)
        return np.asarray(result.values, dtype=float)

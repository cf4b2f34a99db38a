"""Validation of measured values before they reach the controller.

A value is BAD when it is not finite, outside its engineering range, changes faster than
its rate limit, stays bit-for-bit identical for too many cycles (a frozen sensor or a
stuck PLC input), or arrived with bad protocol quality. Bad data is never written through
and never fed to the adaptation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from apc_gateway.fieldbus.base import Quality, SignalValue

__all__ = ["MeasurementCheck", "SignalValidator"]


@dataclass(frozen=True)
class MeasurementCheck:
    """Plausibility limits of one measured signal.

    Attributes
    ----------
    low, high : float
        Engineering range; values outside are BAD.
    max_rate : float or None
        Largest plausible ``|dy/dt|`` in units per second.
    frozen_cycles : int or None
        A value repeated exactly this many consecutive cycles is BAD (None disables; only
        for signals with measurement noise).
    """

    low: float = -math.inf
    high: float = math.inf
    max_rate: float | None = None
    frozen_cycles: int | None = None


class SignalValidator:
    """Stateful checker of one measurement stream.

    Parameters
    ----------
    name : str
    check : MeasurementCheck
    """

    def __init__(self, name: str, check: MeasurementCheck) -> None:
        self.name = name
        self.check = check
        self._last_value: float | None = None
        self._last_time: float | None = None
        self._repeats = 0

    def reset(self) -> None:
        """Forget the history (after a reconnection)."""
        self._last_value = None
        self._last_time = None
        self._repeats = 0

    def validate(self, sample: SignalValue, t: float) -> SignalValue:
        """Return the sample with its quality decided and the reason in ``detail``.

        Parameters
        ----------
        sample : SignalValue
            As read from the fieldbus (with protocol quality).
        t : float
            Monotonic read time in seconds.
        """
        if sample.quality is Quality.BAD:
            self.reset()
            return sample
        v = sample.value
        if not math.isfinite(v):
            self.reset()
            return SignalValue(v, Quality.BAD, f"{self.name}: not a finite number ({v})")
        c = self.check
        last, last_t = self._last_value, self._last_time
        self._last_value, self._last_time = v, t
        if last is not None and v == last:
            self._repeats += 1
        else:
            self._repeats = 0
        if not c.low <= v <= c.high:
            return SignalValue(
                v, Quality.BAD, f"{self.name}: {v:g} outside the range [{c.low:g}, {c.high:g}]"
            )
        if c.max_rate is not None and last is not None and last_t is not None and t > last_t:
            rate = abs(v - last) / (t - last_t)
            if rate > c.max_rate:
                return SignalValue(
                    v,
                    Quality.BAD,
                    f"{self.name}: changes at {rate:.4g}/s, more than {c.max_rate:g}/s",
                )
        if c.frozen_cycles is not None and self._repeats >= c.frozen_cycles:
            return SignalValue(
                v, Quality.BAD, f"{self.name}: frozen at {v:g} for {self._repeats} cycles"
            )
        return sample

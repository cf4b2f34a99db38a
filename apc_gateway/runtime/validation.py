"""Plausibility checks of measured values before they reach the controller.

A value is BAD when it arrived with bad protocol quality, is not finite or is subnormal,
lies outside its engineering range, has moved further from the last *good* value than
its rate limit allows in the time since (the envelope ``|y - y_good| <= max_rate * dt``),
or is frozen (bit-for-bit identical although the model, fed with the inputs the plant
received, says it should have moved; or constant for longer than a configured time). A
rate violation *latches*: the signal stays BAD until it is back inside the envelope of
its last good value (and, when the loop can judge it, agrees with the model:
:mod:`apc_gateway.runtime.model_check`) or an operator acknowledges it.
Bad data is never written through and never fed to the adaptation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from apc_gateway.fieldbus.base import Quality, SignalValue

__all__ = ["FLOAT32_MIN_NORMAL", "MeasurementCheck", "SignalValidator"]

FLOAT32_MIN_NORMAL = 1.1754943508222875e-38
"""Smallest normal float32 magnitude; a non-zero reading below it is a subnormal (BAD)."""


@dataclass(frozen=True)
class MeasurementCheck:
    """Plausibility limits of one measured signal.

    Attributes
    ----------
    low, high : float
        Engineering range; values outside are BAD.
    max_rate : float or None
        Largest plausible ``|dy/dt|`` in units per second (plant time).
    frozen_cycles : int or None
        Identical consecutive readings after which the motion rule may judge the value
        frozen (None disables it).
    frozen_motion : float or None
        The value is frozen when, over those readings, the model predicts it should have
        moved by at least this much (output units; None: this rule is off).
    frozen_after_s : float or None
        A value constant for this many seconds is frozen whatever the inputs did (None:
        off, the default: a steady, quantised or well-filtered sensor reads constant).
    """

    low: float = -math.inf
    high: float = math.inf
    max_rate: float | None = None
    frozen_cycles: int | None = None
    frozen_motion: float | None = None
    frozen_after_s: float | None = None


class SignalValidator:
    """Stateful checker of one measurement stream.

    Call :meth:`validate` once per reading; when a later check of the loop (the model
    check) refuses a value :meth:`validate` found plausible, call :meth:`reject`.

    Parameters
    ----------
    name : str
    check : MeasurementCheck
    """

    def __init__(self, name: str, check: MeasurementCheck) -> None:
        self.name = name
        self.check = check
        self._good: tuple[float, float] | None = None  # last good value and its time
        self._previous_good: tuple[float, float] | None = None  # for reject()
        self.latched: str | None = None
        """Why the signal is latched BAD, or None."""

        self._run_value: float | None = None  # the value of the current identical run
        self._run_count = 0
        self._run_since = 0.0
        self._run_motion = 0.0
        self.frozen = False
        """Whether the last reading was judged frozen (its recent history is the stuck value)."""
        self.frozen_for = 0
        """Cycles the current identical run has lasted (readings after its first)."""

    @property
    def last_good(self) -> tuple[float, float] | None:
        """``(value, time)`` of the last reading judged GOOD, or None."""
        return self._good

    def acknowledge(self) -> bool:
        """An operator accepts the signal as it reads now.

        A latch is cleared with its reference (the next reading is the new reference); the
        count of identical readings of the frozen check restarts.

        Returns
        -------
        bool
            Whether the signal was latched.
        """
        self._reset_run()
        if self.latched is None:
            return False
        self.latched = None
        self._good = self._previous_good = None
        return True

    def validate(
        self, sample: SignalValue, t: float, motion: np.ndarray | None = None
    ) -> SignalValue:
        """Return the sample with its quality decided and the reason in ``detail``.

        Parameters
        ----------
        sample : SignalValue
            As read from the fieldbus (with protocol quality).
        t : float
            Read time in seconds (plant time: the rate limit is per plant second).
        motion : ndarray, shape (N,), optional
            ``motion[m - 1]``: how far the model predicts this output has moved over the
            last ``m`` samples from the input changes the plant received in them (output
            units; the frozen check's motion rule). None when unknown.
        """
        if sample.quality is Quality.BAD:
            return sample
        v = sample.value
        if not math.isfinite(v):
            return SignalValue(v, Quality.BAD, f"{self.name}: not a finite number ({v})")
        if v != 0.0 and abs(v) < FLOAT32_MIN_NORMAL:
            return SignalValue(v, Quality.BAD, f"{self.name}: subnormal value {v!r}")
        c = self.check
        frozen = self._frozen(v, t, motion)
        self.frozen = frozen is not None
        self.frozen_for = self._run_count
        if not c.low <= v <= c.high:
            return SignalValue(
                v, Quality.BAD, f"{self.name}: {v:g} outside the range [{c.low:g}, {c.high:g}]"
            )
        if c.max_rate is not None and self._good is not None:
            g, tg = self._good
            allowed = c.max_rate * max(t - tg, 0.0)
            if abs(v - g) > allowed:
                reason = (
                    f"{self.name}: {v:g} is {abs(v - g):.4g} from the last good value {g:g} "
                    f"of {max(t - tg, 0.0):.3g} s ago, more than the rate limit "
                    f"{c.max_rate:g}/s allows"
                )
                if self.latched is None:
                    self.latched = reason
                return SignalValue(v, Quality.BAD, f"{reason} (latched until it is back)")
        if frozen is not None:
            return SignalValue(v, Quality.BAD, frozen)
        self._previous_good, self._good = self._good, (v, t)
        if self.latched is not None:
            released = self.latched
            self.latched = None
            return SignalValue(v, sample.quality, f"released: {released}")
        return sample

    def reject(self, reason: str) -> SignalValue:
        """Undo the last GOOD verdict (the model check refused the value) and latch.

        The latch is released like a rate latch: back inside the rate envelope of the last
        good value and, while the loop can judge it, in agreement with the model.

        Returns
        -------
        SignalValue
            The refused value as BAD with ``reason``.
        """
        refused = self._good
        self._good = self._previous_good
        self.latched = reason
        value = refused[0] if refused is not None else math.nan
        return SignalValue(value, Quality.BAD, f"{reason} (latched until it is back)")

    # ------------------------------------------------------------ frozen
    def _reset_run(self) -> None:
        self._run_value = None
        self._run_count = 0
        self._run_motion = 0.0

    def run_after(self, value: float) -> int:
        """Length of the identical run if ``value`` continues it (0: it does not).

        The row of the motion array :meth:`validate` reads for ``value`` is this minus one.
        """
        return self._run_count + 1 if value == self._run_value else 0

    def _frozen(self, v: float, t: float, motion: np.ndarray | None) -> str | None:
        c = self.check
        if v != self._run_value:
            self._run_value, self._run_count, self._run_since = v, 0, t
            self._run_motion = 0.0
            return None
        self._run_count += 1
        if motion is not None and motion.size:
            predicted = float(motion[min(self._run_count, motion.size) - 1])
            if math.isfinite(predicted):
                self._run_motion = max(self._run_motion, predicted)
        if (
            c.frozen_cycles is not None
            and c.frozen_motion is not None
            and self._run_count >= c.frozen_cycles
            and self._run_motion >= c.frozen_motion
        ):
            return (
                f"{self.name}: frozen at {v:g} for {self._run_count} cycles although the "
                f"model says it should have moved {self._run_motion:.4g}"
            )
        if c.frozen_after_s is not None and t - self._run_since >= c.frozen_after_s:
            return f"{self.name}: frozen at {v:g} for {t - self._run_since:.4g} s"
        return None

"""Compare the plant's own clock with the gateway's speed factor (emulators, simulators).

A plant emulator run faster than real time (``plant-emulator quadtank --speed 20``)
publishes its plant time (``[plant] time_modbus`` / ``time_node`` in the loop file). A
gateway started without the same ``--speed`` then runs its period, rate limits and frozen
checks on the wrong clock, silently. :class:`SpeedCheck` takes (wall time, plant time)
pairs, one per good reading, and says once when the plant's clock runs at a rate that
differs from the gateway's speed by more than :data:`TOLERANCE`. Time is injected (no
clock here).
"""

from __future__ import annotations

import math

__all__ = ["MIN_WINDOW_S", "TOLERANCE", "SpeedCheck"]

TOLERANCE = 0.2
"""Relative difference of the measured plant speed from ``--speed`` that is reported."""

MIN_WINDOW_S = 2.0
"""Wall seconds of samples one measurement spans (at least)."""


class SpeedCheck:
    """The measured speed of the plant's clock against the gateway's speed factor.

    Parameters
    ----------
    speed : float
        The gateway's speed factor (plant seconds per wall second, ``--speed``).
    window_s : float
        Wall seconds one measurement spans.
    """

    def __init__(self, speed: float, window_s: float = MIN_WINDOW_S) -> None:
        self.speed = float(speed)
        self.window_s = float(window_s)
        self._start: tuple[float, float] | None = None
        self.mismatch = False
        self.measured: float | None = None

    def feed(self, wall_s: float, plant_s: float) -> str | None:
        """Add one reading; a message when the speeds start (or stop) to disagree.

        Parameters
        ----------
        wall_s : float
            The reading's time on the gateway's monotonic clock, wall s.
        plant_s : float
            The plant time the plant published with it, s.

        Returns
        -------
        str or None
            ``"plant clock runs at 20x ..."`` when a mismatch starts, ``"... matches"``
            when it ends, else None.
        """
        if not (math.isfinite(wall_s) and math.isfinite(plant_s)):
            return None
        if self._start is None or plant_s < self._start[1] or wall_s < self._start[0]:
            self._start = (wall_s, plant_s)  # first sample, or the plant restarted
            return None
        w0, p0 = self._start
        if wall_s - w0 < self.window_s:
            return None
        self._start = (wall_s, plant_s)
        rate = (plant_s - p0) / (wall_s - w0)
        if rate <= 0:  # a clock that does not move is no clock (paused, or not a clock)
            return None
        self.measured = rate
        off = abs(rate / self.speed - 1.0) > TOLERANCE
        if off and not self.mismatch:
            self.mismatch = True
            return (
                f"the plant's clock runs at {rate:.3g}x wall time but the gateway runs at "
                f"--speed {self.speed:g}: periods, rate limits and frozen checks are on the "
                f"wrong clock; start the gateway with --speed {_round(rate)}"
            )
        if not off and self.mismatch:
            self.mismatch = False
            return f"the plant's clock now matches --speed {self.speed:g} ({rate:.3g}x)"
        return None


def _round(rate: float) -> str:
    """A speed factor as one would type it (20, 0.5, 2.5)."""
    return f"{rate:.0f}" if rate >= 5 else f"{rate:.2g}"  # 0 < rate

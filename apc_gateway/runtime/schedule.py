"""Absolute-deadline scheduling: ``next += period``, overruns counted and skipped."""

from __future__ import annotations

import math

__all__ = ["PeriodicSchedule"]


class PeriodicSchedule:
    """Deadlines ``t0 + k * period``; a late cycle skips the missed slots, never bursts.

    Parameters
    ----------
    period : float
        Seconds, ``> 0``.
    start : float
        Monotonic time of the first deadline.

    Attributes
    ----------
    overruns : int
        Cycles that ended after the next deadline.
    missed : int
        Deadline slots skipped because of overruns.
    """

    def __init__(self, period: float, start: float) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.period = float(period)
        self.start = float(start)
        self.index = 0
        self.overruns = 0
        self.missed = 0

    @property
    def deadline(self) -> float:
        """The deadline of the current cycle (monotonic seconds)."""
        return self.start + self.index * self.period

    def advance(self, now: float) -> float:
        """Move to the next deadline after a cycle that finished at ``now``; return it.

        If ``now`` is already past the next deadline, the cycle overran: the slots that
        have passed are skipped (counted in ``missed``) and the next deadline is the first
        one still in the future, so the loop never runs cycles back to back to catch up.
        """
        self.index += 1
        nxt = self.deadline
        if now > nxt:
            self.overruns += 1
            behind = math.floor((now - nxt) / self.period) + 1
            self.index += behind
            self.missed += behind
        return self.deadline

    def lateness(self, now: float) -> float:
        """How far ``now`` is past the current deadline (s, >= 0): the schedule jitter."""
        return max(0.0, now - self.deadline)

"""The step test as a TEST-mode programme of the control loop.

:class:`StepTest` implements :class:`apc_gateway.runtime.test_mode.TestProgramme`: the
loop asks it for the inputs of each period while in TEST. It

* refuses TEST until it has seen the plant (the operating point), when the test would
  leave an input's range from there, when an output is outside its test limits already,
  or when the test has already run;
* adds the designed offsets (:mod:`.signals`) to the inputs found when TEST was granted,
  clipped to the inputs' ranges and rate limits;
* waits while the data is bad (the loop holds; the sequence does not advance);
* ends the test (the loop goes to MANUAL and returns the inputs to their values before the
  test) when the sequence is done, or aborts it the first period an output is outside its
  test limits.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from apc_gateway.runtime.test_mode import TestCommand

from .signals import TestSignal

__all__ = ["StepTest", "TestProgress"]

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]


@dataclass(frozen=True)
class TestProgress:
    """Where a step test is (for the terminal).

    Attributes
    ----------
    state : str
        ``waiting`` (for TEST), ``running``, ``holding`` (bad data), ``finished``,
        ``aborted`` or ``stopped``.
    done, total : int
        Periods of the sequence run, and in all.
    y : ndarray, shape (r,)
    u : ndarray, shape (s,)
    margins : ndarray, shape (r,)
        Distance of each output to its nearer test limit (negative: outside), output units.
    reason : str
        Why it ended, when it did.
    """

    state: str
    done: int
    total: int
    y: np.ndarray
    u: np.ndarray
    margins: np.ndarray
    reason: str = ""


class StepTest:
    """A step test around the operating point found when TEST is granted.

    Parameters
    ----------
    signal : TestSignal
        The designed offsets, shape ``(N, s)``.
    input_names : sequence of str
    input_ranges : sequence of (float, float)
    output_names : sequence of str
    limits : sequence of (float, float)
        Test limits of each output: the test aborts when one is outside.
    event : callable
        ``event(kind, severity, message, data)`` (the loop's).
    """

    def __init__(
        self,
        signal: TestSignal,
        input_names: Sequence[str],
        input_ranges: Sequence[tuple[float, float]],
        output_names: Sequence[str],
        limits: Sequence[tuple[float, float]],
        event: EventFn,
    ) -> None:
        if signal.offsets.shape[1] != len(input_names):
            raise ValueError(
                f"the signal has {signal.offsets.shape[1]} inputs, the loop {len(input_names)}"
            )
        if len(limits) != len(output_names):
            raise ValueError(f"give {len(output_names)} test limits, got {len(limits)}")
        self.signal = signal
        self.inputs = tuple(input_names)
        self.outputs = tuple(output_names)
        self._lo = np.array([r[0] for r in input_ranges], dtype=float)
        self._hi = np.array([r[1] for r in input_ranges], dtype=float)
        self.limits = np.array(limits, dtype=float).reshape(len(output_names), 2)
        self._event = event
        self.u0: np.ndarray | None = None
        self.y0: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._u: np.ndarray | None = None
        self.k = 0
        self.held = 0
        self.state = "waiting"
        self.reason = ""
        self._returned = False

    # ------------------------------------------------------------ the programme
    def refusal(self) -> str | None:
        """Why TEST cannot be granted now (None: it can)."""
        if self.state != "waiting":
            why = f": {self.reason}" if self.reason else ""
            return f"the step test has already run ({self.state}{why})"
        if self._u is None or self._y is None:
            return "no good reading of the plant yet"
        lo, hi = self._u - self.signal.amplitude, self._u + self.signal.amplitude
        for j, name in enumerate(self.inputs):
            if lo[j] < self._lo[j] - 1e-9 or hi[j] > self._hi[j] + 1e-9:
                return (
                    f"{name}: {self._u[j]:g} +- {self.signal.amplitude[j]:g} leaves its range "
                    f"[{self._lo[j]:g}, {self._hi[j]:g}]: move the operating point or lower "
                    "the amplitude"
                )
        outside = self._outside(self._y)
        if outside:
            return outside
        return None

    def observe(self, y: np.ndarray, u_now: np.ndarray, good: bool) -> None:
        """The loop's reading of this cycle (the operating point while waiting)."""
        if good and np.isfinite(y).all() and np.isfinite(u_now).all():
            self._y, self._u = np.array(y, dtype=float), np.array(u_now, dtype=float)

    def start(self) -> None:
        """TEST granted: the operating point is the last good reading."""
        assert self._u is not None and self._y is not None  # the gate saw them
        self.u0, self.y0 = self._u.copy(), self._y.copy()
        self.state, self.k = "running", 0
        self._event(
            "test_started",
            "info",
            f"step test started: {self.signal.describe()}, around "
            + ", ".join(f"{n} {v:g}" for n, v in zip(self.inputs, self.u0.tolist(), strict=True)),
            {
                "signal": self.signal.kind,
                "amplitude": self.signal.amplitude.tolist(),
                "switch_s": self.signal.switch * self.signal.period_s,
                "duration_s": self.signal.duration_s,
                "u0": self.u0.tolist(),
                "y0": self.y0.tolist(),
                "limits": self.limits.tolist(),
            },
        )

    def step(self, y: np.ndarray, u_now: np.ndarray) -> TestCommand:
        """The inputs of this period (or the end of the test)."""
        assert self.u0 is not None
        self.observe(y, u_now, True)
        outside = self._outside(y)
        if outside:
            return self._end("aborted", f"step test aborted: {outside}", aborted=True)
        if self.k >= self.signal.samples:
            return self._end("finished", "step test finished")
        if self.state == "holding":
            self.state = "running"
        u = np.clip(self.u0 + self.signal.offsets[self.k], self._lo, self._hi)
        self.k += 1
        return TestCommand(u)

    def hold(self, reason: str) -> None:
        """Bad data: the sequence waits."""
        self.held += 1
        if self.state == "running":
            self.state = "holding"

    def stop(self, reason: str) -> np.ndarray | None:
        """TEST left: return the inputs before the test (once; None if it never started)."""
        if self.u0 is None or self._returned:
            return None
        self._returned = True
        if self.state in ("running", "holding"):  # revoked (or HOLD) before its end
            self.state, self.reason = "stopped", reason
            self._event(
                "test_stopped",
                "warning",
                f"step test stopped after {self.k * self.signal.period_s:g} of "
                f"{self.signal.duration_s:g} s: {reason}",
                {"reason": reason, "done_s": self.k * self.signal.period_s},
            )
        return self.u0.copy()

    # ------------------------------------------------------------------ helpers
    def _end(self, state: str, reason: str, *, aborted: bool = False) -> TestCommand:
        assert self.u0 is not None
        self.state, self.reason = state, reason
        self._event(
            "test_aborted" if aborted else "test_finished",
            "warning" if aborted else "info",
            reason,
            {
                "reason": reason,
                "done_s": self.k * self.signal.period_s,
                "y": None if self._y is None else self._y.tolist(),
                "limits": self.limits.tolist(),
            },
        )
        return TestCommand(self.u0.copy(), done=reason, aborted=aborted)

    def _outside(self, y: np.ndarray) -> str:
        for i, name in enumerate(self.outputs):
            lo, hi = self.limits[i]
            if not (lo <= y[i] <= hi):
                return f"{name} = {y[i]:.6g} is outside its test limits [{lo:g}, {hi:g}]"
        return ""

    def progress(self) -> TestProgress:
        """Where the test is now."""
        y = self._y if self._y is not None else np.full(len(self.outputs), math.nan)
        u = self._u if self._u is not None else np.full(len(self.inputs), math.nan)
        margins = np.minimum(y - self.limits[:, 0], self.limits[:, 1] - y)
        return TestProgress(self.state, self.k, self.signal.samples, y, u, margins, self.reason)

"""The loop's side of the TEST mode: a step test drives the inputs, the loop keeps the rules.

A :class:`TestProgramme` (``apc_gateway.commissioning.steptest.StepTest``) computes the
inputs of each period; :class:`TestMode` wires it into the
:class:`~apc_gateway.runtime.ControlLoop`'s mode machine and guards what it asks for:

* TEST is granted only through the mode paths of AUTO (the PLC's mode register, the
  ``cmd/mode`` command) and only when the programme's gate lets it (a test is loaded, the
  operating point is known and the test fits inside the inputs' ranges);
* every input the programme asks for is clipped again to the input's range and rate limit
  from the last written value (a second line of defence: the programme already keeps
  them);
* on bad data nothing moves (the programme is told to hold; the loop writes no input);
* leaving TEST for MANUAL or MONITOR (the operator revoked it, the test ended or aborted)
  writes the inputs back to their values before the test at the rate limits, one step a
  period, in the first cycles of the new mode; leaving it for HOLD (bad data, an operator)
  holds the inputs where they are.

The rules as the PLC sees them are in ``docs/plc-interface.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .modes import Mode

__all__ = ["TestCommand", "TestMode", "TestProgramme"]

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]


@dataclass(frozen=True)
class TestCommand:
    """What a step test asks for in one period.

    Attributes
    ----------
    u : ndarray, shape (s,)
        The inputs for this period, in their units.
    done : str or None
        The test has ended (finished, or aborted): why, one line. The loop then goes to
        MANUAL and writes the inputs back to their values before the test instead of `u`.
    aborted : bool
        Ended by a limit (a warning) rather than by finishing its sequence.
    """

    u: np.ndarray
    done: str | None = None
    aborted: bool = False


class TestProgramme(Protocol):
    """A step test as the loop drives it (one instance per test)."""

    def refusal(self) -> str | None:
        """Why TEST cannot be granted now (``None``: it can)."""
        ...

    def observe(self, y: np.ndarray, u_now: np.ndarray, good: bool) -> None:
        """Every cycle with a reading, in every mode: outputs ``(r,)``, inputs ``(s,)``.

        ``u_now`` is what the plant has; ``good`` is False when a measurement is bad.
        """
        ...

    def start(self) -> None:
        """TEST was granted: begin around the operating point observed last."""
        ...

    def step(self, y: np.ndarray, u_now: np.ndarray) -> TestCommand:
        """A good cycle in TEST: the inputs of this period."""
        ...

    def hold(self, reason: str) -> None:
        """A bad cycle in TEST: nothing moves (the sequence waits)."""
        ...

    def stop(self, reason: str) -> np.ndarray | None:
        """TEST was left (``reason``): the inputs before the test ``(s,)``.

        None if it never started (or was stopped already).
        """
        ...


class TestMode:
    """Gate, start/stop and the return ramp of a loop's step test.

    Parameters
    ----------
    programme : TestProgramme
    ranges : sequence of (float, float)
        Each input's range.
    rate_steps : ndarray, shape (s,)
        Largest move of each input per period (``inf``: none).
    event : callable
        ``event(kind, severity, message, data)`` of the loop.
    """

    def __init__(
        self,
        programme: TestProgramme,
        ranges: list[tuple[float, float]],
        rate_steps: np.ndarray,
        event: EventFn,
    ) -> None:
        self.programme = programme
        self._lo = np.array([r[0] for r in ranges], dtype=float)
        self._hi = np.array([r[1] for r in ranges], dtype=float)
        self._step = np.asarray(rate_steps, dtype=float)
        self._event = event
        self.restore_to: np.ndarray | None = None
        """The inputs before the test while the return ramp runs, else None."""
        self._holding = False

    def refusal(self) -> str | None:
        """The TEST gate of the mode machine."""
        return self.programme.refusal()

    def entered(self) -> None:
        """The loop entered TEST."""
        self.restore_to = None
        self._holding = False
        self.programme.start()

    def left(self, new_mode: Mode, reason: str) -> None:
        """The loop left TEST for ``new_mode``: restore the inputs unless it went to HOLD."""
        before = self.programme.stop(reason)
        if before is None:
            return
        if new_mode == Mode.HOLD:
            self._event(
                "test_held",
                "warning",
                f"step test ended in HOLD ({reason}): the inputs are held where they are; "
                "their values before the test were " + ", ".join(f"{v:g}" for v in before.tolist()),
                {"reason": reason, "before": before.tolist()},
            )
            return
        self.restore_to = np.array(before, dtype=float)

    def guard(self, u: np.ndarray, u_last: np.ndarray | None) -> np.ndarray:
        """``u`` clipped to the ranges and to one rate step from ``u_last``."""
        out = np.clip(np.asarray(u, dtype=float), self._lo, self._hi)
        if u_last is not None:
            out = np.clip(out, u_last - self._step, u_last + self._step)
        return out

    def restore_step(self, u_last: np.ndarray | None) -> np.ndarray | None:
        """The next input of the return ramp (None when there is none to write)."""
        if self.restore_to is None:
            return None
        target = self.restore_to
        u = self.guard(target, u_last)
        if np.allclose(u, target, rtol=0.0, atol=1e-12):
            self.restore_to = None
            self._event(
                "test_inputs_restored",
                "info",
                "inputs back to their values before the step test: "
                + ", ".join(f"{v:g}" for v in target.tolist()),
                {"values": target.tolist()},
            )
        return u

    def hold(self, reason: str) -> None:
        """A bad cycle in TEST: say so on the edge, tell the programme."""
        if not self._holding:
            self._holding = True
            self._event(
                "test_holding",
                "warning",
                f"step test holds its inputs: {reason}",
                {"reason": reason},
            )
        self.programme.hold(reason)

    def resumed(self) -> None:
        """A good cycle in TEST after bad ones."""
        if self._holding:
            self._holding = False
            self._event("test_resumed", "info", "step test resumes: data good again", {})

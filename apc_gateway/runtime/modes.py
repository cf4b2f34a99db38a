"""Operating modes of a loop and the rules for moving between them.

========  ===========================================================================
MONITOR   read and publish; nothing is written (the ros2_control read-only state)
MANUAL    the operator's output is written; the controller tracks it and learns
AUTO      the MIMO-APC computes the output
HOLD      the last good (or configured safe) output is held; entered automatically
          after too many bad cycles or a communication loss
TEST      a step test (``apc-gateway steptest``) drives the outputs; granted like AUTO,
          only where a test is loaded (a gate), left for MANUAL when it ends or aborts
========  ===========================================================================

AUTO, TEST (and MANUAL) fall to HOLD on their own after ``bad_cycles_to_hold`` consecutive bad
cycles; a cycle is bad when its data is bad *or* its communication failed, so one late
reply holds the last output for one cycle and a real outage reaches HOLD within
``bad_cycles_to_hold`` periods. AUTO is never re-entered without an operator request. A
request is a *change* of the PLC's mode register: when the gateway leaves a mode on its
own it writes the new mode into that register, so the HMI shows it and the operator has
to write AUTO again.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import Final

__all__ = ["DRIVING_MODES", "Mode", "ModeGate", "ModeMachine"]


class Mode(enum.IntEnum):
    """Operating mode; the values are the default codes of the PLC's mode register."""

    MONITOR = 0
    MANUAL = 1
    AUTO = 2
    HOLD = 3
    TEST = 4


DRIVING_MODES: Final = frozenset({Mode.AUTO, Mode.HOLD, Mode.TEST})
"""Modes in which the gateway's command registers drive the plant (the PLC's rule)."""

ModeGate = Callable[[], "str | None"]
"""A mode's gate: ``None`` grants a request, a string is the refusal reason."""

_NO_TEST = "no step test is loaded (TEST is granted only to apc-gateway steptest)"


class ModeMachine:
    """Mode state with the automatic AUTO -> HOLD fallback.

    Parameters
    ----------
    initial : Mode
        Mode at start.
    bad_cycles_to_hold : int
        Consecutive bad cycles (bad data or failed communication) in AUTO, TEST or MANUAL
        that force HOLD.
    """

    def __init__(self, initial: Mode, bad_cycles_to_hold: int) -> None:
        if bad_cycles_to_hold < 1:
            raise ValueError(f"bad_cycles_to_hold must be >= 1, got {bad_cycles_to_hold}")
        self.mode = initial
        self.bad_cycles_to_hold = bad_cycles_to_hold
        self.bad_cycles = 0
        self.comm_failures = 0
        self._before = (0, 0)
        self._counted = False
        self.reason = "start"
        self.gates: dict[Mode, ModeGate] = {}
        """Extra conditions of a mode request (e.g. TEST: a step test is loaded and ready).
        TEST without a gate is always refused."""

    def request(self, mode: Mode, *, inputs_good: bool) -> tuple[bool, str]:
        """An operator asks for ``mode``; return ``(changed, reason)``.

        AUTO, TEST and MANUAL need good inputs (AUTO is refused while the inputs are bad;
        the loop stays where it is); AUTO and TEST also pass their gate, if any (TEST has
        none unless a step test set one: refused). MONITOR and HOLD are always granted.
        """
        if mode == self.mode:
            return False, f"already in {mode.name}"
        if mode in (Mode.AUTO, Mode.MANUAL, Mode.TEST) and not inputs_good:
            return False, f"{mode.name} refused: inputs are bad"
        gate = self.gates.get(mode)
        refusal = gate() if gate is not None else (_NO_TEST if mode == Mode.TEST else None)
        if refusal is not None:
            return False, f"{mode.name} refused: {refusal}"
        self.mode = mode
        self.bad_cycles = self.comm_failures = 0
        self.reason = "operator request"
        return True, "operator request"

    def observe(self, *, inputs_good: bool, comm_ok: bool) -> tuple[bool, str]:
        """Account for one cycle; return ``(changed, reason)`` when it forces HOLD."""
        self._before = (self.bad_cycles, self.comm_failures)
        self._counted = not (inputs_good and comm_ok)
        if not self._counted:
            self.bad_cycles = self.comm_failures = 0
            return False, ""
        self.bad_cycles += 1
        if not comm_ok:
            self.comm_failures += 1
        return self._check()

    def write_failed(self) -> tuple[bool, str]:
        """The cycle :meth:`observe` accounted for then failed to write: it is a bad cycle.

        A cycle counts once: if its read already made it bad, nothing more is counted.
        """
        if self._counted:
            return False, ""
        self._counted = True
        self.bad_cycles, self.comm_failures = self._before[0] + 1, self._before[1] + 1
        return self._check()

    def _check(self) -> tuple[bool, str]:
        if (
            self.mode in (Mode.AUTO, Mode.MANUAL, Mode.TEST)
            and self.bad_cycles >= self.bad_cycles_to_hold
        ):
            self.mode = Mode.HOLD
            if self.comm_failures == self.bad_cycles:
                self.reason = f"communication lost for {self.bad_cycles} cycles"
            else:
                self.reason = f"{self.bad_cycles} consecutive bad cycles"
            return True, self.reason
        return False, ""

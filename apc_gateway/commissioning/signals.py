"""Test signals of a step test: a random binary sequence or a step sequence per input.

A signal is the offset of each input from its operating point, one row per period:
``offsets[k, j]`` in the input's unit, ``|offsets| <= amplitude[j]``. The step test adds
it to the inputs found when TEST was granted.

* ``prbs``: a generalised random binary sequence (Tulleken 1990, *Automatica* 26(1),
  37-49): every ``switch`` periods each input keeps its sign or flips it with
  probability 1/2, independently of the others (uncorrelated inputs, so a MIMO model is
  identifiable from one test). The clock is a third of the stated time constant
  (Zhu, *Multivariable System Identification for Process Control*, 2001, sec. 3.5).
* ``steps``: the inputs one after the other, ``+a``, back to 0, ``-a``, back to 0, each
  held four time constants (the step settles to 98 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "KINDS",
    "MAX_SAMPLES",
    "SignalDesignError",
    "TestSignal",
    "design_signal",
    "switch_periods",
]

KINDS: Final = ("prbs", "steps")
"""Signal kinds."""

MAX_SAMPLES: Final = 1_000_000
"""Most periods of one test (11.6 days at 1 s): a longer --tau or --duration is a typo."""


class SignalDesignError(ValueError):
    """A test signal cannot be designed from these settings (the message says which)."""


@dataclass(frozen=True)
class TestSignal:
    """A designed test signal.

    Attributes
    ----------
    kind : str
        ``"prbs"`` or ``"steps"``.
    offsets : ndarray, shape (N, s)
        Offset of each input from its operating point per period, input units.
    amplitude : ndarray, shape (s,)
        Largest offset of each input.
    period_s : float
        Sample period, s.
    switch : int
        Periods per PRBS clock (or per step level).
    seed : int
    """

    kind: str
    offsets: np.ndarray
    amplitude: np.ndarray
    period_s: float
    switch: int
    seed: int

    @property
    def samples(self) -> int:
        """Periods in the sequence."""
        return int(self.offsets.shape[0])

    @property
    def duration_s(self) -> float:
        """Length of the sequence, s."""
        return self.samples * self.period_s

    def describe(self) -> str:
        """One line for the data file's header and the terminal."""
        amps = ", ".join(f"{a:g}" for a in self.amplitude.tolist())
        return (
            f"{self.kind}, amplitude {amps}, switching every {self.switch * self.period_s:g} s, "
            f"{self.duration_s:g} s, seed {self.seed}"
        )


def switch_periods(tau_s: float, period_s: float) -> int:
    """PRBS clock in periods: a third of the time constant, at least one period."""
    return max(1, round(tau_s / 3.0 / period_s))


def design_signal(
    kind: Literal["prbs", "steps"],
    amplitude: ArrayLike,
    *,
    tau_s: float,
    period_s: float,
    duration_s: float | None = None,
    seed: int = 1,
) -> TestSignal:
    """Design a test signal.

    Parameters
    ----------
    kind : {"prbs", "steps"}
    amplitude : array_like, shape (s,)
        Largest offset of each input from its operating point (> 0), input units.
    tau_s : float
        Guess of the plant's dominant time constant, s (the PRBS clock is a third of it,
        a step is held four of it).
    period_s : float
        The loop's period, s.
    duration_s : float, optional
        Length of the test, s (default: ``steps`` needs four steps per input; ``prbs``
        40 time constants). A ``steps`` test shorter than its sequence is refused.
    seed : int
        Seed of the PRBS (the same seed gives the same test).

    Returns
    -------
    TestSignal

    Raises
    ------
    SignalDesignError
        With the setting that is wrong.
    """
    amp = np.atleast_1d(np.asarray(amplitude, dtype=float))
    if amp.ndim != 1 or not np.isfinite(amp).all() or (amp <= 0).any():
        raise SignalDesignError(f"amplitude: each must be a finite number > 0, got {amp.tolist()}")
    if kind not in KINDS:
        raise SignalDesignError(f"signal: {kind!r} is not one of {', '.join(KINDS)}")
    for name, x in (("tau", tau_s), ("period", period_s)):
        if not (math.isfinite(x) and x > 0):
            raise SignalDesignError(f"{name}: must be a finite number of seconds > 0, got {x!r}")
    if tau_s < period_s:
        raise SignalDesignError(
            f"tau: {tau_s:g} s is shorter than the loop's period {period_s:g} s: the plant "
            "would settle within one sample (is the period right?)"
        )
    if tau_s / period_s > MAX_SAMPLES:
        raise SignalDesignError(
            f"tau: {tau_s:g} s is over {MAX_SAMPLES} periods of {period_s:g} s: no step test "
            "can be that long (is the unit seconds?)"
        )
    s = amp.size
    if kind == "steps":
        hold = max(1, math.ceil(4.0 * tau_s / period_s))
        levels = (1.0, 0.0, -1.0, 0.0)
        need = hold * len(levels) * s
        if need > MAX_SAMPLES:
            raise SignalDesignError(
                f"tau: the step sequence would take {need} periods of {period_s:g} s, over "
                f"{MAX_SAMPLES}"
            )
        n = need if duration_s is None else _samples(duration_s, period_s)
        if n < need:
            raise SignalDesignError(
                f"duration: {duration_s:g} s is shorter than the step sequence "
                f"({need * period_s:g} s: {len(levels)} levels x {hold * period_s:g} s x "
                f"{s} inputs)"
            )
        out = np.zeros((n, s))
        k = 0
        for j in range(s):
            for level in levels:
                out[k : k + hold, j] = level * amp[j]
                k += hold
        return TestSignal(kind, out, amp, period_s, hold, seed)
    switch = switch_periods(tau_s, period_s)
    n = _samples(40.0 * tau_s if duration_s is None else duration_s, period_s)
    if n < 8 * switch:
        raise SignalDesignError(
            f"duration: {n * period_s:g} s holds fewer than 8 switching intervals of "
            f"{switch * period_s:g} s: too short to excite the plant"
        )
    rng = np.random.default_rng(seed)
    clocks = math.ceil(n / switch)
    flips = rng.random((clocks, s)) < 0.5
    flips[0] = False
    signs = np.where(np.cumsum(flips, axis=0) % 2 == 0, 1.0, -1.0)
    for j in range(s):  # every input must switch (a constant input identifies nothing)
        if np.all(signs[:, j] == signs[0, j]):
            signs[clocks // 2 :, j] *= -1.0
    out = np.repeat(signs, switch, axis=0)[:n] * amp
    return TestSignal("prbs", out, amp, period_s, switch, seed)


def _samples(duration_s: float, period_s: float) -> int:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise SignalDesignError(
            f"duration: must be a finite number of seconds > 0, got {duration_s!r}"
        )
    periods = duration_s / period_s
    if periods > MAX_SAMPLES:
        raise SignalDesignError(
            f"duration: {duration_s:g} s is {periods:.3g} periods of {period_s:g} s: a test "
            f"holds at most {MAX_SAMPLES}"
        )
    return max(1, round(periods))

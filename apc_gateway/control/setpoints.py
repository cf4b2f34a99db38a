"""Operator limits of the controlled variables (CV operating limits) and setpoint clamping.

An operator bounds where each controlled variable may be driven: high and low operating
limits per output, narrower than the transmitter range, changed at run time from the PLC
or an HMI. A setpoint outside them is clamped onto the nearer limit (the limit wins over
the setpoint) and the clamp is reported, so the loop can raise an event. What the law then
does when the inputs cannot hold every output at its (clamped) setpoint is decided by the
outputs' priority weights (:mod:`apc_gateway.control.constrained`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._checks import as_finite_vector, broadcast_vector
from .errors import ParameterError

__all__ = ["OperatingLimits", "SetpointClamp", "clamp_setpoints"]


@dataclass(frozen=True, eq=False)
class SetpointClamp:
    """Setpoints after the operating limits.

    Attributes
    ----------
    values : ndarray, shape (r,)
        The setpoints inside the limits (output units).
    clamped : ndarray of bool, shape (r,)
        Which setpoints were moved onto a limit.
    requested : ndarray, shape (r,)
        The setpoints as requested.
    """

    values: np.ndarray
    clamped: np.ndarray
    requested: np.ndarray

    @property
    def any(self) -> bool:
        """Whether any setpoint was clamped."""
        return bool(self.clamped.any())


@dataclass(frozen=True, eq=False)
class OperatingLimits:
    """Low and high operating limits of ``r`` outputs; ``-inf``/``inf`` for none.

    Parameters
    ----------
    low, high : array_like, shape (r,) or scalar
        Limits in output units, ``low <= high``.
    size : int
        ``r``.
    """

    low: ArrayLike
    high: ArrayLike
    size: int = 1

    def __post_init__(self) -> None:
        lo = broadcast_vector(self.low, self.size, "low")
        hi = broadcast_vector(self.high, self.size, "high")
        if (lo > hi).any():
            i = int(np.flatnonzero(lo > hi)[0])
            raise ParameterError(f"operating limit low[{i}] = {lo[i]} is above high[{i}] = {hi[i]}")
        for name, arr in (("low", lo), ("high", hi)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "_none", bool(np.isneginf(lo).all() and np.isposinf(hi).all()))
        object.__setattr__(self, "_no_clamp", np.zeros(self.size, dtype=bool))

    @classmethod
    def unlimited(cls, size: int) -> OperatingLimits:
        """No operating limits on ``size`` outputs."""
        return cls(-np.inf, np.inf, size)

    def clamp(self, ysp: ArrayLike) -> SetpointClamp:
        """Clamp setpoints into the limits; see :func:`clamp_setpoints`."""
        if isinstance(ysp, np.ndarray) and ysp.shape == (self.size,):  # type: ignore[attr-defined]
            return self.clamp_checked(as_finite_vector(ysp, self.size, "ysp"))
        return clamp_setpoints(ysp, self.low, self.high)

    def clamp_checked(self, sp: np.ndarray) -> SetpointClamp:
        """:meth:`clamp` of a finite float vector of shape ``(size,)`` the caller owns.

        The per-sample path of the controller, which checked ``sp`` already; the limits
        were checked when they were made.
        """
        if self._none:  # type: ignore[attr-defined]
            return SetpointClamp(values=sp, clamped=self._no_clamp, requested=sp)  # type: ignore[attr-defined]
        values = np.minimum(np.maximum(sp, self.low), self.high)
        return SetpointClamp(values=values, clamped=values != sp, requested=sp)


def clamp_setpoints(ysp: ArrayLike, low: ArrayLike, high: ArrayLike) -> SetpointClamp:
    """Clamp each setpoint into ``[low_i, high_i]`` and say which were clamped.

    Parameters
    ----------
    ysp : array_like, shape (r,)
        Requested setpoints (output units), finite.
    low, high : array_like, shape (r,) or scalar
        Operating limits; ``-inf``/``inf`` for none.

    Returns
    -------
    SetpointClamp

    Raises
    ------
    MeasurementError
        If a setpoint is not finite.
    ParameterError
        If a low limit is above its high limit.
    """
    sp = np.array(ysp, dtype=float, copy=True).reshape(-1)
    sp = as_finite_vector(sp, sp.size, "ysp")
    lo = broadcast_vector(low, sp.size, "low")
    hi = broadcast_vector(high, sp.size, "high")
    if (lo > hi).any():
        i = int(np.flatnonzero(lo > hi)[0])
        raise ParameterError(f"operating limit low[{i}] = {lo[i]} is above high[{i}] = {hi[i]}")
    values = np.minimum(np.maximum(sp, lo), hi)
    return SetpointClamp(values=values, clamped=values != sp, requested=sp)

"""Performance indices of a tracking run: ISE, IAE, ITAE, overshoot and settling time.

The integral indices are rectangle sums scaled by the sample time, per output::

    ISE = T sum_k e_k^2,   IAE = T sum_k |e_k|,   ITAE = T sum_k t_k |e_k|

with ``e = y_sp - y`` and ``t_k = k T`` measured from the start of the window. Always state
the scenario and window with the numbers (published tables often give raw sums).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .errors import DimensionError, ParameterError

__all__ = ["iae", "ise", "itae", "overshoot", "settling_time"]


def _errors(y: ArrayLike, ysp: ArrayLike, sample_time: float) -> np.ndarray:
    ya = np.asarray(y, dtype=float)
    sa = np.broadcast_to(np.asarray(ysp, dtype=float), ya.shape)
    if ya.ndim not in (1, 2) or ya.shape[0] < 1:
        raise DimensionError(f"y must have shape (N,) or (N, r), got {ya.shape}")
    if not sample_time > 0:
        raise ParameterError(f"sample_time must be > 0, got {sample_time!r}")
    return sa - ya


def ise(y: ArrayLike, ysp: ArrayLike, sample_time: float) -> np.ndarray:
    """Integral of squared error per output, ``T sum e^2``; shape ``(r,)`` (or scalar)."""
    e = _errors(y, ysp, sample_time)
    return sample_time * np.sum(e * e, axis=0)


def iae(y: ArrayLike, ysp: ArrayLike, sample_time: float) -> np.ndarray:
    """Integral of absolute error per output, ``T sum |e|``."""
    return sample_time * np.sum(np.abs(_errors(y, ysp, sample_time)), axis=0)


def itae(y: ArrayLike, ysp: ArrayLike, sample_time: float) -> np.ndarray:
    """Integral of time-weighted absolute error per output, ``T sum t |e|`` (t from 0)."""
    e = np.abs(_errors(y, ysp, sample_time))
    t = sample_time * np.arange(e.shape[0])
    return sample_time * np.tensordot(t, e, axes=(0, 0))


def overshoot(y: ArrayLike, y_start: float, y_final: float) -> float:
    """Overshoot of a step response in percent of the step size (0 when none).

    Parameters
    ----------
    y : array_like, shape (N,)
        Response of one output over the step's window.
    y_start, y_final : float
        Value before the step and the setpoint after it.
    """
    ya = np.asarray(y, dtype=float)
    step = y_final - y_start
    if step == 0:
        raise ParameterError("overshoot is undefined for a zero step")
    beyond = (ya - y_final) / step
    return float(max(0.0, 100.0 * np.max(beyond)))


def settling_time(
    t: ArrayLike, y: ArrayLike, y_final: float, band: float, t_step: float | None = None
) -> float:
    """Time after ``t_step`` from which ``|y - y_final| <= band`` holds to the end.

    Returns ``inf`` if the response never settles within the window.
    """
    ta = np.asarray(t, dtype=float)
    ya = np.asarray(y, dtype=float)
    if ta.shape != ya.shape:
        raise DimensionError(f"t and y must have the same shape, got {ta.shape} and {ya.shape}")
    t0 = ta[0] if t_step is None else t_step
    outside = np.flatnonzero(np.abs(ya - y_final) > band)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == ya.size - 1:
        return float("inf")
    return float(ta[last + 1] - t0)

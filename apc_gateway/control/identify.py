"""Batch least-squares identification of a MIMO-ARX model from recorded data.

An engineer's usual way to obtain a prior model for the controller: excite the plant
(steps or a PRBS around the operating point), record ``y`` and ``u``, fit eq. (1).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ._checks import positive_int
from .arx import ArxModel
from .errors import DimensionError

__all__ = ["fit_arx"]


def fit_arx(
    y: ArrayLike, u: ArrayLike, n: int, m: int, *, bias: bool = False, incremental: bool = False
) -> ArxModel:
    """Fit ``y(k) = sum A_i y(k-i) + sum B_i u(k-i) [+ c]`` by linear least squares.

    Parameters
    ----------
    y : array_like, shape (N, r)
        Outputs ``y(0) .. y(N-1)``.
    u : array_like, shape (N, s)
        Inputs ``u(0) .. u(N-1)``; ``u(k)`` acts on ``y(k+1)``.
    n, m : int
        Orders.
    bias : bool
        Also estimate the constant term ``c``.
    incremental : bool
        Fit the increments model ``Dy(k) = sum A_i Dy(k-i) + sum B_i Du(k-i)`` instead
        (for the controller's ``offset="delta"``); ``bias`` must then be false.

    Returns
    -------
    ArxModel
    """
    ya = np.asarray(y, dtype=float)
    ua = np.asarray(u, dtype=float)
    n, m = positive_int(n, "n"), positive_int(m, "m")
    if ya.ndim != 2 or ua.ndim != 2 or ya.shape[0] != ua.shape[0]:
        raise DimensionError(f"y and u must be (N, r) and (N, s), got {ya.shape} and {ua.shape}")
    if incremental:
        if bias:
            raise DimensionError("an increments model has no constant term")
        ya, ua = np.diff(ya, axis=0), np.diff(ua, axis=0)
    N, r = ya.shape
    s = ua.shape[1]
    start = max(n, m)
    rows = N - start
    d = r * n + s * m + int(bias)
    if rows < d:
        raise DimensionError(f"need at least {d + start} samples to fit {d} parameters, got {N}")
    cols = [ya[start - i : N - i] for i in range(1, n + 1)]
    cols += [ua[start - i : N - i] for i in range(1, m + 1)]
    if bias:
        cols.append(np.ones((rows, 1)))
    Psi = np.hstack(cols)
    theta, *_ = np.linalg.lstsq(Psi, ya[start:], rcond=None)
    return ArxModel.from_theta(theta, r, s, n, m)

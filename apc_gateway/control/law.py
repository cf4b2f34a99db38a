"""The control law of eq. (28): solve ``H u = y_d - free`` for the input held over the horizon.

* ``r == s``: LU factorisation and inverse (LAPACK ``getrf``/``getri``), which also give
  the exact reciprocal condition number in the 1-norm, ``1 / (||H||_1 ||H^-1||_1)``.
* ``r > s`` (more outputs than inputs): least squares, ``u = argmin ||H u - rhs||``.
* ``r < s`` (more inputs than outputs): minimum-norm *move*, ``u = u_prev + H^+ (rhs -
  H u_prev)``, so inputs the outputs do not need stay where they are instead of being
  driven to zero.

When the reciprocal condition number is below ``rcond_min`` the law is solved as a damped
least-squares problem anchored at the last applied input,
``min ||H u - rhs||^2 + lambda^2 ||u - u_prev||^2`` with ``lambda = sigma_max sqrt(rcond_min)``,
which moves little along directions the model cannot see. When ``H`` is zero or not finite
the last input is kept. Neither case can return ``inf`` or ``NaN``; the outcome is reported
in :class:`LawStatus`.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from scipy.linalg import blas, lapack

__all__ = ["LawStatus", "solve_law"]

_dgetrf, _dgetri, _dlange = lapack.dgetrf, lapack.dgetri, lapack.dlange
_dgemv, _ddot = blas.dgemv, blas.ddot


class LawStatus(enum.IntEnum):
    """How the last control law was solved."""

    OK = 0
    """Well-conditioned: exact solution of eq. (28) (or least squares / minimum norm)."""
    ILL_CONDITIONED = 1
    """Reciprocal condition number below the limit: damped solution around ``u_prev``."""
    SINGULAR = 2
    """``H`` is zero or not finite: the previous input is kept."""


def _damped(
    H: np.ndarray, rhs: np.ndarray, u_prev: np.ndarray, rcond_min: float
) -> tuple[np.ndarray, float, LawStatus]:
    try:
        U, sig, Vt = np.linalg.svd(H, full_matrices=False)
    except np.linalg.LinAlgError:
        return u_prev.copy(), 0.0, LawStatus.SINGULAR
    smax = float(sig[0]) if sig.size else 0.0
    if not (math.isfinite(smax) and smax > 0.0):
        return u_prev.copy(), 0.0, LawStatus.SINGULAR
    rcond = float(sig[-1] / smax)
    resid = rhs - H @ u_prev
    if rcond >= rcond_min:  # well conditioned (non-square path): plain pseudo-inverse
        move = Vt.T @ ((U.T @ resid) / sig)
        status = LawStatus.OK
    else:
        lam2 = smax * smax * rcond_min
        move = Vt.T @ ((U.T @ resid) * (sig / (sig * sig + lam2)))
        status = LawStatus.ILL_CONDITIONED
    u = u_prev + move
    if not np.isfinite(u).all():
        return u_prev.copy(), rcond, LawStatus.SINGULAR
    return u, rcond, status


def solve_law(
    H: np.ndarray, rhs: np.ndarray, u_prev: np.ndarray, rcond_min: float = 1e-9
) -> tuple[np.ndarray, float, LawStatus]:
    """Solve eq. (28) for ``u``.

    Parameters
    ----------
    H : ndarray, shape (r, s)
        ``H^(Np)``.
    rhs : ndarray, shape (r,)
        ``y_d(k+Np) - sum E y - sum G u`` (the bracket of eq. 28).
    u_prev : ndarray, shape (s,)
        Last applied input, the anchor of the damped and minimum-move solutions.
    rcond_min : float
        Reciprocal condition number below which ``H`` counts as ill-conditioned.

    Returns
    -------
    u : ndarray, shape (s,)
        Always finite.
    rcond : float
        Reciprocal condition number of ``H`` (1-norm estimate for square ``H``, else
        ``sigma_min / sigma_max``); 0 when singular.
    status : LawStatus
    """
    r, s = H.shape
    if r != s:
        return _damped(H, rhs, u_prev, rcond_min)
    lu, piv, info = _dgetrf(H)
    if info != 0:  # exactly singular pivot (or NaN)
        return _damped(H, rhs, u_prev, rcond_min)
    inv, info = _dgetri(lu, piv)
    if info != 0:
        return _damped(H, rhs, u_prev, rcond_min)
    # Exact 1-norm condition number from the explicit inverse (cheaper than gecon here).
    denom = _dlange("1", H) * _dlange("1", inv)
    rcond = 1.0 / denom if denom > 0.0 else 0.0
    if not rcond >= rcond_min:  # also catches NaN
        return _damped(H, rhs, u_prev, rcond_min)
    u = _dgemv(1.0, inv, rhs)
    if not math.isfinite(_ddot(u, u)):
        return _damped(H, rhs, u_prev, rcond_min)
    return u, rcond, LawStatus.OK

"""The control law of eq. (28): solve ``H u = y_d - free`` for the input held over the horizon.

* ``r == s``: LU factorisation and inverse (LAPACK ``getrf``/``getri``), which also give
  the exact reciprocal condition number in the 1-norm, ``1 / (||H||_1 ||H^-1||_1)``.
* ``r > s`` (more outputs than inputs): least squares, ``u = argmin ||H u - rhs||``.
* ``r < s`` (more inputs than outputs): minimum-norm *move*, ``u = u_prev + H^+ (rhs -
  H u_prev)``, so inputs the outputs do not need stay where they are instead of being
  driven to zero.

When the reciprocal condition number is below ``rcond_min`` the law is solved as a damped
least-squares problem anchored at the last applied input,
``min ||H u - rhs||^2 + lambda^2 ||u - u_prev||^2`` with ``lambda = sigma_max rcond_min``,
which moves little along directions the model cannot see; at the threshold the weakest
direction keeps half of its exact gain, so the law does not jump when an adapting model
crosses it. (The square path measures ``rcond`` in the 1-norm, the damped and non-square
paths as ``sigma_min / sigma_max``.) When ``H`` is zero or not finite
the last input is kept. Neither case can return ``inf`` or ``NaN``; the outcome is reported
in :class:`LawStatus`. :func:`factorize_law` does the work that depends on ``H`` only, so
a controller whose model did not change at a sample reuses it.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from scipy.linalg import blas, lapack

__all__ = ["LawFactor", "LawStatus", "factorize_law", "solve_law"]

_dgetrf, _dgetri, _dlange = lapack.dgetrf, lapack.dgetri, lapack.dlange
_dgemv = blas.dgemv


class LawStatus(enum.IntEnum):
    """How the last control law was solved."""

    OK = 0
    """Well-conditioned: exact solution of eq. (28) (or least squares / minimum norm)."""
    ILL_CONDITIONED = 1
    """Reciprocal condition number below the limit: damped solution around ``u_prev``."""
    SINGULAR = 2
    """``H`` is zero or not finite: the previous input is kept."""


class LawFactor:
    """A factorisation of ``H`` that solves eq. (28) for any right-hand side.

    ``u = W rhs`` when ``anchored`` is false (an exact square solve), otherwise
    ``u = u_prev + W (rhs - H u_prev)`` (least squares, minimum move or damped).

    Attributes
    ----------
    W : ndarray, shape (s, r)
    anchored : bool
    rcond : float
        Reciprocal condition number of ``H`` (0 when singular).
    status : LawStatus
    """

    __slots__ = ("W", "anchored", "rcond", "status")

    def __init__(self, W: np.ndarray, anchored: bool, rcond: float, status: LawStatus) -> None:
        # a plain slotted class: it is built every sample while the model adapts
        self.W = W
        self.anchored = anchored
        self.rcond = rcond
        self.status = status

    def solve(self, H: np.ndarray, rhs: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Return ``u``, shape ``(s,)``; finite whenever ``rhs`` and ``u_prev`` are."""
        if self.status is LawStatus.SINGULAR:
            return u_prev.copy()
        if not self.anchored:
            return _dgemv(1.0, self.W, rhs)
        return u_prev + self.W @ (rhs - H @ u_prev)


def _anchored(H: np.ndarray, rcond_min: float) -> LawFactor:
    r, s = H.shape
    if not np.isfinite(H).all():
        return LawFactor(np.zeros((s, r)), True, 0.0, LawStatus.SINGULAR)
    try:
        with np.errstate(all="ignore"):
            U, sig, Vt = np.linalg.svd(H, full_matrices=False)
    except np.linalg.LinAlgError:
        return LawFactor(np.zeros((s, r)), True, 0.0, LawStatus.SINGULAR)
    smax = float(sig[0]) if sig.size else 0.0
    if not (math.isfinite(smax) and smax > 0.0):
        return LawFactor(np.zeros((s, r)), True, 0.0, LawStatus.SINGULAR)
    rcond = float(sig[-1] / smax)
    with np.errstate(all="ignore"):
        if rcond >= rcond_min:  # well conditioned, non-square: the pseudo-inverse
            W = (Vt.T / sig) @ U.T
            status = LawStatus.OK
        else:
            # lambda = sigma_max rcond_min: at the threshold the weakest direction keeps
            # half its gain (no jump of 1/rcond_min between two nearly equal models).
            lam2 = (smax * rcond_min) ** 2
            W = (Vt.T * (sig / (sig * sig + lam2))) @ U.T
            status = LawStatus.ILL_CONDITIONED
    if not np.isfinite(W).all():
        return LawFactor(np.zeros((s, r)), True, rcond, LawStatus.SINGULAR)
    return LawFactor(W, True, rcond, status)


def factorize_law(H: np.ndarray, rcond_min: float = 1e-6) -> LawFactor:
    """Factorise ``H`` once; reuse the result while the model does not change.

    Parameters
    ----------
    H : ndarray, shape (r, s)
        ``H^(Np)``.
    rcond_min : float
        Reciprocal condition number below which ``H`` counts as ill-conditioned.
    """
    r, s = H.shape
    if r != s:
        return _anchored(H, rcond_min)
    lu, piv, info = _dgetrf(H)
    if info != 0:  # exactly singular pivot (or NaN)
        return _anchored(H, rcond_min)
    inv, info = _dgetri(lu, piv)
    if info != 0:
        return _anchored(H, rcond_min)
    # Exact 1-norm condition number from the explicit inverse (cheaper than gecon here).
    denom = _dlange("1", H) * _dlange("1", inv)
    rcond = 1.0 / denom if denom > 0.0 else 0.0
    if not rcond >= rcond_min:  # also catches NaN
        return _anchored(H, rcond_min)
    return LawFactor(inv, False, rcond, LawStatus.OK)


def solve_law(
    H: np.ndarray, rhs: np.ndarray, u_prev: np.ndarray, rcond_min: float = 1e-6
) -> tuple[np.ndarray, float, LawStatus]:
    """Solve eq. (28) for ``u`` (factorise and solve in one call).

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
        Always finite for finite ``rhs`` and ``u_prev``.
    rcond : float
        Reciprocal condition number of ``H`` (exact 1-norm value for square ``H``, else
        ``sigma_min / sigma_max``); 0 when singular.
    status : LawStatus
    """
    factor = factorize_law(H, rcond_min)
    u = factor.solve(H, rhs, u_prev)
    if not np.isfinite(u).all():
        return u_prev.copy(), factor.rcond, LawStatus.SINGULAR
    return u, factor.rcond, factor.status

"""Free response of the law from T-filtered data: the observer polynomial of the predictor.

The paper's predictor (eq. 19) uses the raw past outputs ``y(k), y(k-1), ...``; in the
increments form the absolute model has an integrator and ``E^(Np)`` differentiates them,
so every sample of sensor noise reaches the pumps amplified (about 26 V/V on the paper's
tank). The remedy of generalised predictive control is the observer, or "T", polynomial
(Clarke and Mohtadi 1989, *Properties of generalized predictive control*, Automatica
25(6), 859-875; Yoon and Clarke 1995, *Observer design in receding-horizon predictive
control*, Int. J. Control 61(1), 171-191): with a monic stable filter
``T(q^-1) = 1 + t_1 q^-1 + ... + t_nt q^-nt`` acting on every output and input,
``y_f = y / T`` and ``u_f = u / T`` obey the same ARX model (``A y_f = B u_f + c / T(1)``),
so ``y(k+Np) = T(q^-1) y_f(k+Np)`` can be predicted from the filtered histories::

    y^(k+Np) = y_f^(k+Np) + t_1 y_f^(k+Np-1) + ... + t_nt y_f^(k+Np-nt)

where ``y_f^`` is the ARX recursion on filtered data with the future filtered input
``u_f(k+j) = u* - sum t_i u_f(k+j-i)`` for the input ``u*`` held over the horizon. The
result is again ``y^(k+Np) = K_T z(k) + H u*``: the law keeps its closed form. Two exact
properties (tested):

* The forced response is the paper's ``H`` (``T`` and the model commute), so the law's
  gain on the setpoint path and its steady state are unchanged.
* For data that obey the model exactly (no noise, no mismatch), ``K_T z(k)`` equals the
  paper's free response ``K x(k)``: the nominal setpoint response is unchanged. Only the
  reaction to what the model does not explain (noise, disturbances, mismatch) is
  filtered, and noise is attenuated above the filter's corner.

The state is ``z(k) = [y_f(k) .. y_f(k-Ly+1) | u_f(k-1) .. u_f(k-Lu) | 1]`` with
``Ly = max(na, nt + 1)`` and ``Lu = max(ma, nt, 1)``; it is part of the controller's
state. This module knows nothing of the controller: it is given the absolute model rows.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas

from ._checks import positive_int
from .errors import DimensionError, ParameterError

_dgemv = blas.dgemv

__all__ = ["FilteredPredictor", "observer_polynomial"]


def observer_polynomial(tau: float, sample_time: float, order: int = 1) -> np.ndarray:
    """Coefficients ``[t_1 .. t_nt]`` of ``T(q^-1) = (1 - a q^-1)^order``, ``a = exp(-T/tau)``.

    Parameters
    ----------
    tau : float
        Filter time constant in s, ``>= 0``; 0 returns no coefficients (``T = 1``, the
        paper's predictor).
    sample_time : float
        Controller period ``T`` in s.
    order : int
        Number of repeated poles, ``>= 1``.

    Returns
    -------
    ndarray, shape (order,) or (0,)
    """
    if not (math.isfinite(tau) and tau >= 0.0):
        raise ParameterError(f"the noise filter time constant must be >= 0 s, got {tau!r}")
    if not (math.isfinite(sample_time) and sample_time > 0.0):
        raise ParameterError(f"sample_time must be > 0 s, got {sample_time!r}")
    order = positive_int(order, "order")
    if tau == 0.0:
        return np.zeros(0)
    a = math.exp(-sample_time / tau)
    poly = np.array([1.0])
    for _ in range(order):
        poly = np.convolve(poly, [1.0, -a])
    return poly[1:].copy()


class FilteredPredictor:
    """``K_T`` and the filtered state ``z`` of the observer-polynomial predictor.

    Parameters
    ----------
    r, s, na, ma : int
        Sizes and orders of the *absolute* prediction model.
    horizon : int
        ``Np >= 1``.
    t : array_like, shape (nt,)
        ``t_1 .. t_nt`` of the monic filter ``T``; its roots must lie inside the unit circle.
    bias : bool
        Whether the model rows end with a constant-term column.

    Attributes
    ----------
    K : ndarray, shape (r, dz)
        ``K_T`` after :meth:`update`: the free response is ``K @ z``.
    H : ndarray, shape (r, s)
        Forced response of the held input after :meth:`update` (equals the paper's ``H``).
    z : ndarray, shape (dz,)
        The filtered histories (update with :meth:`push_output` / :meth:`push_input`).
    """

    def __init__(
        self, r: int, s: int, na: int, ma: int, horizon: int, t: ArrayLike, *, bias: bool = False
    ) -> None:
        self.r, self.s = positive_int(r, "r"), positive_int(s, "s")
        self.na, self.ma = positive_int(na, "na"), positive_int(ma, "ma")
        self.horizon = positive_int(horizon, "horizon")
        tc = np.asarray(t, dtype=float).reshape(-1)
        if tc.size < 1 or not np.isfinite(tc).all():
            raise ParameterError("the observer polynomial needs at least one finite coefficient")
        roots = np.roots(np.concatenate(([1.0], tc)))
        if np.max(np.abs(roots), initial=0.0) >= 1.0:
            raise ParameterError(f"the observer polynomial must be stable, roots {roots}")
        self.t = tc
        self.nt = nt = tc.size
        self.gain = 1.0 + float(tc.sum())  # T(1)
        self.bias = bool(bias)
        self.Ly = Ly = max(na, nt + 1)
        self.Lu = Lu = max(ma, nt, 1)
        self._ub = r * Ly  # first u_f column
        self.dz = dz = r * Ly + s * Lu + 1
        self.z = np.zeros(dz)
        self.z[-1] = 1.0
        self._Phi = np.zeros((dz, dz))
        self._Gamma = np.zeros((dz, s))
        # Fixed parts of Phi: shifts, the filter of the future input, the constant.
        Phi, ub = self._Phi, self._ub
        Phi[r:ub, : ub - r] = np.eye(ub - r)  # y_f(k-i+1) -> y_f(k-i)
        eye_s = np.eye(s)
        for i in range(1, nt + 1):  # u_f(k) = u* - sum t_i u_f(k-i)
            Phi[ub : ub + s, ub + (i - 1) * s : ub + i * s] = -tc[i - 1] * eye_s
        if Lu > 1:
            Phi[ub + s : ub + Lu * s, ub : ub + (Lu - 1) * s] = np.eye((Lu - 1) * s)
        Phi[dz - 1, dz - 1] = 1.0
        self._Gamma[ub : ub + s] = eye_s
        self._C = np.zeros((r, dz))
        eye_r = np.eye(r)
        self._C[:, :r] = eye_r
        for i in range(1, nt + 1):
            self._C[:, i * r : (i + 1) * r] = tc[i - 1] * eye_r
        self.K = np.zeros((r, dz))
        self._one = np.zeros((r, dz))  # one_step's rows for the model of the last update
        self.H = np.zeros((r, s))

    def update(self, M: np.ndarray) -> None:
        """Recompute ``K`` and ``H`` for the absolute model rows ``M``.

        Parameters
        ----------
        M : ndarray, shape (r, r na + s ma [+ 1])
            ``[A_1 .. A_na | B_1 .. B_ma | c]`` (``Theta^T`` of the absolute model).
        """
        r, s, na, ma, nt = self.r, self.s, self.na, self.ma, self.nt
        dA = r * na
        if M.shape != (r, dA + s * ma + int(self.bias)):
            raise DimensionError(f"model rows have shape {M.shape}, need {(r, dA + s * ma)}")
        Phi, ub, tc = self._Phi, self._ub, self.t
        top = Phi[:r]
        top[:] = 0.0
        top[:, :dA] = M[:, :dA]
        B1 = M[:, dA : dA + s]
        for i in range(2, ma + 1):  # B_i u_f(k+1-i): the u_f(k-(i-1)) slot
            top[:, ub + (i - 2) * s : ub + (i - 1) * s] += M[:, dA + (i - 1) * s : dA + i * s]
        for i in range(1, nt + 1):  # B_1 u_f(k) with u_f(k) = u* - sum t_i u_f(k-i)
            top[:, ub + (i - 1) * s : ub + i * s] -= tc[i - 1] * B1
        if self.bias:
            top[:, -1] = M[:, -1] / self.gain
        self._Gamma[:r] = B1
        R = self._C.copy()
        H = np.zeros((r, s))
        for _ in range(self.horizon):
            H += R[:, :r] @ B1 + R[:, ub : ub + s]  # R Gamma
            R = self._times_phi(R, top)
        self.K[:] = R
        self.H[:] = H
        # one_step(M) as one product with z: the model's rows in the filtered slots, the
        # filter's t_i on the diagonals of y_f(k-i+1), the constant over T(1)
        one = self._one
        one[:] = 0.0
        one[:, :dA] = M[:, :dA]
        one[:, ub : ub + s * ma] = M[:, dA : dA + s * ma]
        for i in range(nt):
            one[:, i * r : (i + 1) * r] += tc[i] * np.eye(r)
        if self.bias:
            one[:, -1] = M[:, -1] / self.gain

    def _times_phi(self, R: np.ndarray, top: np.ndarray) -> np.ndarray:
        """``R @ Phi`` from Phi's structure (the model rows, shifts, the input's filter).

        ``O(r dz)`` besides the one ``(r, r) @ (r, dz)`` product of the model rows,
        instead of a dense ``(r, dz) @ (dz, dz)``.
        """
        r, s, ub, Lu, nt = self.r, self.s, self._ub, self.Lu, self.nt
        out = R[:, :r] @ top
        out[:, : ub - r] += R[:, r:ub]  # y_f(k-i+1) -> y_f(k-i)
        u0 = R[:, ub : ub + s]
        for i in range(1, nt + 1):  # u_f(k) = u* - sum t_i u_f(k-i)
            out[:, ub + (i - 1) * s : ub + i * s] -= self.t[i - 1] * u0
        if Lu > 1:
            out[:, ub : ub + (Lu - 1) * s] += R[:, ub + s : ub + Lu * s]
        out[:, -1] += R[:, -1]
        return out

    # ----------------------------------------------------------------- state
    def reset(self, y0: np.ndarray, u0: np.ndarray) -> None:
        """Fill the filtered histories with the filter's steady state at ``(y0, u0)``."""
        r, s, ub = self.r, self.s, self._ub
        self.z[:ub] = np.tile(y0 / self.gain, self.Ly)
        self.z[ub : ub + self.Lu * s] = np.tile(u0 / self.gain, self.Lu)
        self.z[-1] = 1.0
        del r

    def push_output(self, y: np.ndarray) -> None:
        """Shift in ``y_f(k) = y(k) - sum t_i y_f(k-i)``, shape ``(r,)``."""
        r, ub, z = self.r, self._ub, self.z
        yf = y - self.t @ z[: self.nt * r].reshape(self.nt, r)
        z[r:ub] = z[: ub - r].copy()
        z[:r] = yf

    def push_input(self, u: np.ndarray) -> None:
        """Shift in ``u_f(k) = u(k) - sum t_i u_f(k-i)``, shape ``(s,)``."""
        s, ub, z = self.s, self._ub, self.z
        end = ub + self.Lu * s
        uf = u - self.t @ z[ub : ub + self.nt * s].reshape(self.nt, s)
        z[ub + s : end] = z[ub : end - s].copy()
        z[ub : ub + s] = uf

    def predict_next(self) -> np.ndarray:
        """:meth:`one_step` for the model of the last :meth:`update`, in one product, ``(r,)``.

        The per-cycle form (the loop's model check asks every cycle); equal to
        ``one_step(M)`` up to rounding while ``M`` is the model last passed to
        :meth:`update`.
        """
        return _dgemv(1.0, self._one, self.z)

    def one_step(self, M: np.ndarray) -> np.ndarray:
        """``y^(k+1)`` after :meth:`push_input` of ``u(k)``, from the filtered data, ``(r,)``.

        ``T(q^-1)`` applied to ``y_f^(k+1) = [A | B | c / T(1)] [y_f(k..) | u_f(k..) | 1]``;
        it equals the raw one-step prediction for data that obey the model, with the noise
        of the last measurements filtered.
        """
        r, s, na, ma, ub = self.r, self.s, self.na, self.ma, self._ub
        z, dA = self.z, r * na
        yf = M[:, :dA] @ z[:dA] + M[:, dA : dA + s * ma] @ z[ub : ub + s * ma]
        if self.bias:
            yf = yf + M[:, -1] / self.gain
        return yf + self.t @ z[: self.nt * r].reshape(self.nt, r)

    def free_response(self) -> np.ndarray:
        """``y^(k+Np)`` with ``u* = 0`` from the current filtered state, shape ``(r,)``."""
        return self.K @ self.z

"""Recursive prediction coefficients E, G and H of eqs. (19)-(25) and (27).

For a model with orders ``n, m`` the ``j``-step prediction, eq. (19), is::

    y^(k+j) = sum_{i=1..n} E_i^(j) y(k-i+1) + sum_{i=2..m} G_i^(j) u(k-i+1)
              + sum_{i=1..j} G_1^(i) u^(k+j-i)  [+ d^(j)]

with (the erratum of DESIGN.md: the ``A_p`` inside the sums of (20)-(21) is ``A_h``)::

    E_i^(j) = sum_{h=1..j-1} A_h E_i^(j-h) + A_{i+j-1}        E_i^(1) = A_i
    G_i^(j) = sum_{h=1..j-1} A_h G_i^(j-h) + B_{i+j-1}        G_i^(1) = B_i

where ``A_i = 0`` for ``i > n`` and ``B_i = 0`` for ``i > m``. With the input held constant
over the horizon the law uses ``H = sum_{i=1..Np} G_1^(i)`` (eq. 27). A model with a
constant term ``c`` adds ``d^(j) = sum_{h=1..j-1} A_h d^(j-h) + c`` (the constant acts as
an input that is 1 at every future sample).

Two implementations are provided: :func:`prediction_coefficients`, a direct transcription
of the recursion that returns every ``E_i^(j)`` and ``G_i^(j)``, and
:class:`HorizonPredictor`, the allocation-free version the controller runs every sample,
which keeps only what the law needs (``E^(Np)``, ``G^(Np)`` and ``H``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._checks import positive_int
from .arx import ArxModel
from .errors import DimensionError

__all__ = ["HorizonPredictor", "PredictionCoefficients", "prediction_coefficients"]


@dataclass(frozen=True, eq=False)
class PredictionCoefficients:
    """All prediction coefficients for horizons ``1..Np``.

    Attributes
    ----------
    E : ndarray, shape (Np, n, r, r)
        ``E[j-1, i-1]`` is ``E_i^(j)``.
    G : ndarray, shape (Np, m, r, s)
        ``G[j-1, i-1]`` is ``G_i^(j)``.
    H : ndarray, shape (r, s)
        ``H^(Np) = sum_{i=1..Np} G_1^(i)``, eq. (27).
    d : ndarray, shape (Np, r)
        Contribution of the constant term to ``y^(k+j)`` (zeros without a bias).
    """

    E: np.ndarray
    G: np.ndarray
    H: np.ndarray
    d: np.ndarray

    @property
    def horizon(self) -> int:
        """The prediction horizon ``Np``."""
        return int(self.E.shape[0])

    def predict(
        self, j: int, y_hist: ArrayLike, u_past: ArrayLike, u_future: ArrayLike
    ) -> np.ndarray:
        """Evaluate eq. (19) for horizon ``j`` with the input held at ``u_future``.

        Parameters
        ----------
        j : int
            Horizon, ``1 <= j <= Np``.
        y_hist : array_like, shape (n, r)
            ``y(k), y(k-1), ..., y(k-n+1)``.
        u_past : array_like, shape (m, s)
            ``u(k-1), u(k-2), ..., u(k-m)``; row ``i-2`` multiplies ``G_i^(j)`` for
            ``i >= 2`` (the last row is not used).
        u_future : array_like, shape (s,)
            ``u^(k) = u^(k+1) = ... = u^(k+j-1)``.

        Returns
        -------
        ndarray, shape (r,)
        """
        if not 1 <= j <= self.horizon:
            raise DimensionError(f"j must be in 1..{self.horizon}, got {j}")
        yh = np.asarray(y_hist, dtype=float)
        up = np.asarray(u_past, dtype=float)
        uf = np.asarray(u_future, dtype=float)
        y = np.einsum("irc,ic->r", self.E[j - 1], yh)
        if self.G.shape[1] > 1:
            y = y + np.einsum("irc,ic->r", self.G[j - 1, 1:], up[:-1])
        y = y + self.G[:j, 0].sum(axis=0) @ uf
        return y + self.d[j - 1]


def prediction_coefficients(model: ArxModel, horizon: int) -> PredictionCoefficients:
    """Compute ``E_i^(j)``, ``G_i^(j)``, ``H`` for ``j = 1..horizon`` by eqs. (20)-(25).

    Parameters
    ----------
    model : ArxModel
        The (estimated) model ``A_i, B_i`` (and ``c``).
    horizon : int
        ``Np >= 1``.

    Returns
    -------
    PredictionCoefficients
    """
    Np = positive_int(horizon, "horizon")
    n, m, r, s = model.n, model.m, model.r, model.s
    A, B = model.A, model.B

    def a(i: int) -> np.ndarray:  # A_i with A_i = 0 for i > n
        return A[i - 1] if i <= n else np.zeros((r, r))

    def b(i: int) -> np.ndarray:  # B_i with B_i = 0 for i > m
        return B[i - 1] if i <= m else np.zeros((r, s))

    E = np.zeros((Np, n, r, r))
    G = np.zeros((Np, m, r, s))
    d = np.zeros((Np, r))
    c = model.c if model.c is not None else np.zeros(r)
    for j in range(1, Np + 1):
        for i in range(1, n + 1):
            E[j - 1, i - 1] = a(i + j - 1) + sum(
                (a(h) @ E[j - h - 1, i - 1] for h in range(1, j)), np.zeros((r, r))
            )
        for i in range(1, m + 1):
            G[j - 1, i - 1] = b(i + j - 1) + sum(
                (a(h) @ G[j - h - 1, i - 1] for h in range(1, j)), np.zeros((r, s))
            )
        d[j - 1] = c + sum((a(h) @ d[j - h - 1] for h in range(1, j)), np.zeros(r))
    H = G[:, 0].sum(axis=0)
    return PredictionCoefficients(E=E, G=G, H=H, d=d)


class HorizonPredictor:
    """In-place computation of ``E^(Np)``, ``G^(Np)`` and ``H`` for a changing model.

    The recursion of eqs. (20)-(21) is run on the stacked block row
    ``K^(j) = [E_1^(j) ... E_n^(j) | G_1^(j) ... G_m^(j) | d^(j)]`` (shape ``(r, d)``,
    the layout of ``Theta^T``). With the regressor ``x(k) = [y(k) .. y(k-n+1) | u(k) ..
    u(k-m+1) | 1]`` and its companion matrix ``Phi`` (first ``r`` rows the model ``M``,
    then the shift of the past outputs and inputs, a zero row block for the future input,
    and 1 for the constant), the recursion (20)-(21) is exactly ``K^(1) = M``,
    ``K^(j) = K^(j-1) Phi``: the sum over ``h`` of (20) is the first row block of ``Phi``
    and the ``A_{i+j-1}``, ``B_{i+j-1}`` terms are its shift rows. The blocks
    ``K^(Np), ..., K^(1)`` and ``Phi`` share one buffer so that ``M`` is both ``K^(1)``
    and the top of ``Phi``: an update is ``Np - 1`` products ``(r, d) @ (d, d)`` and one
    for ``H``, with no copies and no allocation.

    Parameters
    ----------
    r, s, n, m : int
        Model sizes and orders.
    horizon : int
        ``Np >= 1``.
    bias : bool
        Whether the parameter matrix has a last constant-term column.

    Attributes
    ----------
    M : ndarray, shape (r, d)
        The model ``Theta^T``; write the model here (it may also be used as storage by
        the estimator) and call :meth:`update`.
    K : ndarray, shape (r, d)
        ``K^(Np)`` after :meth:`update`.
    H : ndarray, shape (r, s)
        ``H^(Np)`` after :meth:`update`.
    """

    def __init__(self, r: int, s: int, n: int, m: int, horizon: int, *, bias: bool = False) -> None:
        self.r, self.s = positive_int(r, "r"), positive_int(s, "s")
        self.n, self.m = positive_int(n, "n"), positive_int(m, "m")
        self.horizon = Np = positive_int(horizon, "horizon")
        self.bias = bool(bias)
        self.dA = dA = r * n
        self.dB = dB = s * m
        self.d = d = dA + dB + int(self.bias)
        top = (Np - 1) * r
        self._buf = np.zeros((top + d, d))
        Phi = self._buf[top:]
        Phi[r:dA, : dA - r] = np.eye(dA - r)  # y(k-i+1) -> y(k-i)
        Phi[dA + s : dA + dB, dA : dA + dB - s] = np.eye(dB - s)  # u(k-i+1) -> u(k-i)
        if self.bias:
            Phi[d - 1, d - 1] = 1.0
        self.Phi = Phi
        self.M = Phi[:r]
        self._blocks = [self._buf[(Np - j) * r : (Np - j + 1) * r] for j in range(1, Np + 1)]
        self._G1 = self._buf[: Np * r, dA : dA + s]  # G_1^(Np) .. G_1^(1), stacked
        self._sum = np.tile(np.eye(r), (1, Np))  # [I .. I] @ G1 stack = H
        self.H = np.zeros((r, s))
        self.K = self._blocks[Np - 1]

    def update(self, M: np.ndarray | None = None) -> None:
        """Recompute ``K^(Np)`` and ``H``, after copying ``M`` (shape ``(r, d)``) if given."""
        if M is not None:
            self.M[:] = M
        blocks, Phi = self._blocks, self.Phi
        for j in range(1, self.horizon):
            np.matmul(blocks[j - 1], Phi, out=blocks[j])
        np.matmul(self._sum, self._G1, out=self.H)

    def free_response(self, x0: np.ndarray) -> np.ndarray:
        """Return ``y^(k+Np)`` with ``u^ = 0`` from ``x0``, shape ``(r,)``.

        ``x0 = [y(k); ...; y(k-n+1); 0; u(k-1); ...; u(k-m+1) (; 1)]`` (the ``u(k)`` slot
        zero): the law's right-hand side is ``y_d - free_response(x0)``.
        """
        return self.K @ x0

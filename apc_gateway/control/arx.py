"""The MIMO-ARX model of the paper, eqs. (1)-(3), and its parameter matrix Theta, eq. (37).

A model with ``r`` outputs, ``s`` inputs and orders ``n`` (outputs) and ``m`` (inputs) is::

    y(k) = sum_{i=1..n} A_i y(k-i) + sum_{i=1..m} B_i u(k-i) [+ c]

with ``A_i`` of shape ``(r, r)``, ``B_i`` of shape ``(r, s)`` and an optional constant
term ``c`` of shape ``(r,)`` (the bias regressor used for offset-free tracking, see
:mod:`apc_gateway.control.controller`). Histories are always passed newest first:
``y_past[0] = y(k-1)``, ``u_past[0] = u(k-1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._checks import as_matrix_stack
from .errors import DimensionError

__all__ = ["ArxModel", "incremental_to_absolute"]


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ArxModel:
    """An immutable MIMO-ARX model.

    Parameters
    ----------
    A : array_like, shape (n, r, r)
        ``A[i-1]`` is the paper's ``A_i``.
    B : array_like, shape (m, r, s)
        ``B[i-1]`` is the paper's ``B_i``.
    c : array_like, shape (r,), optional
        Constant term (bias). ``None`` means the model has no constant term.
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray | None = None

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=float)
        if A.ndim != 3 or A.shape[1] != A.shape[2]:
            raise DimensionError(f"A must have shape (n, r, r), got {A.shape}")
        r = A.shape[1]
        B = np.asarray(self.B, dtype=float)
        if B.ndim != 3 or B.shape[1] != r:
            raise DimensionError(f"B must have shape (m, {r}, s), got {B.shape}")
        A = as_matrix_stack(A, r, r, "A")
        B = as_matrix_stack(B, r, B.shape[2], "B")
        if B.shape[2] < 1 or r < 1:
            raise DimensionError(f"a model needs r >= 1 and s >= 1, got r={r}, s={B.shape[2]}")
        object.__setattr__(self, "A", _frozen(A))
        object.__setattr__(self, "B", _frozen(B))
        if self.c is not None:
            c = np.asarray(self.c, dtype=float)
            if c.shape != (r,):
                raise DimensionError(f"c must have shape ({r},), got {c.shape}")
            if not np.isfinite(c).all():
                raise DimensionError("c must contain only finite numbers")
            object.__setattr__(self, "c", _frozen(c))

    # ------------------------------------------------------------------ sizes
    @property
    def r(self) -> int:
        """Number of outputs."""
        return int(self.A.shape[1])

    @property
    def s(self) -> int:
        """Number of inputs."""
        return int(self.B.shape[2])

    @property
    def n(self) -> int:
        """Order of the autoregressive part."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Order of the exogenous part."""
        return int(self.B.shape[0])

    @property
    def has_bias(self) -> bool:
        """Whether the model has a constant term ``c``."""
        return self.c is not None

    @property
    def n_regressors(self) -> int:
        """Length of the regressor ``psi``: ``r n + s m`` (+1 with a bias)."""
        return self.r * self.n + self.s * self.m + int(self.has_bias)

    # -------------------------------------------------------- Theta, eq. (37)
    def parameter_matrix(self) -> np.ndarray:
        """Return ``M = Theta^T = [A_1 ... A_n | B_1 ... B_m | c]``, shape ``(r, d)``."""
        parts = [np.concatenate(list(self.A), axis=1), np.concatenate(list(self.B), axis=1)]
        if self.c is not None:
            parts.append(self.c.reshape(-1, 1))
        return np.concatenate(parts, axis=1)

    def to_theta(self) -> np.ndarray:
        """Return Theta of eq. (37), shape ``(r n + s m [+1], r)``: stacked ``A_i^T, B_i^T``."""
        return self.parameter_matrix().T.copy()

    @classmethod
    def from_theta(cls, theta: ArrayLike, r: int, s: int, n: int, m: int) -> ArxModel:
        """Build a model from Theta (eq. 37); a last extra row is the bias ``c^T``.

        Parameters
        ----------
        theta : array_like, shape (r n + s m, r) or (r n + s m + 1, r)
        r, s, n, m : int
            Sizes and orders.
        """
        th = np.asarray(theta, dtype=float)
        d = r * n + s * m
        if th.ndim != 2 or th.shape[1] != r or th.shape[0] not in (d, d + 1):
            raise DimensionError(
                f"theta must have shape ({d}, {r}) or ({d + 1}, {r}), got {th.shape}"
            )
        Mt = th.T
        A = Mt[:, : r * n].reshape(r, n, r).transpose(1, 0, 2)
        B = Mt[:, r * n : d].reshape(r, m, s).transpose(1, 0, 2)
        c = Mt[:, d] if th.shape[0] == d + 1 else None
        return cls(A, B, c)

    # ------------------------------------------------------------- evaluation
    def regressor(self, y_past: ArrayLike, u_past: ArrayLike) -> np.ndarray:
        """Return ``psi = [y(k-1); ...; y(k-n); u(k-1); ...; u(k-m) (; 1)]``.

        Parameters
        ----------
        y_past : array_like, shape (n, r)
            Past outputs, newest first.
        u_past : array_like, shape (m, s)
            Past inputs, newest first.
        """
        yp = np.asarray(y_past, dtype=float)
        up = np.asarray(u_past, dtype=float)
        if yp.shape != (self.n, self.r):
            raise DimensionError(f"y_past must have shape ({self.n}, {self.r}), got {yp.shape}")
        if up.shape != (self.m, self.s):
            raise DimensionError(f"u_past must have shape ({self.m}, {self.s}), got {up.shape}")
        parts = [yp.ravel(), up.ravel()]
        if self.c is not None:
            parts.append(np.ones(1))
        return np.concatenate(parts)

    def predict_one(self, y_past: ArrayLike, u_past: ArrayLike) -> np.ndarray:
        """One-step prediction, eq. (1): ``y(k)`` from the histories, shape ``(r,)``."""
        return self.parameter_matrix() @ self.regressor(y_past, u_past)

    def simulate(
        self, u: ArrayLike, y_init: ArrayLike | None = None, u_init: ArrayLike | None = None
    ) -> np.ndarray:
        """Simulate eq. (1) forward.

        Parameters
        ----------
        u : array_like, shape (N, s)
            Inputs ``u(k), u(k+1), ..., u(k+N-1)``.
        y_init : array_like, shape (n, r), optional
            ``y(k), y(k-1), ..., y(k-n+1)`` (newest first); zeros by default.
        u_init : array_like, shape (m, s), optional
            ``u(k-1), ..., u(k-m)`` (newest first); zeros by default. Only the first
            ``m - 1`` rows influence outputs after ``k``.

        Returns
        -------
        ndarray, shape (N, r)
            ``y(k+1), ..., y(k+N)``.
        """
        ua = np.asarray(u, dtype=float)
        if ua.ndim != 2 or ua.shape[1] != self.s:
            raise DimensionError(f"u must have shape (N, {self.s}), got {ua.shape}")
        yh = np.zeros((self.n, self.r)) if y_init is None else np.array(y_init, dtype=float)
        uh = np.zeros((self.m, self.s)) if u_init is None else np.array(u_init, dtype=float)
        if yh.shape != (self.n, self.r) or uh.shape != (self.m, self.s):
            raise DimensionError(
                f"y_init must be ({self.n}, {self.r}) and u_init ({self.m}, {self.s}), "
                f"got {yh.shape} and {uh.shape}"
            )
        out = np.empty((ua.shape[0], self.r))
        for t in range(ua.shape[0]):
            uh = np.vstack([ua[t], uh[:-1]])  # u(k+t), u(k+t-1), ...
            y = np.einsum("irc,ic->r", self.A, yh) + np.einsum("irc,ic->r", self.B, uh)
            if self.c is not None:
                y = y + self.c
            out[t] = y
            yh = np.vstack([y, yh[:-1]])
        return out

    def dc_gain(self) -> np.ndarray:
        """Steady-state gain ``(I - sum A_i)^-1 sum B_i``, shape ``(r, s)``."""
        return np.linalg.solve(np.eye(self.r) - self.A.sum(axis=0), self.B.sum(axis=0))

    def is_stable(self, margin: float = 0.0) -> bool:
        """Whether every pole of the autoregressive part lies inside ``|z| < 1 - margin``."""
        return bool(np.max(np.abs(self.poles()), initial=0.0) < 1.0 - margin)

    def poles(self) -> np.ndarray:
        """Eigenvalues of the block companion matrix of the ``A_i``, shape ``(r n,)``."""
        r, n = self.r, self.n
        comp = np.zeros((r * n, r * n))
        comp[:r, :] = np.concatenate(list(self.A), axis=1)
        comp[r:, :-r] = np.eye(r * (n - 1))
        return np.linalg.eigvals(comp)


def incremental_to_absolute(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expand an incremental (Delta) model into the equivalent absolute ARX model.

    The incremental model ``Dy(k) = sum A_i Dy(k-i) + sum B_i Du(k-i)`` with
    ``Dy(k) = y(k) - y(k-1)`` equals an absolute model of orders ``n + 1`` and ``m + 1``:
    ``A'_1 = I + A_1``, ``A'_i = A_i - A_{i-1}``, ``A'_{n+1} = -A_n`` and likewise
    ``B'_1 = B_1``, ``B'_i = B_i - B_{i-1}``, ``B'_{m+1} = -B_m``. The expanded model has a
    pole at ``z = 1`` per output: the integral action that removes steady-state error.

    Parameters
    ----------
    A : ndarray, shape (n, r, r)
    B : ndarray, shape (m, r, s)

    Returns
    -------
    A_abs : ndarray, shape (n + 1, r, r)
    B_abs : ndarray, shape (m + 1, r, s)
    """
    n, r, _ = A.shape
    A_abs = np.zeros((n + 1, r, r))
    A_abs[:n] += A
    A_abs[1:] -= A
    A_abs[0] += np.eye(r)
    B_abs = np.zeros((B.shape[0] + 1, *B.shape[1:]))
    B_abs[:-1] += B
    B_abs[1:] -= B
    return A_abs, B_abs

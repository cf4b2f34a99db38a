"""The driver block: the desired output trajectory of eqs. (29)-(33).

Each output follows a discrete reference model from its *measured* value towards its
setpoint, with the setpoint held constant over the horizon::

    y_d(k+1) = sum_{i=1..p} alpha_i y_d(k+1-i) + sum_{i=1..q} beta_i y_sp(k+1-i)

started at ``y_d(k+1-i) = y(k+1-i)``. Unrolled ``Np`` times this is eq. (29)::

    y_d(k+Np) = sum_i phi_i y(k+1-i) + sum_{i>=2} delta_i y_sp(k+1-i) + mu y_sp(k)

The coefficients ``phi, delta, mu`` depend only on ``alpha, beta, Np`` and are computed once.
For a first-order model with time constant ``tau``: ``y_d(k+Np) = a^Np y(k) +
(1 - a^Np) y_sp(k)`` with ``a = exp(-T / tau)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from ._checks import positive_int
from .errors import DimensionError, ParameterError

__all__ = ["DriverBlock", "ReferenceModel"]


@dataclass(frozen=True)
class ReferenceModel:
    """A discrete reference model ``(alpha, beta)`` of one output, unit static gain.

    Attributes
    ----------
    alpha : tuple of float
        Autoregressive coefficients ``alpha_1..alpha_p``.
    beta : tuple of float
        Setpoint coefficients ``beta_1..beta_q``; ``sum(beta) = 1 - sum(alpha)``.
    """

    alpha: tuple[float, ...]
    beta: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.alpha) < 1 or len(self.beta) < 1:
            raise ParameterError("a reference model needs at least one alpha and one beta")
        if not all(math.isfinite(v) for v in (*self.alpha, *self.beta)):
            raise ParameterError("reference model coefficients must be finite")
        gain_den = 1.0 - sum(self.alpha)
        if abs(gain_den) < 1e-12 or abs(sum(self.beta) / gain_den - 1.0) > 1e-6:
            raise ParameterError(
                "reference model must have unit static gain: sum(beta) = 1 - sum(alpha)"
            )
        roots = np.roots([1.0, *(-a for a in self.alpha)])
        if np.max(np.abs(roots), initial=0.0) >= 1.0:
            raise ParameterError(f"reference model must be stable, poles {roots.tolist()}")

    @classmethod
    def first_order(cls, tau: float, sample_time: float) -> ReferenceModel:
        """First order with time constant ``tau`` (s); ``tau = 0`` asks for the setpoint now.

        Parameters
        ----------
        tau : float
            Time constant in seconds, ``>= 0``.
        sample_time : float
            Controller period ``T`` in seconds, ``> 0``.
        """
        _check_time(sample_time, "sample_time")
        if not (math.isfinite(tau) and tau >= 0.0):
            raise ParameterError(f"tau must be >= 0 s, got {tau!r}")
        a = math.exp(-sample_time / tau) if tau > 0 else 0.0
        return cls(alpha=(a,), beta=(1.0 - a,))

    @classmethod
    def second_order(cls, tau: float, zeta: float, sample_time: float) -> ReferenceModel:
        """Second order ``1 / (tau^2 s^2 + 2 zeta tau s + 1)``, zero-order-hold discretised.

        Parameters
        ----------
        tau : float
            ``1 / omega_n`` in seconds, ``> 0``.
        zeta : float
            Damping ratio, ``> 0`` (``>= 1`` gives no overshoot).
        sample_time : float
            Controller period ``T`` in seconds.
        """
        _check_time(sample_time, "sample_time")
        _check_time(tau, "tau")
        if not (math.isfinite(zeta) and zeta > 0.0):
            raise ParameterError(f"zeta must be > 0, got {zeta!r}")
        wn = 1.0 / tau
        Ac = np.array([[0.0, 1.0], [-(wn**2), -2.0 * zeta * wn]])
        Bc = np.array([[0.0], [wn**2]])
        blk = np.zeros((3, 3))
        blk[:2, :2], blk[:2, 2:] = Ac * sample_time, Bc * sample_time
        ed = scipy.linalg.expm(blk)
        Ad, Bd = ed[:2, :2], ed[:2, 2]
        a1, a2 = -np.trace(Ad), np.linalg.det(Ad)  # z^2 + a1 z + a2
        # Numerator from C adj(zI - Ad) Bd with C = [1, 0].
        b1 = Bd[0]
        b2 = Ad[0, 1] * Bd[1] - Ad[1, 1] * Bd[0]
        beta = (float(b1), float(b2))
        alpha = (float(-a1), float(-a2))
        scale = (1.0 - sum(alpha)) / sum(beta)  # remove rounding from the static gain
        return cls(alpha=alpha, beta=(beta[0] * scale, beta[1] * scale))

    def horizon_coefficients(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(phi, delta)`` of eq. (29) for ``y_d(k + horizon)``.

        Returns
        -------
        phi : ndarray, shape (p,)
            Weights of ``y(k), y(k-1), ..., y(k-p+1)``.
        delta : ndarray, shape (q,)
            Weights of ``y_sp(k), y_sp(k-1), ..., y_sp(k-q+1)``; ``delta[0]`` is ``mu``.
        """
        Np = positive_int(horizon, "horizon")
        p, q = len(self.alpha), len(self.beta)
        basis = np.eye(p + q)  # y(k), ..., y(k-p+1), y_sp(k), ..., y_sp(k-q+1)
        # yd[t] for t = 1-p .. Np (relative to k), as weights over the basis.
        yd = {t: basis[-t] for t in range(1 - p, 1)}

        def setpoint(t: int) -> np.ndarray:  # constant over the horizon
            return basis[p + max(-t, 0)]

        for j in range(1, Np + 1):
            yd[j] = sum(a * yd[j - i] for i, a in enumerate(self.alpha, start=1)) + sum(
                b * setpoint(j - i) for i, b in enumerate(self.beta, start=1)
            )
        coeffs = yd[Np]
        return coeffs[:p].copy(), coeffs[p:].copy()


def _check_time(value: float, name: str) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ParameterError(f"{name} must be > 0 s, got {value!r}")


class DriverBlock:
    """Desired trajectory ``y_d(k+Np)`` for ``r`` outputs, eq. (33).

    Parameters
    ----------
    models : sequence of ReferenceModel
        One per output (or a single one for every output).
    horizon : int
        ``Np >= 1``.
    outputs : int
        ``r``; needed when a single model is given for all outputs.
    """

    def __init__(
        self,
        models: ReferenceModel | Sequence[ReferenceModel],
        horizon: int,
        outputs: int | None = None,
    ) -> None:
        if isinstance(models, ReferenceModel):
            if outputs is None:
                raise ParameterError("outputs must be given with a single reference model")
            models = [models] * positive_int(outputs, "outputs")
        models = list(models)
        if not models or (outputs is not None and len(models) != outputs):
            raise DimensionError(f"need one reference model per output, got {len(models)}")
        self.models = tuple(models)
        self.horizon = positive_int(horizon, "horizon")
        self.r = len(models)
        self.p = max(len(mdl.alpha) for mdl in models)
        self.q = max(len(mdl.beta) for mdl in models)
        self.phi = np.zeros((self.r, self.p))
        self.delta = np.zeros((self.r, self.q))
        for i, mdl in enumerate(models):
            phi, delta = mdl.horizon_coefficients(self.horizon)
            self.phi[i, : len(phi)] = phi
            self.delta[i, : len(delta)] = delta
        self.phi0 = self.phi[:, 0].copy()  # weights of y(k), shape (r,)
        self.mu = self.delta[:, 0].copy()  # weights of y_sp(k), shape (r,)

    @classmethod
    def first_order(
        cls, tau: float | ArrayLike, sample_time: float, horizon: int, outputs: int
    ) -> DriverBlock:
        """First-order driver per output with time constant(s) ``tau`` (s)."""
        taus = np.broadcast_to(np.asarray(tau, dtype=float), (outputs,))
        return cls(
            [ReferenceModel.first_order(float(t), sample_time) for t in taus], horizon, outputs
        )

    def desired(self, y_hist: np.ndarray, sp_hist: np.ndarray) -> np.ndarray:
        """Return ``y_d(k+Np)``, shape ``(r,)``.

        Parameters
        ----------
        y_hist : ndarray, shape (p, r)
            ``y(k), y(k-1), ...`` newest first.
        sp_hist : ndarray, shape (q, r)
            ``y_sp(k), y_sp(k-1), ...`` newest first.
        """
        if self.p == 1 and self.q == 1:
            return self.phi0 * y_hist[0] + self.mu * sp_hist[0]
        return np.einsum("ij,ji->i", self.phi, y_hist) + np.einsum("ij,ji->i", self.delta, sp_hist)

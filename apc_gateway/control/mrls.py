"""Adaptation mechanism: supervised multivariable recursive least squares (MRLS).

Eqs. (34)-(38) of the paper under the covariance-reset supervision of section 3.

With the paper's weighting ``a = 1`` one update at sample ``k`` is::

    e_k     = y_k - Theta_{k-1}^T psi_k                            (34)
    L_k     = P_{k-1} psi_k / (gamma + psi_k^T P_{k-1} psi_k)        (35)-(36)
    Theta_k = Theta_{k-1} + L_k e_k^T                               (37)
    P_k     = (I - L_k psi_k^T) P_{k-1} / gamma                     (38, as in DESIGN.md)

``Theta`` has shape ``(d, r)`` with ``d = r n + s m`` (+1 with a bias regressor); one
covariance ``P`` (``d x d``) serves every output because all outputs share the regressor.

Supervision, evaluated every sample in this order:

1. **Covariance reset**: when ``|e_i| > reset_threshold_i`` for any output, ``P`` is reset
   to ``P0`` (fast re-adaptation after a plant change); a hold-off of ``reset_holdoff``
   samples keeps one long transient from resetting every sample. The sample that
   triggers the reset is not fitted (it may be an outlier); adaptation restarts with the
   next one.
2. **Freeze** and **dead zone**: no supervision and no update while adaptation is frozen
   (or the caller passes ``adapt=False``); no update when every ``|e_i| <= dead_zone_i``
   (noise must not drive the estimate), and only the excess ``|e_i| - dead_zone_i`` is
   fitted otherwise: the dead-zone function of robust adaptive control (Egardt 1979,
   *Stability of Adaptive Controllers*, Springer LNCIS 20; Peterson and Narendra 1982,
   *Bounded error adaptive control*, IEEE TAC 27(6), 1161-1168). The controller adds the
   information gate of :mod:`~apc_gateway.control.gating` (``fit=False``: supervised but
   not fitted), with a dead zone relative to the noise it estimates online.
3. **Trace bound**: with ``gamma < 1`` and poor excitation ``P`` grows as ``gamma^-k``
   (covariance wind-up); ``P`` is scaled down whenever ``trace(P) > trace_max``.
4. **Numerical guard**: ``psi^T P psi < 0`` (``P`` lost definiteness through rounding,
   which the covariance form of RLS can do on badly scaled data), a non-finite
   denominator, or (a Cholesky test every 64 updates) a ``P`` that is not positive
   definite resets ``P``.

Every reset and every engagement of the trace bound is counted and recorded as an
:class:`AdaptationEvent` with its cause.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas, lapack

from ._checks import broadcast_vector, positive_int
from ._state import MAX_SIGNAL, check_tree, counter, entry, finite_array, flag, mapping
from .errors import DimensionError, ParameterError, StateError

__all__ = ["AdaptationEvent", "AdaptationSettings", "Mrls"]

_CHECK_EVERY = 64
_dsymv, _dger, _dsyr, _dgemv = blas.dsymv, blas.dger, blas.dsyr, blas.dgemv
_ddot, _idamax = blas.ddot, blas.idamax
_dpotrf = lapack.dpotrf


@dataclass(frozen=True)
class AdaptationSettings:
    """Settings of the adaptation mechanism.

    Attributes
    ----------
    forgetting : float
        Forgetting factor ``gamma`` in ``(0, 1]``; the paper suggests 0.98-0.995, and 1 for
        the quadruple tank.
    p0 : float
        Initial (and reset) diagonal of ``P``, ``> 0``.
    reset_threshold : float or None
        Prediction-error limit (output units) above which ``P`` is reset; ``None`` for no
        resets. A scalar or one value per output (see :meth:`Mrls.__init__`).
    reset_holdoff : int
        Samples after a reset during which no further error-triggered reset happens.
    trace_max : float or None
        Bound on ``trace(P)``; ``None`` selects ``10 * d * p0``.
    dead_zone : float
        No update while every ``|e_i|`` is at most this (output units); 0 disables. Only
        the part of an error beyond the zone is fitted (the dead-zone function).
    dead_zone_sigma : float
        The noise-relative dead zone (applied by :class:`~apc_gateway.control.MimoApc`,
        :mod:`~apc_gateway.control.gating`): a sample is fitted only when the prediction
        error averaged over ``error_window`` samples exceeds this many standard
        deviations of the average that the estimated measurement noise alone causes. 0
        disables.
    error_window : int
        Samples of that average (8: noise averages out, a wrong model's correlated errors
        do not).
    reset_sigma : float
        The reset threshold is at least this many standard deviations of the one-step
        prediction error's noise (so noise alone does not reset the covariance); 0
        disables.
    excitation_sigma : float
        Information gate (applied by :class:`~apc_gateway.control.MimoApc`): a sample is
        fitted only when the outputs moved over the regressor's window by more than
        noise, ``mean_j ((y_j(k) - y_j(k-n)) / sigma_j)^2 >= 2 excitation_sigma^2``.
        Quiet operation at a constant setpoint then fits nothing, however long it lasts;
        0 disables.
    """

    forgetting: float = 1.0
    p0: float = 1000.0
    reset_threshold: float | tuple[float, ...] | None = None
    reset_holdoff: int = 20
    trace_max: float | None = None
    dead_zone: float | tuple[float, ...] = 0.0
    frozen: bool = False
    reset_skip: int | None = None
    dead_zone_sigma: float = 3.0
    error_window: int = 8
    reset_sigma: float = 6.0
    excitation_sigma: float = 3.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            raise ParameterError(f"forgetting must be in (0, 1], got {self.forgetting!r}")
        if not (math.isfinite(self.p0) and self.p0 > 0.0):
            raise ParameterError(f"p0 must be > 0, got {self.p0!r}")
        if self.trace_max is not None and not (self.trace_max > 0.0):
            raise ParameterError(f"trace_max must be > 0, got {self.trace_max!r}")
        positive_int(self.reset_holdoff, "reset_holdoff", minimum=0)
        if self.reset_skip is not None:
            positive_int(self.reset_skip, "reset_skip", minimum=0)
        positive_int(self.error_window, "error_window")
        for name in ("dead_zone_sigma", "reset_sigma", "excitation_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise ParameterError(f"{name} must be >= 0, got {v!r}")


@dataclass(frozen=True)
class AdaptationEvent:
    """Something the supervision did.

    Attributes
    ----------
    sample : int
        Index of the update at which it happened.
    kind : str
        ``"covariance_reset"``, ``"trace_bound"`` (the bound engaged) or
        ``"trace_bound_released"``.
    cause : str
        ``"prediction_error"``, ``"request"``, ``"numerical"`` or ``"trace_max"``.
    value : float
        The quantity that triggered it (``max |e_i| / threshold_i``, ``trace(P)``, ...).
    """

    sample: int
    kind: str
    cause: str
    value: float


def _positive_definite(Q: np.ndarray) -> bool:
    """Cholesky test of the upper triangle of ``Q`` (finite and positive definite)."""
    if not np.isfinite(np.triu(Q)).all():
        return False
    _, info = _dpotrf(Q, lower=0, clean=0, overwrite_a=0)
    return info == 0


class Mrls:
    """Multivariable RLS estimator of ``Theta`` with covariance-reset supervision.

    The covariance is stored as ``P = sigma * Q`` with ``Q`` symmetric (upper triangle
    only, updated by the BLAS symmetric rank-1 routine) and a scalar ``sigma`` that
    absorbs the forgetting factor and the trace bound, so ``P`` stays exactly symmetric
    and one update costs a handful of BLAS level-2 calls.

    Parameters
    ----------
    theta0 : array_like, shape (d, r)
        Initial parameters (from a prior model, or zeros).
    settings : AdaptationSettings
    storage : ndarray, shape (d, r), optional
        A Fortran-contiguous array to hold Theta (updated in place), e.g. a transposed
        view of the predictor's model rows, so that the estimate needs no copy.
    """

    def __init__(
        self,
        theta0: ArrayLike,
        settings: AdaptationSettings,
        *,
        storage: np.ndarray | None = None,
    ) -> None:
        theta = np.array(theta0, dtype=float, order="F")
        if theta.ndim != 2 or min(theta.shape) < 1:
            raise DimensionError(f"theta0 must have shape (d, r), got {theta.shape}")
        if not np.isfinite(theta).all():
            raise ParameterError("theta0 must contain only finite numbers")
        if storage is not None:
            if storage.shape != theta.shape or not storage.flags.f_contiguous:
                raise DimensionError(f"storage must be Fortran-contiguous with shape {theta.shape}")
            storage[:] = theta
            theta = storage
        self.settings = settings
        self.theta = theta
        self.d, self.r = theta.shape
        self.gamma = float(settings.forgetting)
        self._inv_gamma = 1.0 / self.gamma
        self.p0 = float(settings.p0)
        self.trace_max = (
            float(settings.trace_max) if settings.trace_max is not None else 10.0 * self.d * self.p0
        )
        if settings.reset_threshold is None:
            self._inv_threshold = None
        else:
            thr = broadcast_vector(settings.reset_threshold, self.r, "reset_threshold")
            if (thr <= 0).any():
                raise ParameterError(f"reset_threshold must be > 0, got {thr.tolist()}")
            self._inv_threshold = 1.0 / thr
        self._dead_zone = broadcast_vector(settings.dead_zone, self.r, "dead_zone")
        self._use_dead_zone = bool((self._dead_zone > 0).any())
        self.frozen = bool(settings.frozen)
        self._Q = np.asfortranarray(np.eye(self.d))
        self._sigma = self.p0
        self._trace_q = float(self.d)
        self.samples = 0
        self.updates = 0
        """Samples the estimator learnt from: fitted, or confirming the model (eq. 38)."""
        self.fits = 0
        """Samples fitted (Theta changed, eq. 37)."""
        self.examined = 0
        """Samples the estimator was allowed to learn from (not frozen, ``adapt=True``,
        not after a reset): the gate then decides; counted since creation or restore."""
        self.resets = 0
        self.trace_bound_count = 0
        self.trace_bounded = False
        self.last_error = np.zeros(self.r)
        self.updated = False
        self._last_reset = -(10**9)
        self._skip = int(settings.reset_skip or 0)
        self._no_fit_until = -(10**9)
        self.events: deque[AdaptationEvent] = deque(maxlen=256)

    # ------------------------------------------------------------ covariance
    @property
    def P(self) -> np.ndarray:
        """The covariance matrix ``P``, shape ``(d, d)`` (a symmetric copy)."""
        Q = np.triu(self._Q)
        return self._sigma * (Q + np.triu(Q, 1).T)

    @property
    def trace(self) -> float:
        """``trace(P)``."""
        return self._sigma * self._trace_q

    def reset_covariance(self, cause: str = "request", value: float = 0.0) -> None:
        """Reset ``P`` to ``p0 I`` and record an event."""
        self._Q = np.asfortranarray(np.eye(self.d))
        self._sigma = self.p0
        self._trace_q = float(self.d)
        self.resets += 1
        self._last_reset = self.samples
        self.events.append(AdaptationEvent(self.samples, "covariance_reset", cause, value))

    def drain_events(self) -> list[AdaptationEvent]:
        """Return the events recorded since the last call, oldest first, and forget them."""
        out = list(self.events)
        self.events.clear()
        return out

    # ----------------------------------------------------------------- update
    def update(
        self,
        psi: np.ndarray,
        y: np.ndarray,
        *,
        adapt: bool = True,
        fit: bool = True,
        confirm: bool = False,
        dead_zone: np.ndarray | None = None,
        reset_threshold: np.ndarray | None = None,
    ) -> np.ndarray:
        """Run one supervised MRLS step.

        Parameters
        ----------
        psi : ndarray, shape (d,)
            Regressor ``psi_k``.
        y : ndarray, shape (r,)
            Measured target ``y_k``.
        adapt : bool
            ``False`` only computes the prediction error: no supervision, no update (as
            when frozen).
        fit : bool
            ``False`` runs the supervision (the covariance reset) but fits nothing: the
            sample carries no information (the controller's gate).
        confirm : bool
            The sample is informative (the controller's excitation test): when it is not
            fitted (``fit=False``, or every error inside the dead zone) the model explains
            it to within noise, so only the covariance is updated (eq. 38 without 37: the
            estimate keeps its value, the confidence in it grows). Without this a model
            that stays right keeps the covariance of its prior, and the first few samples
            that are fitted (a plant change) move it as if nothing had been seen before
            (measured on the non-minimum-phase paper tank with 2 mV noise: three fitted
            samples after the valve change lost the levels).
        dead_zone : ndarray, shape (r,), optional
            Dead zone of this sample (output units), e.g. relative to the estimated
            noise; the settings' ``dead_zone`` by default.
        reset_threshold : ndarray, shape (r,), optional
            Reset threshold of this sample (only used when the settings have one); the
            settings' ``reset_threshold`` by default.

        Returns
        -------
        ndarray, shape (r,)
            The a-priori prediction error ``e_k`` (eq. 34); also kept in ``last_error``.
        """
        if psi.shape != (self.d,) or y.shape != (self.r,):
            raise DimensionError(
                f"psi must have shape ({self.d},) and y ({self.r},), got {psi.shape} and {y.shape}"
            )
        self.samples += 1
        e = _dgemv(-1.0, self.theta, psi, beta=1.0, y=y, trans=1)  # y - Theta^T psi (new)
        self.last_error = e
        self.updated = False
        if self.frozen or not adapt or self.samples <= self._no_fit_until:
            return e
        self.examined += 1
        inv_thr = self._inv_threshold
        if inv_thr is not None and self.samples - self._last_reset > self.settings.reset_holdoff:
            w = e * inv_thr if reset_threshold is None else e / reset_threshold
            ratio = abs(float(w[_idamax(w)]))
            if ratio > 1.0:
                # The sample that reveals the change (or an outlier) is not fitted, nor
                # the next reset_skip ones whose regressor still holds it: the reset
                # covariance adapts from consistent samples.
                self.reset_covariance("prediction_error", ratio)
                self._no_fit_until = self.samples + self._skip
                return e
        if not fit and not confirm:
            return e
        dz = self._dead_zone if dead_zone is None else dead_zone
        e_fit = e if fit else np.zeros_like(e)
        if fit and (dead_zone is not None or self._use_dead_zone):
            # the dead-zone function of robust adaptive control: only the part of the
            # error beyond the zone is fitted, nothing when every output is inside it
            excess = np.abs(e) - dz
            if (excess <= 0.0).all():
                if not confirm:
                    return e
                fit = False  # inside the zone: the sample confirms the model
            e_fit = np.copysign(np.maximum(excess, 0.0), e)
        Q, sigma = self._Q, self._sigma
        q = _dsymv(1.0, Q, psi)  # Q psi
        quad = _ddot(psi, q)
        denom = self.gamma + sigma * quad
        if not (math.isfinite(denom) and quad >= 0.0):  # psi^T P psi < 0: P lost definiteness
            self.reset_covariance("numerical", quad if math.isfinite(quad) else 0.0)
            return e
        alpha = sigma / denom  # L = alpha q
        if fit:
            _dger(alpha, q, e_fit, a=self.theta, overwrite_a=1)  # (37)
        _dsyr(-alpha, q, a=Q, overwrite_a=1)  # (38) without 1/gamma
        self._trace_q -= alpha * _ddot(q, q)
        sigma *= self._inv_gamma
        self.updates += 1
        self.fits += int(fit)
        self.updated = fit
        if self.updates % _CHECK_EVERY == 0:
            sigma = self._check(sigma)
        trace = sigma * self._trace_q
        if trace > self.trace_max:
            sigma *= self.trace_max / trace
            if not self.trace_bounded:
                self.trace_bounded = True
                self.trace_bound_count += 1
                self.events.append(
                    AdaptationEvent(self.samples, "trace_bound", "trace_max", self.trace_max)
                )
        elif self.trace_bounded and trace < 0.5 * self.trace_max:
            self.trace_bounded = False
            self.events.append(
                AdaptationEvent(self.samples, "trace_bound_released", "trace_max", trace)
            )
        self._sigma = sigma
        return e

    def _check(self, sigma: float) -> float:
        """Fold ``sigma`` into ``Q``, re-sync the trace, reset if ``P`` is not positive definite."""
        Q = self._Q
        Q *= sigma
        if not _positive_definite(Q):
            self.reset_covariance("numerical", 0.0)
            return self._sigma
        self._trace_q = float(np.trace(Q))
        return 1.0

    # ---------------------------------------------------------- persistence
    def state(self) -> dict[str, np.ndarray | int | float | bool]:
        """Return the estimator state (copies) for persistence."""
        return {
            "theta": np.array(self.theta, order="C", copy=True),
            "P": self.P,
            "samples": self.samples,
            "updates": self.updates,
            "fits": self.fits,
            "resets": self.resets,
            "trace_bound_count": self.trace_bound_count,
            "samples_since_reset": min(self.samples - self._last_reset, 10**9),
            "trace_bounded": self.trace_bounded,
            "skip_left": max(self._no_fit_until - self.samples, 0),
        }

    def restore(self, state: Mapping[str, object]) -> None:
        """Restore a state produced by :meth:`state`; nothing changes when it is refused.

        Raises
        ------
        StateError
            Wrong shapes or types, non-finite or oversized values, a covariance that is
            not symmetric positive definite or whose trace exceeds ``trace_max``, negative
            or absurd counters.
        """
        self._apply(self.validate_state(state))

    def validate_state(self, state: object, where: str = "estimator") -> dict[str, object]:
        """Check a stored estimator state; return the values :meth:`restore` applies.

        ``where`` names the state in messages.

        Raises
        ------
        StateError
            As :meth:`restore`.
        """
        st = mapping(state, where)
        check_tree(st, where)
        theta = finite_array(
            entry(st, "theta", where), self.theta.shape, f"{where}.theta", MAX_SIGNAL
        )
        P = finite_array(entry(st, "P", where), (self.d, self.d), f"{where}.P", self.trace_max)
        if not np.allclose(P, P.T, rtol=1e-9, atol=0.0) or not _positive_definite(P):
            raise StateError(f"{where}.P: not symmetric positive definite")
        trace = float(np.trace(P))
        if trace > self.trace_max * (1.0 + 1e-9):
            raise StateError(f"{where}.P: trace {trace:.6g} exceeds trace_max {self.trace_max:.6g}")
        out: dict[str, object] = {"theta": theta, "P": P}
        for key in ("samples", "updates", "resets", "trace_bound_count"):
            out[key] = counter(entry(st, key, where), f"{where}.{key}")
        out["fits"] = counter(st.get("fits", out["updates"]), f"{where}.fits")
        out["samples_since_reset"] = counter(
            st.get("samples_since_reset", 10**9), f"{where}.samples_since_reset"
        )
        out["trace_bounded"] = flag(st.get("trace_bounded", False), f"{where}.trace_bounded")
        out["skip_left"] = counter(st.get("skip_left", 0), f"{where}.skip_left", 10**6)
        return out

    def _apply(self, v: dict[str, object]) -> None:
        P = v["P"]
        self.theta[:] = v["theta"]
        self._Q = P
        self._sigma = 1.0
        self._trace_q = float(np.trace(P))  # type: ignore[call-overload]
        for key in ("samples", "updates", "resets", "trace_bound_count", "fits"):
            setattr(self, key, v[key])
        self._last_reset = self.samples - v["samples_since_reset"]  # type: ignore[operator]
        self.trace_bounded = bool(v["trace_bounded"])
        skip_left = int(v["skip_left"])  # type: ignore[call-overload]
        self._no_fit_until = self.samples + skip_left if skip_left > 0 else -(10**9)

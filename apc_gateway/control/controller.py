"""The MIMO adaptive predictive controller (Algorithm 1 of the paper).

One call of :meth:`MimoApc.step` at sample ``k``:

1. *Adaptation mechanism* (section 3): update Theta from ``y(k)`` and the regressor of
   past values (the inputs recorded are those actually applied).
2. *Predictive model*: recompute ``E^(Np)``, ``G^(Np)``, ``H`` from the updated model
   (eqs. 19-27, :class:`~apc_gateway.control.prediction.HorizonPredictor`).
3. *Driver block*: ``y_d(k+Np)`` from the measured output towards the setpoint (29)-(33).
4. *Control law* (28), then actuator rate and range limits; the limited value is the one
   the model will learn from.

Offset-free tracking
--------------------
The ARX model of eq. (1) in absolute values has no constant term, so on a plant with an
operating-point offset (an affine plant, or a constant load disturbance) the law settles
with a steady-state error. Two documented remedies are offered by ``offset``:

``"bias"``
    A constant regressor 1 is appended to ``psi`` and MRLS estimates a constant term
    ``c`` (initialised so that the prior model is at rest at ``(y0, u0)``). At steady
    state the adapted model predicts ``y(k)`` exactly, so the law's fixed point is
    ``y = y_sp``. Needs adaptation (it is the estimator that removes the offset).
``"delta"``
    The model is identified in increments, ``Dy(k) = sum A_i Dy(k-i) + sum B_i Du(k-i)``,
    and predicted with the equivalent absolute model of orders ``n+1, m+1``
    (:func:`~apc_gateway.control.arx.incremental_to_absolute`), which has an integrator
    per output. At rest the law is at its fixed point only when ``y = y_sp``, with or
    without adaptation; constant offsets never enter the estimator.
``"none"``
    The paper's model as printed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas

from ._checks import as_finite_vector, positive_int
from ._state import (
    MAX_SIGNAL,
    check_predictions,
    check_tree,
    counter,
    entry,
    finite_array,
    mapping,
)
from .arx import ArxModel
from .driver import DriverBlock
from .errors import DimensionError, ParameterError, StateError
from .law import LawFactor, factorize_law
from .limits import ActuatorLimits
from .mrls import AdaptationEvent, AdaptationSettings, Mrls
from .prediction import HorizonPredictor

__all__ = ["ControllerDiagnostics", "MimoApc", "OffsetMode"]

_ddot, _dgemv = blas.ddot, blas.dgemv


def _expansion_matrix(r: int, s: int, n: int, m: int) -> np.ndarray:
    """Matrix ``T`` with ``[A'_1..A'_{n+1} | B'_1..B'_{m+1}] = Theta_delta^T T + [I 0..]``.

    ``A'_1 = I + A_1``, ``A'_i = A_i - A_{i-1}``, ``A'_{n+1} = -A_n`` (likewise for B);
    shape ``(r n + s m, r (n+1) + s (m+1))``. Its transpose-free product with the absolute
    regressor, ``T @ x``, is the increments regressor ``[Dy(k-1)..Dy(k-n) | Du..]``.
    """
    T = np.zeros((r * n + s * m, r * (n + 1) + s * (m + 1)))
    eye_r, eye_s = np.eye(r), np.eye(s)
    for i in range(n):
        T[i * r : (i + 1) * r, i * r : (i + 1) * r] = eye_r
        T[i * r : (i + 1) * r, (i + 1) * r : (i + 2) * r] = -eye_r
    rA, cA = r * n, r * (n + 1)
    for i in range(m):
        T[rA + i * s : rA + (i + 1) * s, cA + i * s : cA + (i + 1) * s] = eye_s
        T[rA + i * s : rA + (i + 1) * s, cA + (i + 1) * s : cA + (i + 2) * s] = -eye_s
    return T


def _vector(value: ArrayLike, size: int, name: str) -> np.ndarray:
    """Fast path of :func:`as_finite_vector` for float arrays of the right shape."""
    if type(value) is np.ndarray and value.shape == (size,) and value.dtype == np.float64:
        arr = value.copy()
        if math.isfinite(_ddot(arr, arr)):
            return arr
    return as_finite_vector(value, size, name)


OffsetMode = Literal["none", "bias", "delta"]


@dataclass(frozen=True)
class ControllerDiagnostics:
    """A snapshot of what the controller did at its last sample.

    Attributes
    ----------
    sample : int
        Samples processed (``step`` and ``track``).
    prediction_error : tuple of float
        A-priori one-step prediction error ``e_k`` per output (output units).
    trace_p : float
        ``trace(P)`` of the estimator.
    resets : int
        Covariance resets so far.
    trace_bound_count : int
        Times the trace bound engaged.
    adapted : bool
        Whether the estimator updated Theta at the last sample.
    h_rcond : float
        Reciprocal condition number of ``H`` at the last ``step`` (1 is best).
    law_status : str
        ``"ok"``, ``"ill_conditioned"`` or ``"singular"`` (see
        :class:`~apc_gateway.control.law.LawStatus`).
    limited : tuple of bool
        Inputs changed by the actuator limits at the last ``step``.
    desired : tuple of float
        ``y_d(k+Np)`` of the last ``step``.
    u_law : tuple of float
        The law's output before limiting.
    """

    sample: int
    prediction_error: tuple[float, ...]
    trace_p: float
    resets: int
    trace_bound_count: int
    adapted: bool
    h_rcond: float
    law_status: str
    limited: tuple[bool, ...]
    desired: tuple[float, ...]
    u_law: tuple[float, ...]

    def as_dict(self) -> dict[str, object]:
        """Return a JSON-friendly dict."""
        return asdict(self)


class MimoApc:
    """MIMO adaptive predictive controller.

    Parameters
    ----------
    model : ArxModel
        Prior model (absolute ARX, or the increments model when ``offset="delta"``); its
        constant term, if any, is used only with ``offset="bias"`` (without one, the
        bias starts where the prior model is at rest at ``(y0, u0)``).
    horizon : int
        Prediction horizon ``Np >= 1``.
    sample_time : float
        Controller period ``T`` in seconds.
    driver : DriverBlock
        Desired-trajectory generator; its horizon must equal ``horizon``.
    limits : ActuatorLimits, optional
        Input range and rate limits; unlimited by default.
    adaptation : AdaptationSettings, optional
        ``None`` keeps the model fixed (the paper's drone case; prediction errors are
        still computed).
    offset : {"none", "bias", "delta"}
        Offset-free remedy, see the module documentation.
    y0 : array_like, shape (r,), optional
        Output at the operating point; fills the output history. Zeros by default.
    u0 : array_like, shape (s,), optional
        Input at the operating point; fills the input history. Zeros by default.
    rcond_min : float
        Reciprocal condition number of ``H`` below which the law is damped.
    """

    def __init__(
        self,
        model: ArxModel,
        *,
        horizon: int,
        sample_time: float,
        driver: DriverBlock,
        limits: ActuatorLimits | None = None,
        adaptation: AdaptationSettings | None = None,
        offset: OffsetMode = "none",
        y0: ArrayLike | None = None,
        u0: ArrayLike | None = None,
        rcond_min: float = 1e-6,
    ) -> None:
        if offset not in ("none", "bias", "delta"):
            raise ParameterError(f"offset must be 'none', 'bias' or 'delta', got {offset!r}")
        if not (isinstance(sample_time, int | float) and sample_time > 0):
            raise ParameterError(f"sample_time must be > 0 s, got {sample_time!r}")
        self.horizon = positive_int(horizon, "horizon")
        if driver.horizon != self.horizon or driver.r != model.r:
            raise DimensionError(
                f"driver block is for horizon {driver.horizon} and {driver.r} outputs, the "
                f"controller for horizon {self.horizon} and {model.r} outputs"
            )
        if not (0.0 < rcond_min < 1.0):
            raise ParameterError(f"rcond_min must be in (0, 1), got {rcond_min!r}")
        self.r, self.s, self.n, self.m = model.r, model.s, model.n, model.m
        r, s, n, m = self.r, self.s, self.n, self.m
        self.sample_time = float(sample_time)
        self.offset: OffsetMode = offset
        self.driver = driver
        self.limits = limits if limits is not None else ActuatorLimits.unlimited(s)
        if np.shape(self.limits.u_min) != (s,):
            raise DimensionError(f"limits are for {np.shape(self.limits.u_min)} inputs, need {s}")
        self.rcond_min = float(rcond_min)
        y_init = np.zeros(r) if y0 is None else as_finite_vector(y0, r, "y0")
        u_init = np.zeros(s) if u0 is None else as_finite_vector(u0, s, "u0")

        # Orders of the absolute model used for prediction.
        self._na, self._ma = (n + 1, m + 1) if offset == "delta" else (n, m)
        bias = offset == "bias"
        self._bias = bias
        self._dA, self._dB = r * self._na, s * self._ma
        # Regressor of the absolute model: [y(k-1..k-na) | u(k-1..k-ma) | 1].
        self._x = np.concatenate(
            [np.tile(y_init, self._na), np.tile(u_init, self._ma), np.ones(int(bias))]
        )
        self._predictor = HorizonPredictor(r, s, self._na, self._ma, self.horizon, bias=bias)
        self._M = self._predictor.M  # Theta^T of the absolute model, (r, d)

        theta0 = model.to_theta()[: r * n + s * m]
        if bias:
            # The model's own constant term if it has one (e.g. fit_arx(bias=True)), else
            # the one that puts the prior model at rest at the operating point (y0, u0).
            c0 = (
                model.c
                if model.c is not None
                else y_init - model.A.sum(axis=0) @ y_init - model.B.sum(axis=0) @ u_init
            )
            theta0 = np.vstack([theta0, c0])
        if adaptation is not None and adaptation.reset_skip is None:
            # After an error-triggered reset the outlier y(s) stays in the regressor for n
            # samples; in delta form a one-sample spike is in Dy(s) and Dy(s+1), so in
            # the regressor up to s + n + 1.
            adaptation = replace(adaptation, reset_skip=n + (offset == "delta"))
        self._settings = adaptation
        # In absolute modes the estimator updates the predictor's model rows in place.
        storage = None if offset == "delta" else self._M.T
        self._mrls = Mrls(theta0, adaptation or AdaptationSettings(frozen=True), storage=storage)
        self._adaptive = adaptation is not None
        # Delta mode: the increments regressor [Dy(k-1..k-n) | Du(k-1..k-m)] is a fixed
        # linear map of the absolute one, and the absolute model a fixed map of Theta.
        if offset == "delta":
            self._eye_r = np.eye(r)
            self._expand = _expansion_matrix(r, s, n, m)

        self._driver_y = np.tile(y_init, (driver.p, 1))
        self._driver_sp = np.tile(y_init, (driver.q, 1))
        self._u = u_init.copy()
        self._sample = 0
        self._law: LawFactor | None = None
        self._sp = y_init.copy()
        self._bumpless_total = 0
        self._bumpless_left = 0
        self._bumpless_offset: np.ndarray | None = None
        # First-order driver folded into the free response (see step).
        self._first_order = driver.p == 1 and driver.q == 1
        self._mu = driver.mu
        self._Kd = np.zeros_like(self._predictor.K)
        self._Kd_diag = np.zeros_like(self._predictor.K)
        self._Kd_diag[:, :r] = np.diag(driver.phi0)
        self._KdT = self._Kd.T
        self._u_law = u_init.copy()
        self._refresh_model()

    # ------------------------------------------------------------ properties
    @property
    def u(self) -> np.ndarray:
        """Input applied at the last sample, shape ``(s,)`` (a copy)."""
        return self._u.copy()

    @property
    def adaptive(self) -> bool:
        """Whether an adaptation mechanism is configured."""
        return self._adaptive

    @property
    def frozen(self) -> bool:
        """Whether adaptation is currently frozen."""
        return self._mrls.frozen

    @frozen.setter
    def frozen(self, value: bool) -> None:
        if not self._adaptive and not value:
            raise ParameterError("this controller has a fixed model: adaptation cannot start")
        self._mrls.frozen = bool(value)

    @property
    def estimator(self) -> Mrls:
        """The MRLS estimator (Theta, P, counters)."""
        return self._mrls

    @property
    def model(self) -> ArxModel:
        """The current estimate as an :class:`ArxModel` (increments model in delta mode)."""
        return ArxModel.from_theta(self._mrls.theta, self.r, self.s, self.n, self.m)

    @property
    def prediction_model(self) -> ArxModel:
        """The absolute model the law predicts with (orders ``n+1, m+1`` in delta mode)."""
        if self.offset != "delta":
            return self.model
        return ArxModel.from_theta(self._M.T, self.r, self.s, self._na, self._ma)

    @property
    def diagnostics(self) -> ControllerDiagnostics:
        """Snapshot of the last sample (allocated on access, not in the hot path)."""
        est = self._mrls
        law = self._law or factorize_law(self._predictor.H, self.rcond_min)
        return ControllerDiagnostics(
            sample=self._sample,
            prediction_error=tuple(float(v) for v in est.last_error),
            trace_p=float(est.trace),
            resets=est.resets,
            trace_bound_count=est.trace_bound_count,
            adapted=est.updated,
            h_rcond=float(law.rcond),
            law_status=law.status.name.lower(),
            limited=tuple(bool(a != b) for a, b in zip(self._u, self._u_law, strict=True))
            if not self._bumpless_total
            else tuple(False for _ in range(self.s)),
            desired=tuple(float(v) for v in self.desired()),
            u_law=tuple(float(v) for v in self._u_law),
        )

    def desired(self) -> np.ndarray:
        """``y_d(k+Np)`` of the last sample, shape ``(r,)`` (the setpoint in manual)."""
        return self.driver.desired(self._driver_y, self._sp_history())

    def predict_output(self) -> np.ndarray:
        """A-priori prediction of the next output ``y(k+1)`` from the histories, ``(r,)``.

        Valid after :meth:`step` or :meth:`track` at sample ``k`` (the input ``u(k)`` is
        in the regressor); it is the prediction the estimator compares ``y(k+1)`` with.
        Changes nothing.
        """
        return self._M @ self._x

    def _sp_history(self) -> np.ndarray:
        if self._first_order:
            return self._sp.reshape(1, -1)
        return self._driver_sp

    def drain_events(self) -> list[AdaptationEvent]:
        """Return the adaptation events since the last call (oldest first)."""
        return self._mrls.drain_events()

    def request_covariance_reset(self) -> None:
        """Reset the covariance now (operator request); recorded as an event."""
        self._mrls.reset_covariance("request")

    # --------------------------------------------------------------- samples
    def step(self, y: ArrayLike, ysp: ArrayLike, *, adapt: bool = True) -> np.ndarray:
        """Run one sample in automatic mode and return the input to apply.

        Parameters
        ----------
        y : array_like, shape (r,)
            Measured outputs ``y(k)``.
        ysp : array_like, shape (r,)
            Setpoints ``y_sp(k)``.
        adapt : bool
            ``False`` skips the estimator update at this sample (e.g. while the histories
            refill after a gap in the data); the prediction error is still computed.

        Returns
        -------
        ndarray, shape (s,)
            ``u(k)`` after actuator limits; always finite. It is recorded as applied.

        Raises
        ------
        MeasurementError
            If ``y`` or ``ysp`` has a NaN or infinite element; nothing is changed.
        DimensionError
            If a shape is wrong; nothing is changed.
        """
        yk = _vector(y, self.r, "y")
        spk = _vector(ysp, self.r, "ysp")
        self._observe(yk, adapt)
        pred = self._predictor
        if self._first_order:
            # rhs = phi y(k) + mu ysp - K x = mu ysp - (K - [diag(phi) 0]) x, one BLAS call
            rhs = _dgemv(-1.0, self._KdT, self._x, beta=1.0, y=self._mu * spk, trans=1)
        else:
            dsp = self._driver_sp
            if dsp.shape[0] > 1:
                dsp[1:] = dsp[:-1]
            dsp[0] = spk
            rhs = self.driver.desired(self._driver_y, dsp) - pred.K @ self._x
        u_prev = self._u
        factor = self._law
        if factor is None:  # the model changed: factorise H again
            factor = self._law = factorize_law(pred.H, self.rcond_min)
        u_law = factor.solve(pred.H, rhs, u_prev)
        if not math.isfinite(_ddot(u_law, u_law)):  # cannot happen for finite data; guard
            u_law = u_prev.copy()
        self._u_law = u_law
        if self._bumpless_total:
            u_law = self._bumpless(u_law, u_prev)
        u = self.limits.apply(u_law, u_prev, self.sample_time)
        self._sp = spk
        self._x[self._dA : self._dA + self.s] = u
        self._u = u
        return u.copy()

    def begin_bumpless_transfer(self, samples: int) -> None:
        """Make the switch to automatic bumpless.

        At the next :meth:`step` the law's output is offset so that the input equals the
        last applied one (no step at the switch); the offset then fades out linearly over
        ``samples`` samples. Call it when the loop enters AUTO from MANUAL or HOLD.
        """
        self._bumpless_total = positive_int(samples, "samples")
        self._bumpless_left = self._bumpless_total
        self._bumpless_offset = None

    def _bumpless(self, u_law: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        if self._bumpless_offset is None:
            self._bumpless_offset = u_prev - u_law
        weight = self._bumpless_left / self._bumpless_total
        self._bumpless_left -= 1
        out = u_law + weight * self._bumpless_offset
        if self._bumpless_left <= 0:
            self._bumpless_total = 0
        return out

    def track(self, y: ArrayLike, u_applied: ArrayLike, *, adapt: bool = True) -> None:
        """Run one sample in manual/hold mode: learn from the input the plant really got.

        Parameters
        ----------
        y : array_like, shape (r,)
            Measured outputs ``y(k)``.
        u_applied : array_like, shape (s,)
            The input applied at this sample (operator's value, safe output, ...).
        adapt : bool
            As for :meth:`step`.

        Raises
        ------
        MeasurementError, DimensionError
            As :meth:`step`; nothing is changed.
        """
        yk = _vector(y, self.r, "y")
        uk = _vector(u_applied, self.s, "u_applied")
        self._bumpless_total = 0  # a transfer only starts with the first automatic sample
        self._observe(yk, adapt)
        dsp = self._driver_sp
        if dsp.shape[0] > 1:
            dsp[1:] = dsp[:-1]
        dsp[0] = yk  # the setpoint history tracks the output while not in AUTO
        self._u_law = uk
        self._sp = yk
        self._x[self._dA : self._dA + self.s] = uk
        self._u = uk

    # ------------------------------------------------------------- internals
    def _observe(self, yk: np.ndarray, adapt: bool) -> None:
        """Adapt on ``y(k)``, then shift the histories to sample ``k``.

        Afterwards ``x = [y(k) .. y(k-na+1) | 0, u(k-1) .. u(k-ma+1) | 1]``: the ``u(k)``
        slot is zero until the input is known, so ``K^(Np) x`` is the free response.
        """
        x, r, dA = self._x, self.r, self._dA
        est = self._mrls
        if self.offset == "delta":
            # psi_delta = T_expand x by construction of the expansion matrix
            est.update(self._expand @ x, yk - x[:r], adapt=adapt)
        else:
            est.update(x, yk, adapt=adapt)
        if est.updated:
            self._refresh_model()
        self._sample += 1
        if dA > r:
            x[r:dA] = x[: dA - r]
        x[:r] = yk
        s, dB = self.s, self._dB
        if dB > s:
            x[dA + s : dA + dB] = x[dA : dA + dB - s]
        x[dA : dA + s] = 0.0
        dy = self._driver_y
        if dy.shape[0] > 1:
            dy[1:] = dy[:-1]
        dy[0] = yk

    def _refresh_model(self) -> None:
        """Rebuild the absolute prediction model and its coefficients from Theta."""
        self._law = None
        if self.offset == "delta":  # M = Theta^T T_expand + [I 0 ...]: made absolute
            np.matmul(self._mrls.theta.T, self._expand, out=self._M)
            self._M[:, : self.r] += self._eye_r
        self._predictor.update()  # in absolute modes Theta^T is the predictor's model rows
        if self._first_order:
            np.subtract(self._predictor.K, self._Kd_diag, out=self._Kd)

    # ----------------------------------------------------------- persistence
    def state(self) -> Mapping[str, object]:
        """Return everything needed to warm-start an identical controller."""
        return {
            "structure": self.structure(),
            "estimator": self._mrls.state(),
            "x": self._x.copy(),
            "driver_y": self._driver_y.copy(),
            "driver_sp": self._driver_sp.copy(),
            "u": self._u.copy(),
            "sample": self._sample,
            "bumpless": {
                "total": self._bumpless_total,
                "left": self._bumpless_left,
                "offset": None if self._bumpless_offset is None else self._bumpless_offset.copy(),
            },
        }

    def structure(self) -> dict[str, object]:
        """The model structure a stored state must match to be restored."""
        return {
            "r": self.r,
            "s": self.s,
            "n": self.n,
            "m": self.m,
            "horizon": self.horizon,
            "offset": self.offset,
            "driver_p": self.driver.p,
            "driver_q": self.driver.q,
        }

    def reset_history(self, y0: ArrayLike, u0: ArrayLike) -> None:
        """Refill every history with a constant operating point (after a restart or gap).

        Parameters
        ----------
        y0 : array_like, shape (r,)
        u0 : array_like, shape (s,)
        """
        yk = as_finite_vector(y0, self.r, "y0")
        uk = as_finite_vector(u0, self.s, "u0")
        self._x[: self._dA] = np.tile(yk, self._na)
        self._x[self._dA : self._dA + self._dB] = np.tile(uk, self._ma)
        self._driver_y[:] = yk
        self._driver_sp[:] = yk
        self._sp = yk
        self._u = uk
        self._u_law = uk
        self._bumpless_total = 0

    def restore(self, state: Mapping[str, object]) -> None:
        """Restore a state from :meth:`state`; nothing changes when it is refused.

        Every value is checked first: the structure, the shapes, finite and bounded
        numbers (:data:`~apc_gateway.control._state.MAX_SIGNAL`), whole non-negative
        counters, the estimator's covariance (symmetric positive definite, trace within
        ``trace_max``) and that the restored model predicts finite values over the horizon.
        Fields this version does not know are checked generically and ignored.

        Raises
        ------
        StateError
            The one error for any state that cannot be restored (it says what and where).
        """
        st = mapping(state, "state")
        check_tree(st)
        stored = entry(st, "structure", "state")
        if not isinstance(stored, Mapping) or dict(stored) != self.structure():
            raise StateError(
                f"stored controller structure {str(stored)[:200]} differs from {self.structure()}"
            )
        arrays = {
            key: finite_array(
                entry(st, key, "state"), getattr(self, "_" + key).shape, f"state.{key}", MAX_SIGNAL
            )
            for key in ("x", "driver_y", "driver_sp", "u")
        }
        estimator = self._mrls.validate_state(entry(st, "estimator", "state"), "state.estimator")
        check_predictions(
            HorizonPredictor(self.r, self.s, self._na, self._ma, self.horizon, bias=self._bias),
            estimator["theta"],  # type: ignore[arg-type]
            self._expand if self.offset == "delta" else None,
        )
        sample = counter(entry(st, "sample", "state"), "state.sample")
        bump = mapping(st.get("bumpless") or {}, "state.bumpless")
        total = counter(bump.get("total", 0), "state.bumpless.total", 10**6)
        left = counter(bump.get("left", 0), "state.bumpless.left", total)
        offset = bump.get("offset")
        if offset is not None:
            offset = finite_array(offset, (self.s,), "state.bumpless.offset", MAX_SIGNAL)
        self._mrls._apply(estimator)
        for key, arr in arrays.items():
            setattr(self, "_" + key, np.ascontiguousarray(arr))
        self._sample = sample
        self._bumpless_total, self._bumpless_left = total, left
        self._bumpless_offset = offset
        self._refresh_model()

"""The MIMO adaptive predictive controller (Algorithm 1 of the paper) and its field additions.

One call of :meth:`MimoApc.step` at sample ``k``:

1. *Adaptation mechanism* (section 3): the noise estimate is updated with ``y(k)``, then
   Theta from ``y(k)`` and the regressor of past values (the inputs recorded are those
   actually applied), with a dead zone relative to the noise
   (:mod:`~apc_gateway.control.mrls`, :mod:`~apc_gateway.control.noise`).
2. *Predictive model*: ``E^(Np)``, ``G^(Np)``, ``H`` of the updated model (eqs. 19-27),
   the free response from raw or observer-filtered data
   (:mod:`~apc_gateway.control.observer`).
3. *Driver block*: ``y_d(k+Np)`` from the measured output towards the (clamped) setpoint,
   eqs. (29)-(33), slowed where the inputs would leave their limits (the paper's future
   work, :mod:`~apc_gateway.control.constrained`).
4. *Control law* (28), solved again with the saturated inputs fixed when the limits bind,
   then actuator rate and range limits; the limited value is the one the model learns from.

The offset-free remedies (``offset``), the noise filter and the limits handling are
described in ``docs/control.md``; the defaults are the settings the tests of
``tests/control`` and ``tests/offline`` hold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas

from ._checks import as_finite_vector, broadcast_vector, positive_int
from ._law_limits import RESOLVE_RCOND, LawLimitsMixin
from ._persistence import ControllerStateMixin, expansion_matrix
from .arx import ArxModel
from .constrained import (
    bounded_law,
    range_box,
)
from .diagnostics import ControllerDiagnostics
from .driver import DriverBlock
from .errors import DimensionError, ParameterError
from .gating import AdaptationGate
from .law import LawFactor, LawStatus
from .limits import ActuatorLimits
from .mrls import AdaptationEvent, AdaptationSettings, Mrls
from .noise import NoiseEstimator
from .observer import FilteredPredictor, observer_polynomial
from .prediction import HorizonPredictor
from .setpoints import OperatingLimits, SetpointClamp

__all__ = ["ControllerDiagnostics", "MimoApc", "OffsetMode"]

_ddot, _dgemv = blas.ddot, blas.dgemv

OffsetMode = Literal["none", "bias", "delta"]


class MimoApc(ControllerStateMixin, LawLimitsMixin):
    """MIMO adaptive predictive controller.

    Parameters
    ----------
    model : ArxModel
        Prior model: the increments model for ``offset="delta"`` (the default), else the
        absolute ARX model; its constant term, if any, is used only with ``offset="bias"``.
    horizon : int
        Prediction horizon ``Np >= 1``.
    sample_time : float
        Controller period ``T`` in seconds.
    driver : DriverBlock
        Desired-trajectory generator; its horizon must equal ``horizon``.
    limits : ActuatorLimits, optional
        Input range and rate limits; unlimited by default.
    adaptation : AdaptationSettings, optional
        ``None`` keeps the model fixed (the paper's drone case).
    offset : {"delta", "bias", "none"}
        Offset-free remedy: ``"delta"`` (increments model, integral action with or
        without adaptation; default), ``"bias"`` (an estimated constant term), ``"none"``
        (the paper's model as printed, which settles off the setpoint on an affine plant).
    y0, u0 : array_like, optional
        Operating point, shapes ``(r,)`` and ``(s,)``; fill the histories (zeros).
    rcond_min : float
        Reciprocal condition number of ``H`` below which the law is damped.
    noise_filter_s : float, optional
        Time constant (s) of the observer polynomial ``T = (1 - a q^-1)^order``,
        ``a = exp(-T / noise_filter_s)``: the knob trading the speed of the reaction to
        disturbances and model error for actuator quietness; 0 is the paper's law. It
        does not change the nominal setpoint response (:mod:`.observer`). Default: two
        sample periods (``docs/control.md``: on the paper's tank the pumps' noise
        gain falls from 56 to 4 V/V for 1.8 % more step ISE).
    noise_filter_order : int
        ``order`` of the observer polynomial; 3 by default (a sharper roll-off above
        the corner than 1 or 2 for the same slowing of the disturbance response).
    priority : array_like, shape (r,), optional
        Positive weight of each output's residual when the inputs cannot meet every
        output (saturation); ones by default.
    operating_limits : OperatingLimits, optional
        Operator low/high limits of the outputs; setpoints are clamped into them.
    constraint_aware : bool or sequence of bool
        Per output (or all): slow that output's desired trajectory so that the input
        stays inside the limits shrunk by ``constraint_margin``.
    constraint_margin : float
        Fraction of each input's range (each end) and rate step the constraint-aware
        driver keeps free, in ``[0, 0.25]``.
    saturation_aware : bool
        Re-solve the law with the saturated inputs fixed (else only clip).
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
        offset: OffsetMode = "delta",
        y0: ArrayLike | None = None,
        u0: ArrayLike | None = None,
        rcond_min: float = 1e-6,
        noise_filter_s: float | None = None,
        noise_filter_order: int = 4,
        priority: ArrayLike | None = None,
        operating_limits: OperatingLimits | None = None,
        constraint_aware: bool | Sequence[bool] = False,
        constraint_margin: float = 0.02,
        saturation_aware: bool = True,
        move_suppression: float = 0.0,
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
        if not (0.0 <= constraint_margin <= 0.25):
            raise ParameterError(f"constraint_margin must be in [0, 0.25], got {constraint_margin}")
        self.r, self.s, self.n, self.m = model.r, model.s, model.n, model.m
        r, s, n, m = self.r, self.s, self.n, self.m
        self.sample_time = float(sample_time)
        self.offset: OffsetMode = offset
        self.driver = driver
        self.limits = limits if limits is not None else ActuatorLimits.unlimited(s)
        self.rcond_min = float(rcond_min)
        self.priority = broadcast_vector(1.0 if priority is None else priority, r, "priority")
        if not (np.isfinite(self.priority).all() and (self.priority > 0).all()):
            raise ParameterError(f"priority weights must be > 0, got {self.priority.tolist()}")
        self.operating_limits = operating_limits or OperatingLimits.unlimited(r)
        if np.shape(self.operating_limits.low) != (r,):
            raise DimensionError(f"operating limits are not for {r} outputs")
        self.constraint_aware = np.broadcast_to(np.asarray(constraint_aware, dtype=bool), (r,))
        self.constraint_margin = float(constraint_margin)
        self.saturation_aware = bool(saturation_aware)
        self.move_suppression = float(move_suppression)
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
        self.noise_filter_s = (
            1.5 * self.sample_time if noise_filter_s is None else float(noise_filter_s)
        )
        self.noise_filter_order = positive_int(noise_filter_order, "noise_filter_order")
        t = observer_polynomial(self.noise_filter_s, self.sample_time, self.noise_filter_order)
        self._observer: FilteredPredictor | None = None
        if t.size:
            self._observer = FilteredPredictor(r, s, self._na, self._ma, self.horizon, t, bias=bias)
            self._observer.reset(y_init, u_init)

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
            # samples; in delta form a one-sample spike is in Dy(s) and Dy(s+1).
            adaptation = replace(adaptation, reset_skip=n + (offset == "delta"))
        self._settings = adaptation
        storage = None if offset == "delta" else self._M.T
        self._mrls = Mrls(theta0, adaptation or AdaptationSettings(frozen=True), storage=storage)
        self._adaptive = adaptation is not None
        if offset == "delta":
            self._eye_r = np.eye(r)
            self._expand = expansion_matrix(r, s, n, m)
        self.noise = NoiseEstimator(r)
        self._gate = None if adaptation is None else AdaptationGate(r, adaptation, self.noise)

        self._driver_y = np.tile(y_init, (driver.p, 1))
        self._driver_sp = np.tile(y_init, (driver.q, 1))
        self._u = u_init.copy()
        self._sample = 0
        self._law: LawFactor | None = None
        self._F = np.zeros((s, r))
        self._h_rcond = 0.0
        self._sp = y_init.copy()
        self._clamp = SetpointClamp(y_init.copy(), np.zeros(r, dtype=bool), y_init.copy())
        self._bumpless_total = 0
        self._bumpless_left = 0
        self._bumpless_offset: np.ndarray | None = None
        self._first_order = driver.p == 1 and driver.q == 1
        self._u_law = u_init.copy()
        self._yd = y_init.copy()
        self._alpha = 1.0
        self._saturated = np.zeros(s, dtype=bool)
        self._gain: np.ndarray | None = None
        self._gain_valid = False
        self._model_version = 0
        self._refresh_model()

    # ------------------------------------------------------------ properties
    @property
    def limits(self) -> ActuatorLimits:
        """The actuator limits (assigning new ones refreshes what is derived from them)."""
        return self._limits

    @limits.setter
    def limits(self, value: ActuatorLimits) -> None:
        if np.shape(value.u_min) != (self.s,):
            raise DimensionError(f"limits are for {np.shape(value.u_min)} inputs, need {self.s}")
        self._limits = value
        self._range = range_box(value)
        lo = np.asarray(value.u_min, dtype=float)
        hi = np.asarray(value.u_max, dtype=float)
        width = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
        self._sat_lo, self._sat_hi = lo + 1e-9 * width, hi - 1e-9 * width
        steps = np.asarray(value.rate_max, dtype=float) * self.sample_time
        self._rate_step = np.where(np.isfinite(steps), steps * (1.0 - 1e-9), np.inf)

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
    def noise_std(self) -> np.ndarray:
        """Online estimate of each output's measurement noise, shape ``(r,)``, output units.

        The standard deviation of white sensor noise (:class:`~.noise.NoiseEstimator`);
        0 until 16 samples were seen. The estimator's dead zone is expressed in it.
        """
        return self.noise.std.copy()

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

    def desired(self) -> np.ndarray:
        """``y_d(k+Np)`` of the last sample, shape ``(r,)`` (the setpoint in manual)."""
        return self._yd.copy()

    def clamp_setpoints(self, ysp: ArrayLike) -> SetpointClamp:
        """Clamp ``ysp`` (shape ``(r,)``) into the operating limits; nothing else changes."""
        return self.operating_limits.clamp(ysp)

    def set_operating_limits(self, low: ArrayLike, high: ArrayLike) -> None:
        """Change the operating limits (an operator command); applies from the next step."""
        self.operating_limits = OperatingLimits(low, high, self.r)

    def predict_output(self) -> np.ndarray:
        """A-priori prediction of the next output ``y(k+1)`` from the histories, ``(r,)``.

        Valid after :meth:`step` or :meth:`track` at sample ``k`` (the input ``u(k)`` is
        in the regressor); the current model's one-step prediction. With a noise filter
        it is computed from the filtered histories (:meth:`~.observer.FilteredPredictor.
        one_step`: the same value for data that obey the model, without the noise of the
        last samples, which a prediction fed back on itself would otherwise integrate);
        without one it is the prediction the estimator compares ``y(k+1)`` with.
        Changes nothing.
        """
        if self._observer is not None:
            return self._observer.predict_next()
        return _dgemv(1.0, self._M, self._x)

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
            Setpoints ``y_sp(k)``; clamped into the operating limits (see
            :meth:`clamp_setpoints` and ``diagnostics.setpoint_clamped``).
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
        yk = as_finite_vector(y, self.r, "y")
        clamp = self.operating_limits.clamp_checked(as_finite_vector(ysp, self.r, "ysp"))
        spk = clamp.values
        self._observe(yk, adapt)
        self._clamp = clamp
        if not self._first_order:
            dsp = self._driver_sp
            if dsp.shape[0] > 1:
                dsp[1:] = dsp[:-1]
            dsp[0] = spk
        free = self._free_response()
        sp_hist = spk.reshape(1, -1) if self._first_order else self._driver_sp
        yd = self.driver.desired(self._driver_y, sp_hist)
        u_prev = self._u
        if self._law is None:  # the model changed: factorise H again
            self._law = self._factorize()
        H = self._predictor.H
        y_hold = free + H @ u_prev
        T = self.sample_time
        self._alpha = 1.0
        if self.constraint_aware.any() and self._law.status is not LawStatus.SINGULAR:
            yd = self._constraint_aware(yd, y_hold, yk, spk, u_prev)
        u_law = u_prev + self._F @ (yd - y_hold)
        if not math.isfinite(_ddot(u_law, u_law)):  # cannot happen for finite data; guard
            u_law = u_prev.copy()
        self._u_law = u_law
        self._yd = yd
        if self._bumpless_total:
            u_cmd = self._bumpless(u_law, u_prev)
        else:
            u_cmd = u_law
            if self.saturation_aware and self._h_rcond >= RESOLVE_RCOND:
                # range limits only: a rate limit binds for a sample or two on every
                # transient, and re-solving for it would let the low-priority outputs
                # give way each time (docs/control.md); it is clipped below
                lo, hi = self._range
                if (u_law < lo).any() or (u_law > hi).any():
                    delta = self._law_delta()
                    u_cmd = bounded_law(
                        H, yd - free, u_prev, lo, hi, self.priority, delta, start=u_law
                    ).u
        u = self.limits.apply(u_cmd, u_prev, T)
        # at a limit: on a range bound or moved by a full rate step (at_limits, inlined)
        self._saturated = (
            (u <= self._sat_lo) | (u >= self._sat_hi) | (np.abs(u - u_prev) >= self._rate_step)
        )
        self._sp = spk
        self._x[self._dA : self._dA + self.s] = u
        if self._observer is not None:
            self._observer.push_input(u)
        self._u = u
        return u.copy()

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
        yk = as_finite_vector(y, self.r, "y")
        uk = as_finite_vector(u_applied, self.s, "u_applied")
        self._bumpless_total = 0  # a transfer only starts with the first automatic sample
        self._observe(yk, adapt)
        dsp = self._driver_sp
        if dsp.shape[0] > 1:
            dsp[1:] = dsp[:-1]
        dsp[0] = yk  # the setpoint history tracks the output while not in AUTO
        self._u_law = uk
        self._sp = yk
        self._yd = yk.copy()
        self._alpha = 1.0
        self._saturated = np.zeros(self.s, dtype=bool)
        self._x[self._dA : self._dA + self.s] = uk
        if self._observer is not None:
            self._observer.push_input(uk)
        self._u = uk

    # ------------------------------------------------------------- internals
    def _observe(self, yk: np.ndarray, adapt: bool) -> None:
        """Estimate the noise and adapt on ``y(k)``, then shift the histories to sample ``k``.

        Afterwards ``x = [y(k) .. y(k-na+1) | 0, u(k-1) .. u(k-ma+1) | 1]``: the ``u(k)``
        slot is zero until the input is known, so ``K^(Np) x`` is the free response.
        """
        x, r, dA = self._x, self.r, self._dA
        est = self._mrls
        self.noise.update(yk)
        fit, confirm, thr = True, False, None
        if self._gate is not None:
            e = yk - _dgemv(1.0, self._M, x)  # the a-priori error the estimator computes
            decision = self._gate.decide(e, self._A_abs, yk - x[dA - r : dA], self._model_version)
            fit, thr = decision.fit, decision.reset_threshold
            confirm = decision.excited
        psi, target = (self._expand @ x, yk - x[:r]) if self.offset == "delta" else (x, yk)
        est.update(psi, target, adapt=adapt, fit=fit, confirm=confirm, reset_threshold=thr)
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
        if self._observer is not None:
            self._observer.push_output(yk)
        dy = self._driver_y
        if dy.shape[0] > 1:
            dy[1:] = dy[:-1]
        dy[0] = yk

    def _free_response(self) -> np.ndarray:
        if self._observer is not None:
            return self._observer.free_response()
        return _dgemv(1.0, self._predictor.K, self._x)

    def _refresh_model(self) -> None:
        """Rebuild the absolute prediction model and its coefficients from Theta."""
        self._law = None
        self._model_version += 1
        self._gain_valid = False
        if self.offset == "delta":  # M = Theta^T T_expand + [I 0 ...]: made absolute
            np.matmul(self._mrls.theta.T, self._expand, out=self._M)
            self._M[:, : self.r] += self._eye_r
        self._predictor.update()  # in absolute modes Theta^T is the predictor's model rows
        r = self.r
        self._A_abs = self._M[:, : self._dA].reshape(r, self._na, r).transpose(1, 0, 2)
        if self._observer is not None:
            self._observer.update(self._M)

    def _reset_filters(self, y0: np.ndarray, u0: np.ndarray) -> None:
        """Put the observer's filtered histories at rest at ``(y0, u0)``."""
        if self._observer is not None:
            self._observer.reset(y0, u0)
        self.noise.restart_differences()
        if self._gate is not None:
            self._gate.restart()

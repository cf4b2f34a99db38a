"""Decentralised discrete PID/PI/PD baseline: one independent loop per channel.

Channel ``i`` drives input ``u_i`` from output ``y_i`` (diagonal pairing). At sample ``k``,
with ``e = y_sp - y`` and sample time ``T``::

    P(k) = kp e(k)
    D(k) = c D(k-1) - kp td N / (td + N T) (y(k) - y(k-1)),   c = td / (td + N T)
    v(k) = I(k) + P(k) + D(k)
    u(k) = clip(clip(v(k), u(k-1) - rate T, u(k-1) + rate T), u_min, u_max)
    I(k+1) = I(k) + kp T / ti e(k) + (T / tt) (u(k) - v(k))      (back-calculation)

The output ``u`` is the value the actuator really gets, after the rate limit (if any) and
the range: the anti-windup is fed with it, so a rate-limited actuator does not wind the
integrator up (with the rate limit applied outside the controller, the paper tank's PI
overshoots 22.8 % instead of 0.2 %).

The derivative acts on the measurement only (no derivative kick on a setpoint step) and
is filtered by a first-order low pass of time constant ``td / N`` (backward Euler, stable
for every ``T``). The integral state ``I`` starts at ``u0`` (it is the bias of a PD loop,
``ti = inf``, which is then constant in automatic). Anti-windup:

``"back-calculation"`` (default)
    The saturation excess ``u - v`` is fed back into the integrator with the tracking time
    ``tt`` (default ``sqrt(ti td)``, or ``ti / 2`` without derivative action; Astrom and
    Hagglund's rule of thumb).
``"conditional"``
    The integrator is frozen at a sample where the output saturated and the error would
    drive it further into saturation.
``"none"``
    Plain integration (windup), only useful to demonstrate what anti-windup prevents.

Bumpless transfer: :meth:`DecentralizedPid.track` (MANUAL/HOLD) sets ``I`` so that the
controller, given the same measurement, would output the applied value; switching back to
:meth:`~DecentralizedPid.step` then starts from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from apc_gateway.control import DimensionError, MeasurementError, ParameterError

__all__ = ["AntiWindup", "DecentralizedPid", "PidGains"]

AntiWindup = Literal["back-calculation", "conditional", "none"]


@dataclass(frozen=True)
class PidGains:
    """Gains of one loop in the parallel (ideal, ISA) form ``kp (1 + 1/(ti s) + td s)``.

    Attributes
    ----------
    kp : float
        Proportional gain, input units per output unit; its sign is the loop's action.
    ti : float
        Integral time in s, ``> 0``; ``inf`` for no integral action (PD/P).
    td : float
        Derivative time in s, ``>= 0``; 0 for no derivative action (PI/P).
    n : float
        Derivative filter ratio ``N > 0`` (filter time constant ``td / N``).
    tt : float or None
        Back-calculation tracking time in s, ``> 0``; ``None`` selects the default.
    """

    kp: float
    ti: float = math.inf
    td: float = 0.0
    n: float = 10.0
    tt: float | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.kp):
            raise ParameterError(f"kp must be finite, got {self.kp!r}")
        if not (self.ti > 0):
            raise ParameterError(f"ti must be > 0 s (inf for none), got {self.ti!r}")
        if not (math.isfinite(self.td) and self.td >= 0):
            raise ParameterError(f"td must be >= 0 s, got {self.td!r}")
        if not (math.isfinite(self.n) and self.n > 0):
            raise ParameterError(f"n must be > 0, got {self.n!r}")
        if self.tt is not None and not (math.isfinite(self.tt) and self.tt > 0):
            raise ParameterError(f"tt must be > 0 s, got {self.tt!r}")

    @property
    def tracking_time(self) -> float:
        """Back-calculation tracking time ``tt`` in s (``inf`` without integral action)."""
        if self.tt is not None:
            return self.tt
        if math.isinf(self.ti):
            return math.inf
        return math.sqrt(self.ti * self.td) if self.td > 0 else self.ti / 2.0


def _vec(value: ArrayLike, size: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise DimensionError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise MeasurementError(f"{name} must be finite, got {arr.tolist()}")
    return arr.copy()


class DecentralizedPid:
    """``s`` independent discrete PID loops with the controller API of ``MimoApc``.

    Parameters
    ----------
    gains : sequence of PidGains
        One per channel; channel ``i`` pairs ``y_i`` with ``u_i``.
    sample_time : float
        ``T`` in s.
    u_min, u_max : array_like, shape (s,) or scalar
        Output limits (engineering units of the inputs).
    rate_max : array_like, shape (s,) or scalar
        Largest output change per second (``inf`` for none); applied inside the
        controller, before the anti-windup sees the output.
    u0 : array_like, shape (s,) or scalar
        Initial integrator / bias (the input at the operating point). Zeros by default.
    y0 : array_like, shape (s,), optional
        Measurement before the first sample (for the first derivative); the first ``y``
        given to :meth:`step` by default.
    antiwindup : {"back-calculation", "conditional", "none"}
        See the module documentation.

    Attributes
    ----------
    r, s : int
        Number of outputs and inputs (equal).
    """

    def __init__(
        self,
        gains: Sequence[PidGains],
        sample_time: float,
        u_min: ArrayLike = -np.inf,
        u_max: ArrayLike = np.inf,
        u0: ArrayLike = 0.0,
        *,
        y0: ArrayLike | None = None,
        antiwindup: AntiWindup = "back-calculation",
        rate_max: ArrayLike = np.inf,
    ) -> None:
        gains = tuple(gains)
        if not gains or not all(isinstance(g, PidGains) for g in gains):
            raise ParameterError("gains must be a non-empty sequence of PidGains")
        if not (isinstance(sample_time, int | float) and sample_time > 0):
            raise ParameterError(f"sample_time must be > 0 s, got {sample_time!r}")
        if antiwindup not in ("back-calculation", "conditional", "none"):
            raise ParameterError(f"unknown antiwindup {antiwindup!r}")
        s = len(gains)
        self.gains = gains
        self.r = self.s = s
        self.sample_time = T = float(sample_time)
        self.antiwindup: AntiWindup = antiwindup
        self.u_min = np.broadcast_to(np.asarray(u_min, dtype=float), (s,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=float), (s,)).copy()
        if (self.u_min > self.u_max).any():
            raise ParameterError("u_min must not exceed u_max")
        self.rate_max = np.broadcast_to(np.asarray(rate_max, dtype=float), (s,)).copy()
        if not (self.rate_max > 0).all():
            raise ParameterError("rate_max must be > 0 (inf for none)")
        self._kp = np.array([g.kp for g in gains])
        self._ki = np.array([g.kp * T / g.ti for g in gains])  # 0 for ti = inf
        self._c = np.array([g.td / (g.td + g.n * T) for g in gains])
        self._kd = np.array([g.kp * g.td * g.n / (g.td + g.n * T) for g in gains])
        self._kt = np.array([T / g.tracking_time for g in gains])
        self._has_i = self._ki != 0.0
        self._u0 = np.broadcast_to(np.asarray(u0, dtype=float), (s,)).copy()
        self._y0 = None if y0 is None else _vec(y0, s, "y0")
        self.reset()

    def reset(self) -> None:
        """Return to the initial state (integrator at ``u0``, derivative at rest)."""
        self._i = self._u0.copy()
        self._d = np.zeros(self.s)
        self._y_prev = None if self._y0 is None else self._y0.copy()
        self._u = np.clip(self._u0, self.u_min, self.u_max)
        self._v = self._u.copy()

    @property
    def u(self) -> np.ndarray:
        """Input output at the last sample, shape ``(s,)`` (a copy)."""
        return self._u.copy()

    @property
    def integral(self) -> np.ndarray:
        """Integrator (bias) state ``I``, shape ``(s,)`` (a copy)."""
        return self._i.copy()

    @property
    def diagnostics(self) -> dict[str, object]:
        """Integrator, derivative term, unlimited output and saturation flags."""
        return {
            "integral": self._i.tolist(),
            "derivative": self._d.tolist(),
            "u_unlimited": self._v.tolist(),
            "limited": (self._u != self._v).tolist(),
        }

    def _derivative(self, yk: np.ndarray) -> np.ndarray:
        dy = np.zeros(self.s) if self._y_prev is None else yk - self._y_prev
        return self._c * self._d - self._kd * dy

    def step(self, y: ArrayLike, ysp: ArrayLike) -> np.ndarray:
        """Run one sample in automatic and return the limited input ``u(k)``, shape ``(s,)``.

        Parameters
        ----------
        y : array_like, shape (s,)
            Measurements ``y(k)``.
        ysp : array_like, shape (s,)
            Setpoints.

        Raises
        ------
        MeasurementError, DimensionError
            Non-finite or wrongly shaped arguments; the state is unchanged.
        """
        yk = _vec(y, self.s, "y")
        e = _vec(ysp, self.s, "ysp") - yk
        d = self._derivative(yk)
        v = self._i + self._kp * e + d
        step = self.rate_max * self.sample_time
        u = np.minimum(np.maximum(v, self._u - step), self._u + step)
        u = np.minimum(np.maximum(u, self.u_min), self.u_max)
        if self.antiwindup == "back-calculation":
            self._i = self._i + self._ki * e + np.where(self._has_i, self._kt * (u - v), 0.0)
        elif self.antiwindup == "conditional":
            inc = self._ki * e
            # Freeze where the output saturated and the increment pushes further out.
            push = ((v > u) & (inc > 0)) | ((v < u) & (inc < 0))
            self._i = self._i + np.where(push, 0.0, inc)
        else:
            self._i = self._i + self._ki * e
        self._d, self._y_prev, self._u, self._v = d, yk, u, v
        return u.copy()

    def track(self, y: ArrayLike, u_applied: ArrayLike, ysp: ArrayLike | None = None) -> None:
        """Follow an externally applied input (MANUAL/HOLD) for bumpless transfer.

        The integrator is set so that :meth:`step` with the same ``y`` and ``ysp`` would
        return ``u_applied`` (setpoint tracking when ``ysp`` is omitted: ``e = 0``).

        Parameters
        ----------
        y : array_like, shape (s,)
            Measurements ``y(k)``.
        u_applied : array_like, shape (s,)
            Input the plant actually received.
        ysp : array_like, shape (s,), optional
            Setpoint that will be used on return to automatic; ``y`` by default.
        """
        yk = _vec(y, self.s, "y")
        uk = _vec(u_applied, self.s, "u_applied")
        e = np.zeros(self.s) if ysp is None else _vec(ysp, self.s, "ysp") - yk
        d = self._derivative(yk)
        # Next step's derivative will see dy = y(k+1) - y(k); the bias absorbs P + D now.
        self._i = uk - self._kp * e - d
        self._d, self._y_prev, self._u, self._v = d, yk, uk.copy(), uk.copy()

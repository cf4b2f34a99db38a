"""Persistence and history handling of :class:`~apc_gateway.control.MimoApc` (private).

Kept apart from the control law so that each module has one purpose: what is saved, what
a stored state must match, and how the histories are refilled after a gap.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from ._checks import as_finite_vector, positive_int
from ._state import MAX_SIGNAL, check_predictions, check_tree, counter, entry, finite_array, mapping
from .diagnostics import ControllerDiagnostics
from .errors import StateError
from .noise import NoiseEstimator
from .prediction import HorizonPredictor

if TYPE_CHECKING:  # pragma: no cover
    from .controller import MimoApc

__all__ = ["ControllerStateMixin", "expansion_matrix"]


def expansion_matrix(r: int, s: int, n: int, m: int) -> np.ndarray:
    """Matrix ``T`` with ``[A'_1..A'_{n+1} | B'_1..B'_{m+1}] = Theta_delta^T T + [I 0..]``.

    ``A'_1 = I + A_1``, ``A'_i = A_i - A_{i-1}``, ``A'_{n+1} = -A_n`` (likewise for B);
    shape ``(r n + s m, r (n+1) + s (m+1))``. Its product with the absolute regressor,
    ``T @ x``, is the increments regressor ``[Dy(k-1)..Dy(k-n) | Du..]``.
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


class ControllerStateMixin:
    """Persistence, history refill, bumpless transfer and the diagnostics snapshot."""

    @property
    def diagnostics(self) -> ControllerDiagnostics:
        """Snapshot of the last sample (allocated on access, not in the hot path)."""
        est = self._mrls
        law = self._law or self._factorize()
        bump = bool(self._bumpless_total)
        return ControllerDiagnostics(
            sample=self._sample,
            prediction_error=tuple(float(v) for v in est.last_error),
            trace_p=float(est.trace),
            resets=est.resets,
            trace_bound_count=est.trace_bound_count,
            adapted=est.updated,
            h_rcond=float(law.rcond),
            law_status=law.status.name.lower(),
            limited=tuple(
                False if bump else bool(a != b) for a, b in zip(self._u, self._u_law, strict=True)
            ),
            desired=tuple(float(v) for v in self._yd),
            u_law=tuple(float(v) for v in self._u_law),
            saturated=tuple(bool(v) for v in self._saturated),
            approach_scale=float(self._alpha),
            setpoint_clamped=tuple(bool(v) for v in self._clamp.clamped),
            noise_std=tuple(float(v) for v in self.noise.std),
            dead_zone=tuple(float(v) for v in self._gate.error_band) if self._gate else (),
        )

    def health(self) -> tuple[np.ndarray, float, int]:
        """The per-cycle model health without a :attr:`diagnostics` snapshot.

        Returns
        -------
        prediction_error : ndarray, shape (r,)
            A-priori one-step prediction error of the last sample (a copy).
        trace_p : float
            Trace of the estimator's covariance.
        resets : int
            Covariance resets so far.
        """
        est = self._mrls
        return np.array(est.last_error, dtype=float), float(est.trace), int(est.resets)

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

    def state(self: MimoApc) -> Mapping[str, object]:  # type: ignore[misc]
        """Return everything needed to warm-start an identical controller."""
        obs = self._observer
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
            "observer": None if obs is None else {"t": obs.t.copy(), "z": obs.z.copy()},
            "noise": self.noise.state(),
        }

    def structure(self: MimoApc) -> dict[str, object]:  # type: ignore[misc]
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

    def reset_history(self: MimoApc, y0: ArrayLike, u0: ArrayLike) -> None:  # type: ignore[misc]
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
        self._yd = yk.copy()
        self._u = uk
        self._u_law = uk
        self._bumpless_total = 0
        self._reset_filters(yk, uk)

    def restore(self, state: Mapping[str, Any]) -> None:
        """Restore a state from :meth:`state`; nothing changes when it is refused.

        Every value is checked first: the structure, the shapes, finite and bounded
        numbers (:data:`~apc_gateway.control._state.MAX_SIGNAL`), whole non-negative
        counters, the estimator's covariance (symmetric positive definite, trace within
        ``trace_max``) and that the restored model predicts finite values over the horizon.
        Fields this version does not know are checked generically and ignored. States
        saved before the noise filter and the noise estimate existed restore too: the
        filtered histories then start at rest at the stored last output and input (also
        when the stored filter differs from this controller's), the noise estimate
        afresh.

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
        obs = self._observer
        z = None
        stored_obs = st.get("observer")
        if obs is not None and stored_obs:
            so = mapping(stored_obs, "state.observer")
            t = finite_array(so.get("t", []), (len(so.get("t", [])),), "state.observer.t", 10.0)
            if t.shape == obs.t.shape and np.allclose(t, obs.t, rtol=1e-12, atol=0.0):
                z = finite_array(so.get("z"), obs.z.shape, "state.observer.z", MAX_SIGNAL)
        noise = st.get("noise")
        if noise:
            scratch = NoiseEstimator(self.r)
            try:
                scratch.restore(dict(mapping(noise, "state.noise")))
            except (ValueError, TypeError) as exc:
                raise StateError(f"state.noise: {exc}") from None
        # everything checked: apply
        self._mrls._apply(estimator)
        for key, arr in arrays.items():
            setattr(self, "_" + key, np.ascontiguousarray(arr))
        self._sample = sample
        self._bumpless_total, self._bumpless_left = total, left
        self._bumpless_offset = offset
        self._refresh_model()
        y_last = self._x[: self.r].copy()
        u_last = self._u.copy()
        self._sp = y_last.copy()
        self._yd = y_last.copy()
        if obs is not None:
            if z is not None:
                obs.z[:] = z
            else:  # another filter (or none) when saved: start it at rest
                obs.reset(y_last, u_last)
        if noise:
            self.noise.restore(dict(noise))
        else:
            self.noise.reset()
        if self._gate is not None:
            self._gate.restart()

"""The law's gain and its limits handling (private mixin of the controller).

Factorisation with the priority weights, the re-solve threshold, the constraint-aware
driver step of :class:`~apc_gateway.control.MimoApc`.
"""

from __future__ import annotations

import numpy as np

from .constrained import approach_scale, input_box, range_box, steady_state_reachable
from .law import LawFactor, LawStatus, factorize_law

__all__ = ["RESOLVE_RCOND", "LawLimitsMixin"]

RESOLVE_RCOND = 0.2
"""Below this reciprocal condition number of ``H`` (``sigma_min / sigma_max``, without the
priority weights) the law is not solved again for
saturated inputs, only clipped: the inputs then act on the outputs nearly in one
direction, and replacing a saturated one by the others trades the outputs' difference for
their common mode (measured on the non-minimum-phase Johansson P+ tank, rcond(H) = 0.05 at
Np = 134: the re-solve oscillates between the pump limits after the valve change)."""


class LawLimitsMixin:
    """The pieces of :meth:`MimoApc.step` that deal with the limits and the law's gain."""

    def _constraint_aware(
        self,
        yd: np.ndarray,
        y_hold: np.ndarray,
        yk: np.ndarray,
        spk: np.ndarray,
        u_prev: np.ndarray,
    ) -> np.ndarray:
        """Slow the approach of the constraint-aware outputs to keep the input inside."""
        lo_r, hi_r = range_box(self.limits, self.constraint_margin)
        if not steady_state_reachable(self._static_gain(), yk, spk, u_prev, lo_r, hi_r):
            return yd  # no feasible trajectory: the law and the priorities decide
        lo, hi = input_box(self.limits, u_prev, self.sample_time, self.constraint_margin)
        u_stop = u_prev + self._F @ (yk - y_hold)
        beta = approach_scale(self._F, u_stop, yd - yk, self.constraint_aware, lo, hi)
        if beta is None or (beta >= 1.0).all():
            return yd
        self._alpha = float(beta.min())
        return yk + beta * (yd - yk)

    def _factorize(self) -> LawFactor:
        """Factorise the priority-weighted ``H``; set the law's gain ``F``."""
        p = self.priority
        H = self._predictor.H
        with np.errstate(all="ignore"):
            sv = np.linalg.svd(H, compute_uv=False) if np.isfinite(H).all() else np.zeros(1)
        self._h_rcond = float(sv[-1] / sv[0]) if sv.size and sv[0] > 0 else 0.0
        factor = factorize_law(p[:, None] * H, self.rcond_min)
        singular = factor.status is LawStatus.SINGULAR
        self._F = np.zeros_like(self._F) if singular else factor.W * p[None, :]
        if self.move_suppression > 0.0 and not singular:
            Hw = p[:, None] * self._predictor.H
            lam = self.move_suppression * float(np.linalg.norm(Hw, 2))
            self._F = np.linalg.solve(Hw.T @ Hw + lam * lam * np.eye(self.s), Hw.T) * p[None, :]
        return factor

    def _law_delta(self) -> float:
        """Move weight of the bounded re-solve: tiny, the damping when ill-conditioned."""
        smax = float(np.linalg.norm(self.priority[:, None] * self._predictor.H, 2))
        return max(smax, 1e-300) * max(self.rcond_min, self.move_suppression)

    def _static_gain(self) -> np.ndarray | None:
        """Static gain of the (increments or absolute) model; ``None`` for an integrator."""
        if not self._gain_valid:
            mdl = self.model
            try:
                with np.errstate(all="ignore"):
                    g = mdl.dc_gain()
                cond = np.linalg.cond(np.eye(self.r) - mdl.A.sum(axis=0))
                ok = bool(np.isfinite(g).all() and cond < 1e8)
            except np.linalg.LinAlgError:
                ok = False
            self._gain = g if ok else None
            self._gain_valid = True
        return self._gain

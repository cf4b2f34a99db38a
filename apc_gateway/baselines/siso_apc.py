"""Decentralised SISO-APC baseline: one single-loop APC per diagonal channel.

This is the "APC as it is applied in industry" baseline the paper argues against: channel
``i`` is an ``r = s = 1`` :class:`~apc_gateway.control.MimoApc` that drives ``u_i`` from
``y_i`` with the *diagonal* element ``(A_h)_ii``, ``(B_h)_ii`` of the prior MIMO model
only, and is blind to the couplings. Everything else (horizon, driver reference model of
that output, actuator limits of that input, adaptation settings, offset mode, operating
point) is the MIMO controller's, so a comparison isolates the effect of the couplings.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DimensionError,
    DriverBlock,
    MimoApc,
    OffsetMode,
)

__all__ = ["DecentralizedSisoApc", "decentralized_siso_apc"]


class DecentralizedSisoApc:
    """``s`` independent SISO APC loops behind the ``step`` / ``track`` API of MimoApc.

    Parameters
    ----------
    loops : sequence of MimoApc
        One ``r = s = 1`` controller per channel (channel ``i``: ``y_i -> u_i``).
    """

    def __init__(self, loops: Sequence[MimoApc]) -> None:
        self.loops = tuple(loops)
        if not self.loops or any(c.r != 1 or c.s != 1 for c in self.loops):
            raise DimensionError("every loop must be a SISO (r = s = 1) controller")
        self.r = self.s = len(self.loops)
        self.sample_time = self.loops[0].sample_time

    @property
    def u(self) -> np.ndarray:
        """Inputs applied at the last sample, shape ``(s,)``."""
        return np.concatenate([c.u for c in self.loops])

    @property
    def prediction_error(self) -> np.ndarray:
        """A-priori one-step prediction error of every loop, shape ``(s,)``."""
        return np.concatenate([c.estimator.last_error for c in self.loops])

    @property
    def resets(self) -> int:
        """Covariance resets over all loops."""
        return sum(c.estimator.resets for c in self.loops)

    def step(self, y: ArrayLike, ysp: ArrayLike) -> np.ndarray:
        """Run every loop once in automatic; return ``u(k)``, shape ``(s,)``."""
        ya, spa = self._pair(y, "y"), self._pair(ysp, "ysp")
        return np.array(
            [c.step(ya[i : i + 1], spa[i : i + 1])[0] for i, c in enumerate(self.loops)]
        )

    def track(self, y: ArrayLike, u_applied: ArrayLike) -> None:
        """MANUAL/HOLD: every loop learns from the input the plant actually received."""
        ya, ua = self._pair(y, "y"), self._pair(u_applied, "u_applied")
        for i, c in enumerate(self.loops):
            c.track(ya[i : i + 1], ua[i : i + 1])

    def _pair(self, value: ArrayLike, name: str) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape != (self.s,):
            raise DimensionError(f"{name} must have shape ({self.s},), got {arr.shape}")
        return arr


def decentralized_siso_apc(
    A: ArrayLike,
    B: ArrayLike,
    *,
    horizon: int,
    sample_time: float,
    driver: DriverBlock,
    limits: ActuatorLimits | None = None,
    adaptation: AdaptationSettings | None = None,
    offset: OffsetMode = "none",
    y0: ArrayLike | None = None,
    u0: ArrayLike | None = None,
) -> DecentralizedSisoApc:
    """Build the SISO-APC pair (or ``s``-tuple) from a square MIMO prior model.

    Parameters
    ----------
    A : array_like, shape (n, r, r)
    B : array_like, shape (m, r, r)
        The MIMO prior (``r = s``); loop ``i`` keeps ``A[:, i, i]`` and ``B[:, i, i]``.
    horizon, sample_time, adaptation, offset :
        As for :class:`~apc_gateway.control.MimoApc`, shared by every loop.
    driver : DriverBlock
        The MIMO driver; loop ``i`` gets the reference model of output ``i``.
    limits : ActuatorLimits, optional
        The MIMO limits; loop ``i`` gets those of input ``i``.
    y0, u0 : array_like, shape (r,), optional
        Operating point.

    Returns
    -------
    DecentralizedSisoApc
    """
    Aa, Ba = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if Aa.ndim != 3 or Ba.ndim != 3 or Ba.shape[1] != Ba.shape[2] or Aa.shape[1] != Ba.shape[1]:
        raise DimensionError(f"need A (n, r, r) and B (m, r, r), got {Aa.shape} and {Ba.shape}")
    r = Aa.shape[1]
    if driver.r != r:
        raise DimensionError(f"driver is for {driver.r} outputs, the model has {r}")
    y_op = np.zeros(r) if y0 is None else np.asarray(y0, dtype=float)
    u_op = np.zeros(r) if u0 is None else np.asarray(u0, dtype=float)
    loops = []
    for i in range(r):
        lim = None
        if limits is not None:
            lo, hi, rate = (np.asarray(v)[i] for v in (limits.u_min, limits.u_max, limits.rate_max))
            lim = ActuatorLimits(lo, hi, rate, size=1)
        loops.append(
            MimoApc(
                ArxModel(Aa[:, i : i + 1, i : i + 1], Ba[:, i : i + 1, i : i + 1]),
                horizon=horizon,
                sample_time=sample_time,
                driver=DriverBlock([driver.models[i]], driver.horizon, 1),
                limits=lim,
                adaptation=adaptation,
                offset=offset,
                y0=y_op[i : i + 1],
                u0=u_op[i : i + 1],
            )
        )
    return DecentralizedSisoApc(loops)

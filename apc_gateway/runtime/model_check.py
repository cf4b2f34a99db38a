"""Judging a plausible reading against the loop's own model of the plant.

A sensor can fail to a value that is in range and, after a while, inside its rate
envelope (a broken wire reading 0.01 V on a tank at 5.5 V). The controller's model
predicts every reading one sample ahead; a prediction error far outside the loop's own
recent error band is a *suspect measurement*: the loop treats it as BAD (latched, no
control move, no adaptation), so neither the law nor the covariance-reset supervision
ever learns a broken sensor. Genuine plant changes (the paper's valve change) move the
error by a fraction of the floor and keep being learned.

The band of output ``i`` after ``h`` samples without a measured value is::

    tol_i(h) = sigmas_i * scale_i * sqrt(h) + floor_i

with ``scale_i`` a winsorised exponentially weighted RMS of the accepted one-step errors
(a robust running estimate: one outlier cannot inflate it by more than a factor
``1 + alpha (c^2 - 1)``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["PredictionBand"]


class PredictionBand:
    """Robust running band of one-step prediction errors, per output.

    Parameters
    ----------
    floors : array_like, shape (r,)
        Smallest error judged suspect (output units).
    sigmas : array_like, shape (r,)
        Multiples of the running error scale added to the floor.
    enabled : array_like of bool, shape (r,)
        Outputs the check applies to.
    alpha : float
        Weight of a new error in the running scale (about ``1/alpha`` samples of memory).
    clip : float
        Errors beyond ``clip`` times the current scale enter the scale clipped.
    """

    def __init__(
        self,
        floors: ArrayLike,
        sigmas: ArrayLike,
        enabled: ArrayLike,
        *,
        alpha: float = 0.02,
        clip: float = 3.0,
    ) -> None:
        # plain floats: r is a handful of outputs, judged every cycle (numpy's per-call
        # overhead on 2-vectors was most of the model check's cost)
        self.floors: list[float] = np.asarray(floors, dtype=float).tolist()
        self.sigmas: list[float] = np.asarray(sigmas, dtype=float).tolist()
        self.enabled: list[bool] = np.asarray(enabled, dtype=bool).tolist()
        self.alpha = float(alpha)
        self.clip = float(clip)
        self._ms = [0.0] * len(self.floors)  # running mean square of the errors
        self._min_ms = [(1e-3 * f) * (1e-3 * f) for f in self.floors]  # as numpy's square
        self._count = 0

    @property
    def scale(self) -> np.ndarray:
        """Running RMS of the accepted one-step errors, shape ``(r,)`` (output units)."""
        return np.sqrt(np.array(self._ms))

    def tolerance(self, horizon: ArrayLike) -> np.ndarray:
        """Largest plausible error after ``horizon`` samples without a measurement, ``(r,)``."""
        return np.array(self._tolerances(np.asarray(horizon, dtype=float).tolist()))

    def _tolerances(self, horizon: Sequence[float]) -> list[float]:
        return [
            sg * math.sqrt(ms) * math.sqrt(max(h, 1.0)) + fl
            for sg, ms, h, fl in zip(self.sigmas, self._ms, horizon, self.floors, strict=True)
        ]

    def suspects(self, error: Sequence[float], horizon: Sequence[float]) -> list[bool]:
        """Outputs whose prediction error is outside the band, length ``r``."""
        return [
            on and not abs(e) <= tol
            for on, e, tol in zip(self.enabled, error, self._tolerances(horizon), strict=True)
        ]

    def take(self, error: Sequence[float], mask: Sequence[bool]) -> None:
        """Take the accepted one-step errors of the outputs in ``mask`` into the scale."""
        use = [m and math.isfinite(e * e) for e, m in zip(error, mask, strict=True)]
        if not any(use):
            return
        self._count += 1
        a = max(self.alpha, 1.0 / self._count)  # a plain mean for the first samples
        cap = self.clip**2
        ms = self._ms
        for i, e in enumerate(error):
            if not use[i]:
                continue
            e2 = e * e
            if self._count > 1:  # the floor keeps a zero scale (a noise-free plant) able to grow
                e2 = min(e2, cap * max(ms[i], self._min_ms[i]))
            ms[i] = (1 - a) * ms[i] + a * e2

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
        self.floors = np.asarray(floors, dtype=float)
        self.sigmas = np.asarray(sigmas, dtype=float)
        self.enabled = np.asarray(enabled, dtype=bool)
        self.alpha = float(alpha)
        self.clip = float(clip)
        self._ms = np.zeros_like(self.floors)  # running mean square of the errors
        self._count = 0

    @property
    def scale(self) -> np.ndarray:
        """Running RMS of the accepted one-step errors, shape ``(r,)`` (output units)."""
        return np.sqrt(self._ms)

    def tolerance(self, horizon: ArrayLike) -> np.ndarray:
        """Largest plausible error after ``horizon`` samples without a measurement, ``(r,)``."""
        h = np.maximum(np.asarray(horizon, dtype=float), 1.0)
        return self.sigmas * self.scale * np.sqrt(h) + self.floors

    def suspect(self, error: ArrayLike, horizon: ArrayLike) -> np.ndarray:
        """Outputs whose prediction error is outside the band, boolean ``(r,)``."""
        e = np.abs(np.asarray(error, dtype=float))
        return self.enabled & ~(e <= self.tolerance(horizon))

    def update(self, error: ArrayLike, mask: ArrayLike) -> None:
        """Take the accepted one-step errors of the outputs in ``mask`` into the scale."""
        e2 = np.square(np.asarray(error, dtype=float))
        m = np.asarray(mask, dtype=bool) & np.isfinite(e2)
        if not m.any():
            return
        self._count += 1
        a = max(self.alpha, 1.0 / self._count)  # a plain mean for the first samples
        if self._count > 1:  # the floor keeps a zero scale (a noise-free plant) able to grow
            e2 = np.minimum(e2, self.clip**2 * np.maximum(self._ms, (1e-3 * self.floors) ** 2))
        self._ms[m] = (1 - a) * self._ms[m] + a * e2[m]

"""Online estimate of the measurement noise of every output, and of the prediction error.

The adaptation mechanism must not learn from noise, so it needs to know how large the
noise is. :class:`NoiseEstimator` estimates the standard deviation of white measurement
noise on each output from the difference-based pseudo-residuals of Gasser, Sroka and
Jennen-Steinmetz (1986, *Residual variance and residual pattern in nonlinear regression*,
Biometrika 73(3), 625-633)::

    d(k) = (y(k) - 2 y(k-1) + y(k-2)) / sqrt(6)

which cancel any locally linear signal and have the noise's variance for white noise
(the idea goes back to von Neumann's mean successive difference; Rice 1984 uses it for
the same purpose). The scale of a block of pseudo-residuals is their median absolute
value divided by 0.6745 (the MAD of a normal variable), and the estimate the smallest
block scale of the last few blocks (minimum statistics), so setpoint steps, manoeuvres
and load changes, which raise ``d`` on some samples, do not inflate it. The signal must
be smooth at the sampling rate (the usual ``T <= tau / 5``); sensor noise that is not
white (a transmitter's own low-pass filter) is underestimated.

:func:`prediction_error_std` propagates that noise through the one-step predictor: with
the absolute model ``y(k) = sum A_i y(k-i) + ...`` the measurement noise ``v`` enters the
a-priori prediction error as ``(I - sum A_i q^-i) v`` (the inputs are known exactly), so
``var(e_i) = sum_l sum_j C_l[i, j]^2 sigma_j^2`` with ``C_0 = I``, ``C_l = -A_l``. This is
the quantity the dead zone of the estimator is expressed in.
"""

from __future__ import annotations

import math
from bisect import insort

import numpy as np
from numpy.typing import ArrayLike

from ._checks import positive_int
from .errors import MeasurementError, ParameterError

__all__ = ["NoiseEstimator", "prediction_error_gain", "prediction_error_std"]

_MAD_TO_STD = 1.0 / 0.6744897501960817  # 1 / Phi^-1(3/4)
_SQRT6 = math.sqrt(6.0)


_MIN_BIAS = (0.9955, 1.0830, 1.1303, 1.1632)
"""Bias correction of the minimum of 1..4 block scales (64 samples each) for normal
noise, 1 / E[min]: Monte Carlo, 200 000 draws each (reproduced in tests/control)."""


class NoiseEstimator:
    """Robust estimate of white measurement noise per output (minimum statistics).

    The pseudo-residuals are grouped in blocks of ``block`` samples; each block's scale
    is its median absolute pseudo-residual / 0.6745, and the estimate is the smallest
    scale of the last ``blocks`` completed blocks times the bias correction of that
    minimum for normal noise. Taking the minimum over blocks is the "minimum statistics"
    idea of Martin (2001, *Noise power spectral density estimation based on optimal
    smoothing and minimum statistics*, IEEE Trans. Speech Audio Process. 9(5), 504-512):
    the plant's own motion (steps, manoeuvres) is intermittent and raises some blocks,
    the noise floor is in all of them. An increase of the noise level shows after
    ``blocks + 1`` blocks (the one in progress at the change is mixed), a decrease after
    two. A single estimate scatters by about 10 % (min of four medians of 64). Before the
    first block completes, the median of the samples so far is used (from
    ``min_samples`` on).

    Parameters
    ----------
    r : int
        Number of outputs.
    block : int
        Pseudo-residuals per block.
    blocks : int
        Completed blocks kept, 1 to 4.
    min_samples : int
        Pseudo-residuals needed before :attr:`ready` (the estimate is 0 before).

    Attributes
    ----------
    std : ndarray, shape (r,)
        Estimated noise standard deviation of each output, in output units.
    """

    def __init__(self, r: int, *, block: int = 64, blocks: int = 4, min_samples: int = 16) -> None:
        self.r = positive_int(r, "r")
        self.block = positive_int(block, "block", minimum=8)
        self.blocks = positive_int(blocks, "blocks")
        if self.blocks > len(_MIN_BIAS):
            raise ParameterError(f"blocks must be at most {len(_MIN_BIAS)}, got {blocks}")
        self.min_samples = positive_int(min_samples, "min_samples", minimum=3)
        if self.min_samples > self.block:
            raise ParameterError("min_samples must not exceed the block")
        # the block's pseudo-residuals of each output, kept sorted (bisect): the median
        # of the block so far is then two list lookups instead of np.median every sample
        self._sorted: list[list[float]] = [[] for _ in range(self.r)]
        self._fill = 0
        self._scales = np.zeros((0, self.r))
        self._count = 0
        self._h0: list[float] = [0.0] * self.r  # y(k-1) and y(k-2), plain floats
        self._h1: list[float] = [0.0] * self.r
        self._seen = 0
        self.std = np.zeros(self.r)
        self.version = 0
        """Incremented whenever :attr:`std` changes (for caches of derived quantities)."""

    @property
    def ready(self) -> bool:
        """Whether enough pseudo-residuals have been seen for a usable estimate."""
        return self._count >= self.min_samples

    @property
    def samples(self) -> int:
        """Pseudo-residuals seen so far."""
        return self._count

    def reset(self) -> None:
        """Forget every sample (after a sensor replacement)."""
        self._count = 0
        self._clear_block()
        self._seen = 0
        self._scales = np.zeros((0, self.r))
        self.std = np.zeros(self.r)
        self.version += 1

    def restart_differences(self) -> None:
        """Forget the last two outputs only (a gap: do not difference across it)."""
        self._seen = 0

    def update(self, y: np.ndarray) -> None:
        """Add the measurement ``y(k)``, shape ``(r,)``, finite.

        Raises
        ------
        MeasurementError
            If an element is NaN or infinite (nothing is changed).
        """
        yl = np.asarray(y, dtype=float).reshape(-1).tolist()
        if len(yl) != self.r or not all(map(math.isfinite, yl)):
            raise MeasurementError(f"noise estimator: y must be {self.r} finite values, got {yl}")
        if self._seen >= 2:  # float for float what numpy computes for y - 2 y1 + y2
            for col, a, b, c in zip(self._sorted, yl, self._h0, self._h1, strict=True):
                insort(col, abs(a - 2.0 * b + c))
            self._fill += 1
            self._count += 1
            if self._fill == self.block:
                scale = np.array(self._medians()) * (_MAD_TO_STD / _SQRT6)
                self._scales = np.vstack([self._scales, scale])[-self.blocks :]
                self._clear_block()
                n = self._scales.shape[0]
                self.std = self._scales.min(axis=0) * _MIN_BIAS[n - 1]
                self.version += 1
            elif not self._scales.shape[0] and self._fill >= self.min_samples:
                self.std = np.array(self._medians()) * (_MAD_TO_STD / _SQRT6)
                self.version += 1
        self._h1, self._h0 = self._h0, yl
        self._seen += 1

    def _medians(self) -> list[float]:
        """Median of each output's pseudo-residuals of the block so far (as np.median)."""
        n = self._fill
        half = n // 2
        if n % 2:
            return [col[half] for col in self._sorted]
        return [(col[half - 1] + col[half]) / 2.0 for col in self._sorted]

    def _clear_block(self) -> None:
        self._fill = 0
        for col in self._sorted:
            col.clear()

    def state(self) -> dict[str, object]:
        """Return the estimator's state (copies) for persistence."""
        return {"scales": self._scales.copy(), "count": self._count, "std": self.std.copy()}

    def restore(self, state: dict[str, object]) -> None:
        """Restore :meth:`state` (the current partial block and the differences restart)."""
        scales = np.array(state["scales"], dtype=float).reshape(-1, self.r)
        std = np.array(state["std"], dtype=float)
        if scales.shape[0] > self.blocks or not np.isfinite(scales).all():
            raise ParameterError(f"stored noise scales have shape {scales.shape}")
        if std.shape != (self.r,) or not np.isfinite(std).all():
            raise ParameterError("stored noise estimate is not a finite vector of the outputs")
        self._scales = scales
        self._count = int(state["count"])  # type: ignore[call-overload]
        self.std = std
        self.version += 1
        self._clear_block()
        self._seen = 0


def prediction_error_std(A: np.ndarray, noise_std: ArrayLike) -> np.ndarray:
    """Standard deviation of the a-priori prediction error caused by white output noise.

    Parameters
    ----------
    A : ndarray, shape (n, r, r)
        Autoregressive matrices of the absolute prediction model.
    noise_std : array_like, shape (r,)
        Noise standard deviation of each output (output units).

    Returns
    -------
    ndarray, shape (r,)
        ``sqrt(sigma_i^2 + sum_l sum_j A_l[i, j]^2 sigma_j^2)``.
    """
    var = np.asarray(noise_std, dtype=float) ** 2
    return np.sqrt(prediction_error_gain(A) @ var)


def prediction_error_gain(A: np.ndarray) -> np.ndarray:
    """``I + sum_l A_l * A_l`` (elementwise squares), shape ``(r, r)``.

    The variance of the one-step error is this matrix times the noise variances: it
    depends on the model only, so a caller whose noise estimate changes more often than
    its model keeps it (:class:`~apc_gateway.control.gating.AdaptationGate`).
    """
    return np.eye(A.shape[1]) + np.einsum("lij->ij", A * A)

"""Which samples the estimator may learn from: the information gate of the adaptation.

Least squares fitted on closed-loop data that carry nothing but sensor noise drifts: the
regressors are noisy, the input is a function of the same noise, and with no excitation
the estimate converges to whatever the noise correlations say (on the paper's tank B_1
grew from 0.112 to 0.41 in 6000 s of 5 mV noise). Adaptive control has long gated its
updates on information for this reason: Astrom and Wittenmark's conditional updating
(*Adaptive Control*, 2nd ed., 1995, sec. 11.4), the supervision of Hagglund and Astrom
(2000, *Supervision of adaptive control algorithms*, Automatica 36(8), 1171-1180), and
the relative dead zones of robust adaptive control (Egardt 1979; Peterson and Narendra
1982, IEEE TAC 27(6), 1161-1168), which stop adaptation when the error is no larger than
what the disturbance can explain.

:class:`AdaptationGate` lets a sample be fitted only when both hold:

*Excitation* (``excitation_sigma``)
    The outputs moved beyond noise over the regressor's window:
    ``mean_j ((y_j(k) - y_j(k-na)) / sigma_j)^2 >= 2 excitation_sigma^2``, ``sigma_j``
    the online noise estimate (:class:`~apc_gateway.control.noise.NoiseEstimator`). A
    change over the window grows with real motion but not with white noise (its noise
    is ``sqrt(2) sigma`` however long the window), so steps and load changes open the
    gate and quiet operation does not.
*Model error beyond noise* (``dead_zone_sigma``)
    The a-priori prediction error averaged over the last ``window`` samples exceeds
    ``dead_zone_sigma`` standard deviations of the average that the measurement noise
    alone produces (computed from the current model and the noise estimate, see
    :func:`averaged_error_std`). A model that is wrong makes correlated errors, which
    the average keeps; noise makes uncorrelated (in the increments form even
    anti-correlated) errors, which it removes. This is the dead zone, expressed relative
    to the noise of the quantity it gates.

The covariance-reset supervision is not gated (a plant change must still reset the
covariance), but its threshold is at least ``reset_sigma`` standard deviations of the
one-step error's noise (:func:`~apc_gateway.control.noise.prediction_error_std`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import broadcast_vector, positive_int
from .mrls import AdaptationSettings
from .noise import NoiseEstimator, prediction_error_gain

__all__ = ["AdaptationGate", "GateDecision", "averaged_error_gain", "averaged_error_std"]


def averaged_error_std(A: np.ndarray, noise_std: np.ndarray, window: int) -> np.ndarray:
    """Std of the ``window``-sample mean of the prediction error that white noise causes.

    Parameters
    ----------
    A : ndarray, shape (n, r, r)
        Autoregressive matrices of the absolute prediction model.
    noise_std : ndarray, shape (r,)
        Noise standard deviation of each output.
    window : int
        Samples averaged.

    Returns
    -------
    ndarray, shape (r,)
        ``e = (I - sum A_l q^-l) v``; the mean over ``window`` samples is
        ``(1 / window) sum_m D_m v(k - m)`` with ``D_m`` the sum of the ``C_l`` with
        ``m - window < l <= m``; its variance ``sum_m sum_j D_m[i, j]^2 sigma_j^2 /
        window^2``.
    """
    var = averaged_error_gain(A, window) @ (np.asarray(noise_std, dtype=float) ** 2)
    return np.sqrt(var) / window


def averaged_error_gain(A: np.ndarray, window: int) -> np.ndarray:
    """``sum_m D_m * D_m`` of :func:`averaged_error_std` (elementwise), shape ``(r, r)``.

    ``window**2`` times the variance of the averaged error is this matrix times the noise
    variances; it depends on the model only.
    """
    n, r = A.shape[0], A.shape[1]
    C = np.concatenate([np.eye(r)[None], -A], axis=0)  # C_0 .. C_n
    csum = np.concatenate([np.zeros((1, r, r)), np.cumsum(C, axis=0)], axis=0)
    m = np.arange(n + window)
    hi = np.minimum(m, n) + 1
    lo = np.clip(m - window + 1, 0, n + 1)
    D = csum[hi] - csum[lo]
    return np.einsum("mij->ij", D * D)


@dataclass(frozen=True)
class GateDecision:
    """What the gate decided at one sample.

    Attributes
    ----------
    fit : bool
        Whether the estimator fits the sample.
    excited : bool
        The excitation test passed.
    model_error : bool
        The averaged prediction error exceeded its noise band.
    reset_threshold : ndarray, shape (r,), or None
        The covariance-reset threshold of this sample (output units).
    """

    fit: bool
    excited: bool
    model_error: bool
    reset_threshold: np.ndarray | None


class AdaptationGate:
    """The information gate of :class:`~apc_gateway.control.MimoApc`'s estimator.

    Parameters
    ----------
    r : int
        Number of outputs.
    settings : AdaptationSettings
        ``excitation_sigma``, ``dead_zone_sigma``, ``error_window``, ``reset_sigma`` and
        ``reset_threshold`` are used.
    noise : NoiseEstimator
        The online noise estimate (updated by the controller).

    Attributes
    ----------
    error_mean : ndarray, shape (r,)
        The averaged a-priori prediction error (output units).
    error_band : ndarray, shape (r,)
        ``dead_zone_sigma`` times its noise standard deviation (the dead zone).
    """

    def __init__(self, r: int, settings: AdaptationSettings, noise: NoiseEstimator) -> None:
        self.r = positive_int(r, "r")
        self.settings = settings
        self.noise = noise
        self.window = positive_int(settings.error_window, "error_window")
        self._errors = np.zeros((self.window, self.r))
        self._sum = np.zeros(self.r)
        self._filled = 0
        self._next = 0
        self._key: tuple[int, int] | None = None
        self._gain_key: int | None = None
        self._thr: np.ndarray | None = None
        self._quiet = True
        self._band = np.zeros(self.r)
        self._gain_one = np.zeros((self.r, self.r))
        self._gain_mean = np.zeros((self.r, self.r))
        self._sigma_one = np.zeros(self.r)
        self._sigma_mean = np.zeros(self.r)
        self.error_mean = np.zeros(self.r)
        self.error_band = np.zeros(self.r)
        self._reset_base = (
            None
            if settings.reset_threshold is None
            else broadcast_vector(settings.reset_threshold, self.r, "reset_threshold")
        )

    @property
    def active(self) -> bool:
        """Whether any gate is configured."""
        st = self.settings
        return st.excitation_sigma > 0 or st.dead_zone_sigma > 0

    def restart(self) -> None:
        """Forget the error history (after a gap in the data)."""
        self._filled = 0
        self._next = 0
        self._errors[:] = 0.0
        self._sum[:] = 0.0

    def decide(
        self, e: np.ndarray, A: np.ndarray, y_change: np.ndarray, model_version: int = -1
    ) -> GateDecision:
        """Decide for one sample.

        Parameters
        ----------
        e : ndarray, shape (r,)
            The a-priori prediction error ``y(k) - y^(k|k-1)``.
        A : ndarray, shape (n, r, r)
            Autoregressive matrices of the absolute prediction model.
        y_change : ndarray, shape (r,)
            ``y(k) - y(k-n)`` over the regressor's window.
        model_version : int
            Changes whenever the model changes (the noise bands are cached per model and
            noise estimate); -1 recomputes them every sample.
        """
        st = self.settings
        sd = self.noise.std
        i = self._next
        self._sum += e - self._errors[i]
        self._errors[i] = e
        self._next = (i + 1) % self.window
        self._filled = min(self._filled + 1, self.window)
        self.error_mean = self._sum / self._filled
        key = (model_version, self.noise.version)
        if model_version < 0 or key != self._key:
            self._key = key
            if model_version < 0 or model_version != self._gain_key:
                self._gain_key = model_version
                self._gain_one = prediction_error_gain(A)
                self._gain_mean = averaged_error_gain(A, self.window)
            var = sd * sd
            self._sigma_one = np.sqrt(self._gain_one @ var)
            self._sigma_mean = np.sqrt(self._gain_mean @ var) / self.window
            # what follows from them alone, kept with them (the per-sample path reuses it)
            thr = self._reset_base
            if thr is not None and st.reset_sigma > 0:
                thr = np.maximum(thr, st.reset_sigma * self._sigma_one)
            self._thr = thr
            self._quiet = not (sd > 0).all()
            self._band = st.dead_zone_sigma * self._sigma_mean
        thr = self._thr
        if not self.active:
            return GateDecision(True, True, True, thr)
        if not self.noise.ready:  # the gates need the noise level
            return GateDecision(False, False, False, thr)
        quiet = self._quiet  # no noise on some output: every change is information
        excited = True
        if st.excitation_sigma > 0 and not quiet:
            z = y_change / sd
            excited = bool(z @ z >= 2.0 * self.r * st.excitation_sigma**2)
        model_error = True
        if st.dead_zone_sigma > 0:
            self.error_band = self._band
            full = self._filled == self.window
            model_error = full and bool((np.abs(self.error_mean) > self.error_band).any())
        return GateDecision(excited and model_error, excited, model_error, thr)

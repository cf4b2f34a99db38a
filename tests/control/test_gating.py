"""The information gate and the estimator's fit / confirm paths."""

from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.control import AdaptationSettings, Mrls, NoiseEstimator
from apc_gateway.control.gating import AdaptationGate, averaged_error_std
from apc_gateway.control.noise import prediction_error_std

A_TANK = np.array(
    [[[2.8, 0.03], [0.01, 2.8]], [[-2.61, -0.06], [-0.02, -2.6]], [[0.81, 0.03], [0.01, 0.8]]]
)


def test_averaged_error_std_matches_a_simulation(rng):
    sig = np.array([0.002, 0.005])
    v = rng.normal(size=(200_000, 2)) * sig
    e = v.copy()
    for lag in range(1, 4):
        e[lag:] -= v[:-lag] @ A_TANK[lag - 1].T
    window = 8
    mean = np.convolve(np.ones(window) / window, e[:, 0], mode="valid")
    mean2 = np.convolve(np.ones(window) / window, e[:, 1], mode="valid")
    sim = np.array([mean[10:].std(), mean2[10:].std()])
    np.testing.assert_allclose(averaged_error_std(A_TANK, sig, window), sim, rtol=0.02)
    # in the increments form the average removes most of the one-step noise
    one = averaged_error_std(A_TANK, sig, 1)
    assert np.all(averaged_error_std(A_TANK, sig, window) < 0.1 * one)


def _gate(**settings) -> tuple[AdaptationGate, NoiseEstimator]:
    noise = NoiseEstimator(2)
    rng = np.random.default_rng(0)
    for _ in range(100):
        noise.update(0.002 * rng.normal(size=2))
    return AdaptationGate(2, AdaptationSettings(**settings), noise), noise


def test_quiet_noise_is_not_fitted_a_moving_wrong_model_is():
    gate, _ = _gate()
    rng = np.random.default_rng(1)
    v = 0.002 * rng.normal(size=(2003, 2))  # noise only: the errors and level changes it makes
    fits = 0
    for k in range(3, 2003):
        e = v[k] - sum(A_TANK[lag - 1] @ v[k - lag] for lag in range(1, 4))
        fits += gate.decide(e, A_TANK, v[k] - v[k - 3], 0).fit
    assert fits == 0
    fitted = [gate.decide(np.array([0.02, 0.0]), A_TANK, np.array([0.1, 0.0]), 0) for _ in range(8)]
    assert fitted[-1].fit and fitted[-1].excited and fitted[-1].model_error
    still = gate.decide(np.array([0.02, 0.0]), A_TANK, np.zeros(2), 0)
    assert not still.fit and not still.excited  # the error, but no motion: no information


def test_no_gate_before_the_noise_is_known_and_the_reset_threshold_floor():
    noise = NoiseEstimator(2)
    gate = AdaptationGate(2, AdaptationSettings(reset_threshold=0.01), noise)
    d = gate.decide(np.ones(2), A_TANK, np.ones(2), 0)
    assert not d.fit
    gate, _ = _gate(reset_threshold=0.01, reset_sigma=6.0)
    d = gate.decide(np.zeros(2), A_TANK, np.zeros(2), 0)
    assert np.all(d.reset_threshold > 0.01)  # 6 noise deviations of the one-step error


def test_confirm_updates_the_covariance_only_and_fit_false_nothing(rng):
    theta0 = rng.normal(size=(4, 2))
    est = Mrls(theta0, AdaptationSettings(p0=1.0))
    psi, y = rng.normal(size=4), rng.normal(size=2)
    trace0 = est.trace
    est.update(psi, y, fit=False)
    assert est.trace == pytest.approx(trace0) and np.array_equal(est.theta, theta0)
    est.update(psi, y, fit=False, confirm=True)
    assert est.trace < trace0 and np.array_equal(est.theta, theta0)
    assert est.fits == 0 and est.updates == 1 and not est.updated
    est.update(psi, y)
    assert est.fits == 1 and est.updates == 2 and not np.array_equal(est.theta, theta0)


def test_dead_zone_fits_only_the_excess():
    est = Mrls(np.zeros((1, 1)), AdaptationSettings(p0=1e6, dead_zone=0.1))
    est.update(np.array([1.0]), np.array([0.05]))
    assert est.theta[0, 0] == 0.0 and not est.updated  # inside the zone
    est.update(np.array([1.0]), np.array([0.3]))
    assert est.theta[0, 0] == pytest.approx(0.2, rel=1e-5)  # 0.3 - 0.1


def test_cached_noise_bands_equal_the_direct_formulas(rng):
    """Per model version the gate keeps the variance gains; the bands are the formulas'."""
    settings = AdaptationSettings(reset_threshold=0.5, reset_sigma=4.0, dead_zone_sigma=3.0)
    noise = NoiseEstimator(2)
    gate = AdaptationGate(2, settings, noise)
    for version in range(3):
        A = rng.normal(0.0, 0.4, (3, 2, 2))
        for _ in range(40):  # the noise estimate changes every sample before its first block
            noise.update(rng.normal(0.0, 0.01, 2))
            gate.decide(rng.normal(0.0, 0.01, 2), A, rng.normal(0.0, 0.01, 2), version)
            np.testing.assert_allclose(
                gate._sigma_one, prediction_error_std(A, noise.std), rtol=1e-12, atol=0
            )
            np.testing.assert_allclose(
                gate._sigma_mean,
                averaged_error_std(A, noise.std, gate.window),
                rtol=1e-12,
                atol=0,
            )

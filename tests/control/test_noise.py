"""The online noise estimate and the noise of the prediction error."""

from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.control import NoiseEstimator, ParameterError, prediction_error_std
from apc_gateway.control.noise import _MIN_BIAS


@pytest.mark.parametrize("sigma", [0.002, 0.01])
def test_white_noise_on_a_ramp_and_a_sine_is_estimated_without_bias(sigma):
    """Ten seeds: the mean within 5 %, every estimate within 30 % (min of 4 medians of 64)."""
    t = np.arange(1000)
    signal = np.column_stack([5.0 + 1e-3 * t, 3.0 + 0.3 * np.sin(2 * np.pi * t / 200.0)])
    estimates = []
    for seed in range(10):
        est = NoiseEstimator(2)
        noisy = signal + sigma * np.random.default_rng(seed).normal(size=signal.shape)
        for y in noisy:
            est.update(y)
        assert est.ready
        estimates.append(est.std.copy())
    estimates = np.array(estimates)
    np.testing.assert_allclose(estimates.mean(axis=0), sigma, rtol=0.05)
    np.testing.assert_allclose(estimates, sigma, rtol=0.30)


def test_setpoint_steps_in_some_blocks_do_not_inflate_it(rng):
    """A 0.5 V step through a 3-sample lag every 100 samples (curvature up to 20x the
    noise on ten samples of each step): the estimate stays within 15 % of the noise."""
    est = NoiseEstimator(1)
    level, target = 0.0, 0.0
    for k in range(1500):
        if k % 100 == 50:
            target += 0.5
        level += (target - level) / 3.0
        est.update(np.array([level + 0.002 * rng.normal()]))
    assert est.std[0] == pytest.approx(0.002, rel=0.15)


def test_not_ready_before_sixteen_pseudo_residuals_and_zero_then():
    est = NoiseEstimator(1)
    for k in range(17):
        est.update(np.array([float(k % 2)]))
    assert not est.ready and est.std[0] == 0.0  # 15 pseudo-residuals
    est.update(np.array([1.0]))
    assert est.ready and est.std[0] > 0.0


def test_a_noise_increase_shows_after_the_kept_blocks(rng):
    est = NoiseEstimator(1)
    for _ in range(600):
        est.update(np.array([0.001 * rng.normal()]))
    low = est.std[0]
    for _ in range(5 * 64):  # the block in progress at the change is mixed
        est.update(np.array([0.01 * rng.normal()]))
    assert low == pytest.approx(0.001, rel=0.2)
    assert est.std[0] == pytest.approx(0.01, rel=0.2)


def test_bias_correction_of_the_minimum_is_reproduced():
    rng = np.random.default_rng(7)
    for n, corr in enumerate(_MIN_BIAS, start=1):
        x = np.abs(rng.normal(size=(20000, n, 64)))
        mins = (np.median(x, axis=2) / 0.6744897501960817).min(axis=1)
        assert 1.0 / mins.mean() == pytest.approx(corr, rel=0.01)


def test_state_round_trip_and_bad_states():
    est = NoiseEstimator(2)
    rng = np.random.default_rng(1)
    for _ in range(300):
        est.update(rng.normal(size=2) * 0.01)
    other = NoiseEstimator(2)
    other.restore(est.state())
    np.testing.assert_array_equal(other.std, est.std)
    with pytest.raises(ParameterError):
        other.restore({"scales": np.ones((9, 2)), "count": 1, "std": np.ones(2)})
    with pytest.raises(ParameterError):
        NoiseEstimator(1, blocks=5)


def test_prediction_error_std_of_the_increments_model_matches_a_simulation(rng):
    """(I - sum A_l q^-l) v for white v: the formula against 200 000 samples."""
    A = np.array([[[1.8, 0.03], [0.01, 1.8]], [[-0.81, -0.02], [-0.01, -0.8]]])
    sig = np.array([0.002, 0.005])
    v = rng.normal(size=(200_000, 2)) * sig
    e = v.copy()
    for lag in (1, 2):
        e[lag:] -= v[:-lag] @ A[lag - 1].T
    np.testing.assert_allclose(e[5:].std(axis=0), prediction_error_std(A, sig), rtol=0.01)


def test_running_medians_equal_numpy_medians_of_the_block_so_far(rng):
    """The sorted columns give exactly np.median of the pseudo-residuals seen so far."""
    est = NoiseEstimator(3)
    y = np.cumsum(rng.normal(0.0, 1.0, (300, 3)), axis=0) * 0.01 + rng.normal(0, 0.02, (300, 3))
    d = np.abs(y[2:] - 2.0 * y[1:-1] + y[:-2])
    scale = 1.0 / 0.6744897501960817 / np.sqrt(6.0)
    scales = []
    for k in range(300):
        est.update(y[k])
        done = k - 1  # pseudo-residuals seen: k - 1 from the third sample on
        if done < 1:
            continue
        fill = done % 64
        if fill == 0:  # a block completed at this sample
            scales.append(np.median(d[done - 64 : done], axis=0) * scale)
            expected = np.min(scales[-4:], axis=0) * _MIN_BIAS[min(len(scales), 4) - 1]
            np.testing.assert_array_equal(est.std, expected)
        elif not scales and fill >= 16:
            np.testing.assert_array_equal(est.std, np.median(d[:fill], axis=0) * scale)
    assert len(scales) == 4


def test_a_non_finite_measurement_is_refused_and_changes_nothing():
    from apc_gateway.control import MeasurementError

    est = NoiseEstimator(2)
    for k in range(20):
        est.update(np.array([0.01 * k, 0.0]))
    before = (est.samples, est.std.copy(), est.version)
    with pytest.raises(MeasurementError, match="noise estimator: y must be 2 finite values"):
        est.update(np.array([np.nan, 0.0]))
    assert (est.samples, est.version) == (before[0], before[2])
    np.testing.assert_array_equal(est.std, before[1])

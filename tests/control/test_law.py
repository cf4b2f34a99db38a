from __future__ import annotations

import numpy as np
import pytest
from conftest import random_stable_arx

from apc_gateway.control import (
    ActuatorLimits,
    ArxModel,
    DriverBlock,
    LawStatus,
    MimoApc,
    prediction_coefficients,
    solve_law,
)


@pytest.mark.parametrize(
    ("r", "s", "n", "m", "horizon"), [(2, 2, 2, 2, 4), (4, 4, 2, 2, 4), (3, 3, 3, 1, 7)]
)
def test_law_puts_prediction_on_the_desired_trajectory(rng, r, s, n, m, horizon):
    """Known model, no limits: y^(k+Np) of eq. (19) under the law's u equals y_d(k+Np)."""
    model = random_stable_arx(rng, r, s, n, m)
    T = 0.5
    driver = DriverBlock.first_order(2.0, T, horizon, outputs=r)
    ctrl = MimoApc(
        model, horizon=horizon, sample_time=T, driver=driver, offset="none", noise_filter_s=0.0
    )
    coeffs = prediction_coefficients(model, horizon)
    y_hist = np.zeros((n, r))
    u_past = np.zeros((m, s))
    for _ in range(25):
        y = y_hist[0] + 0.1 * rng.normal(size=r)  # an arbitrary measured output
        ysp = rng.normal(size=r)
        u = ctrl.step(y, ysp)
        y_hist = np.vstack([y, y_hist[:-1]])
        predicted = coeffs.predict(horizon, y_hist, u_past, u)
        desired = np.array(ctrl.diagnostics.desired)
        np.testing.assert_allclose(predicted, desired, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(
            desired,
            0.1**0 * np.exp(-T * horizon / 2.0) * y + (1 - np.exp(-T * horizon / 2.0)) * ysp,
            rtol=1e-12,
        )
        u_past = np.vstack([u, u_past[:-1]])


def test_square_solution_is_exact():
    H = np.array([[2.0, 1.0], [0.5, 3.0]])
    rhs = np.array([1.0, -2.0])
    u, rcond, status = solve_law(H, rhs, np.zeros(2))
    assert status is LawStatus.OK
    np.testing.assert_allclose(H @ u, rhs, rtol=1e-14)
    assert 0.1 < rcond <= 1.0


def test_more_outputs_than_inputs_is_least_squares(rng):
    H = rng.normal(size=(3, 2))
    rhs = rng.normal(size=3)
    u, _, status = solve_law(H, rhs, rng.normal(size=2))
    assert status is LawStatus.OK
    np.testing.assert_allclose(u, np.linalg.lstsq(H, rhs, rcond=None)[0], rtol=1e-10)


def test_more_inputs_than_outputs_is_minimum_move(rng):
    H = rng.normal(size=(2, 3))
    rhs = rng.normal(size=2)
    u_prev = rng.normal(size=3)
    u, _, status = solve_law(H, rhs, u_prev)
    assert status is LawStatus.OK
    np.testing.assert_allclose(H @ u, rhs, rtol=1e-10)
    # the move is orthogonal to the null space of H: the smallest move that satisfies (28)
    null = np.linalg.svd(H)[2][-1]
    assert abs(null @ (u - u_prev)) < 1e-10


def test_ill_conditioned_h_is_damped_around_the_last_input():
    H = np.array([[1.0, 1.0], [1.0, 1.0 + 1e-13]])
    rhs = np.array([1.0, 2.0])  # inconsistent along the weak direction
    u_prev = np.array([0.3, 0.3])
    u, rcond, status = solve_law(H, rhs, u_prev, rcond_min=1e-6)
    assert status is LawStatus.ILL_CONDITIONED
    assert rcond < 1e-6
    assert np.isfinite(u).all()
    assert np.max(np.abs(u - u_prev)) < 1.0  # an exact solve would move by ~1e13
    # the weak direction's gain is bounded by 1 / (2 lambda), lambda = sigma_max rcond_min
    smax = np.linalg.svd(H, compute_uv=False)[0]
    bound = np.linalg.norm(rhs - H @ u_prev) / (2 * smax * 1e-6)
    assert np.linalg.norm(u - u_prev) <= bound


def test_law_is_continuous_across_the_conditioning_threshold():
    """Two nearly equal models on either side of rcond_min give nearly equal inputs."""
    rhs = np.array([0.0, 1e-6])
    u_prev = np.zeros(2)
    rcond_min = 1e-6
    u_above, _, s_above = solve_law(np.diag([1.0, 1.01e-6]), rhs, u_prev, rcond_min)
    u_below, _, s_below = solve_law(np.diag([1.0, 0.99e-6]), rhs, u_prev, rcond_min)
    assert s_above is LawStatus.OK and s_below is LawStatus.ILL_CONDITIONED
    assert 0.4 < u_below[1] / u_above[1] < 0.6  # half the gain, not 1e-6 of it


@pytest.mark.parametrize(
    "H",
    [
        np.zeros((2, 2)),
        np.full((2, 2), np.nan),
        np.zeros((3, 2)),
        np.array([[np.inf, 0], [0, 1.0]]),
    ],
)
def test_singular_or_bad_h_keeps_the_last_input(H):
    u_prev = np.array([1.5, -0.5])
    u, rcond, status = solve_law(H, np.ones(H.shape[0]), u_prev)
    assert status is LawStatus.SINGULAR
    assert rcond == 0.0
    np.testing.assert_array_equal(u, u_prev)


def test_controller_with_zero_prior_model_never_outputs_nan():
    model = ArxModel(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)))  # no prior knowledge: H = 0
    ctrl = MimoApc(
        model,
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(3.0, 1.0, 4, outputs=2),
        limits=ActuatorLimits(0.0, 10.0, size=2),
        u0=[2.0, 3.0],
    )
    u = ctrl.step([1.0, 1.0], [2.0, 2.0])
    np.testing.assert_array_equal(u, [2.0, 3.0])
    assert ctrl.diagnostics.law_status == "singular"

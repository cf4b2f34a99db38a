"""The observer-polynomial predictor: exact for consistent data, quieter on noise."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_stable_arx

from apc_gateway.control import (
    ActuatorLimits,
    ArxModel,
    DriverBlock,
    FilteredPredictor,
    HorizonPredictor,
    MimoApc,
    ParameterError,
    observer_polynomial,
)


def _histories(model: ArxModel, u: np.ndarray, c: np.ndarray | None, pre: int):
    """Outputs and inputs with ``pre`` samples of rest at the model's own steady state for
    ``u[0]`` first: ``y[k]`` follows eq. (1) from ``y[k-1..]`` and ``u[k-1..]``."""
    r = model.r
    cc = np.zeros(r) if c is None else c
    y_ss = np.linalg.solve(np.eye(r) - model.A.sum(axis=0), model.B.sum(axis=0) @ u[0] + cc)
    us = np.vstack([np.tile(u[0], (pre, 1)), u])
    ys = np.tile(y_ss, (us.shape[0], 1))
    for k in range(pre, us.shape[0]):
        ys[k] = (
            cc
            + sum(model.A[i] @ ys[k - 1 - i] for i in range(model.n))
            + sum(model.B[i] @ us[k - 1 - i] for i in range(model.m))
        )
    return ys, us, y_ss


@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("order", [1, 3])
def test_filtered_free_response_equals_the_papers_for_consistent_data(rng, bias, order):
    for _ in range(10):
        r, s = int(rng.integers(1, 4)), int(rng.integers(1, 4))
        na, ma, Np = int(rng.integers(1, 4)), int(rng.integers(1, 4)), int(rng.integers(1, 8))
        mdl = random_stable_arx(rng, r, s, na, ma)
        c = rng.normal(size=r) if bias else None
        model = ArxModel(mdl.A, mdl.B, c)
        M = model.parameter_matrix()
        paper = HorizonPredictor(r, s, na, ma, Np, bias=bias)
        paper.update(M)
        obs = FilteredPredictor(r, s, na, ma, Np, observer_polynomial(2.0, 1.0, order), bias=bias)
        obs.update(M)
        np.testing.assert_allclose(obs.H, paper.H, rtol=1e-10, atol=1e-12)
        pre = 8
        ys, us, y_ss = _histories(model, rng.normal(size=(30, s)), c, pre)
        obs.reset(y_ss, us[0])
        for k in range(pre, ys.shape[0] - 1):
            obs.push_output(ys[k])
            x = np.concatenate(
                [ys[k - na + 1 : k + 1][::-1].ravel(), np.zeros(s)]
                + ([us[k - ma + 1 : k][::-1].ravel()] if ma > 1 else [])
                + ([np.ones(1)] if bias else [])
            )
            np.testing.assert_allclose(obs.free_response(), paper.K @ x, rtol=1e-8, atol=1e-9)
            obs.push_input(us[k])
            np.testing.assert_allclose(obs.one_step(M), ys[k + 1], rtol=1e-8, atol=1e-9)
            # the per-cycle form: the same prediction in one product
            np.testing.assert_allclose(obs.predict_next(), obs.one_step(M), rtol=1e-12, atol=1e-12)


def test_observer_polynomial_coefficients_and_checks():
    np.testing.assert_allclose(observer_polynomial(1.0, 1.0, 2), [-2 * np.exp(-1), np.exp(-2)])
    assert observer_polynomial(0.0, 1.0, 4).size == 0
    with pytest.raises(ParameterError):
        observer_polynomial(-1.0, 1.0)
    with pytest.raises(ParameterError):
        FilteredPredictor(1, 1, 1, 1, 2, [-1.5])  # unstable filter


def _tank_like() -> ArxModel:
    A = np.array([[[1.80, 0.03], [0.01, 1.80]], [[-0.81, -0.03], [-0.01, -0.81]]])
    B = np.array([[[0.11, 0.004], [0.003, 0.095]], [[-0.095, 0.0], [0.002, -0.08]]])
    return ArxModel(A, B)


def test_noise_filter_cuts_the_noise_gain_and_keeps_the_setpoint_response(rng):
    """The increments model of a tank-like plant, the model as the plant: the default
    filter cuts std(u) / std(noise) more than tenfold (measured 54 -> 3.9), the nominal
    step response is the paper law's to 1e-9."""
    model = _tank_like()

    def run(noise_filter_s, noise, sp):
        ctrl = MimoApc(
            model,
            horizon=4,
            sample_time=1.0,
            driver=DriverBlock.first_order(3.0, 1.0, 4, outputs=2),
            limits=ActuatorLimits(-50.0, 50.0, size=2),
            noise_filter_s=noise_filter_s,
        )
        abs_model = ctrl.prediction_model  # the plant: the absolute form of the model
        yh, uh = np.zeros((3, 2)), np.zeros((3, 2))
        noise_rng = np.random.default_rng(3)
        us, ys = [], []
        for _ in range(600):
            y_true = abs_model.predict_one(yh, uh)
            u = ctrl.step(y_true + noise * noise_rng.normal(size=2), sp)
            yh, uh = np.vstack([y_true, yh[:-1]]), np.vstack([u, uh[:-1]])
            us.append(u)
            ys.append(y_true)
        return np.array(us), np.array(ys)

    u0, _ = run(0.0, 0.002, np.zeros(2))
    u1, _ = run(None, 0.002, np.zeros(2))
    ratio0 = u0[100:].std(axis=0) / 0.002
    ratio1 = u1[100:].std(axis=0) / 0.002
    assert np.all(ratio1 < ratio0 / 10.0)
    _, y0 = run(0.0, 0.0, np.array([0.5, -0.2]))
    _, y1 = run(None, 0.0, np.array([0.5, -0.2]))
    np.testing.assert_allclose(y1, y0, atol=1e-9)

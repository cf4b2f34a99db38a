from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from apc_gateway.control import DriverBlock, ParameterError, ReferenceModel


def test_first_order_matches_the_closed_form():
    T, tau, Np = 1.0, 3.0, 4
    driver = DriverBlock.first_order(tau, T, Np, outputs=2)
    a = math.exp(-T / tau)
    y = np.array([[1.0, 2.0]])
    sp = np.array([[5.0, -1.0]])
    expected = a**Np * y[0] + (1 - a**Np) * sp[0]
    np.testing.assert_allclose(driver.desired(y, sp), expected, rtol=1e-14)


def test_second_order_equals_the_continuous_step_response_at_the_samples():
    T, tau, zeta = 0.1, 1.0, 0.7
    model = ReferenceModel.second_order(tau, zeta, T)
    _, step = scipy.signal.step(([1.0], [tau**2, 2 * zeta * tau, 1.0]), T=np.arange(0, 5, T))
    for Np in (1, 5, 20, 40):
        phi, delta = model.horizon_coefficients(Np)
        # from rest at 0 with the setpoint stepped to 1 at k (the past setpoint was 0)
        assert phi @ [0.0, 0.0] + delta[0] == pytest.approx(step[Np], abs=1e-9)


def test_driver_starts_from_the_measured_output_and_has_unit_gain():
    model = ReferenceModel.second_order(0.5, 1.0, 0.05)
    phi, delta = model.horizon_coefficients(10)
    assert phi.sum() + delta.sum() == pytest.approx(1.0, abs=1e-12)  # y = ysp stays put
    driver = DriverBlock([model, ReferenceModel.first_order(2.0, 0.05)], 10)
    y = np.array([[3.0, 3.0], [3.0, 3.0]])
    sp = np.array([[3.0, 3.0], [3.0, 3.0]])
    np.testing.assert_allclose(driver.desired(y, sp), [3.0, 3.0], rtol=1e-12)


@pytest.mark.parametrize(
    ("factory", "message"),
    [
        (lambda: ReferenceModel.first_order(-1.0, 1.0), "tau must be >= 0 s, got -1.0"),
        (lambda: ReferenceModel.first_order(1.0, 0.0), "sample_time must be > 0 s, got 0.0"),
        (lambda: ReferenceModel.second_order(1.0, 0.0, 0.1), "zeta must be > 0, got 0.0"),
        (lambda: ReferenceModel((0.5,), (0.2,)), "unit static gain"),
        (lambda: ReferenceModel((1.5,), (-0.5,)), "must be stable"),
    ],
)
def test_bad_reference_models_are_refused(factory, message):
    with pytest.raises(ParameterError, match=message):
        factory()

"""The drone model equals the difference equations of eqs. (39)-(42), sample for sample."""

from __future__ import annotations

import numpy as np
import pytest

from plant_emulators.models import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    DroneModel,
    ModelError,
    paper_drone_arx,
)


def _difference_equation(tf, u: np.ndarray) -> np.ndarray:
    """y(k) = -a1 y(k-1) - a2 y(k-2) + b1 u(k-1) + b2 u(k-2), from rest."""
    y = np.zeros(len(u) + 1)
    for k in range(1, len(u) + 1):
        y[k] = (
            -tf.a1 * y[k - 1]
            - (tf.a2 * y[k - 2] if k >= 2 else 0.0)
            + tf.b1 * u[k - 1]
            + (tf.b2 * u[k - 2] if k >= 2 else 0.0)
        )
    return y[1:]


def test_coefficients_are_those_of_the_paper():
    x, y, z, yaw = DRONE_TRANSFER_FUNCTIONS
    assert (x.b1, x.b2, x.a1, x.a2) == (0.01477, 0.01446, -1.939, 0.9391)  # eq. (39)
    assert (y.b1, y.b2, y.a1, y.a2) == (0.01477, 0.01446, -1.939, 0.9391)  # eq. (40)
    assert (z.b1, z.b2, z.a1, z.a2) == (0.00621, 0.005644, -1.751, 0.7505)  # eq. (41)
    assert (yaw.b1, yaw.b2, yaw.a1, yaw.a2) == (0.1137, 0.05722, -1.119, 0.119)  # eq. (42)
    assert DRONE_SAMPLE_TIME == 0.066


@pytest.mark.parametrize("axis", range(4))
def test_impulse_response_equals_the_difference_equation_exactly(axis):
    n = 200
    u = np.zeros((n, 4))
    u[0, axis] = 1.0  # a unit impulse on one command
    plant = DroneModel()
    out = np.array([plant.step(u[k]) for k in range(n)])
    expected = _difference_equation(DRONE_TRANSFER_FUNCTIONS[axis], u[:, axis])
    np.testing.assert_array_equal(out[:, axis], expected)
    others = [i for i in range(4) if i != axis]
    assert np.all(out[:, others] == 0.0)  # decoupled axes


def test_random_commands_and_clamping():
    rng = np.random.default_rng(0)
    u = rng.uniform(-1.5, 1.5, size=(300, 4))
    plant = DroneModel()
    out = np.array([plant.step(u[k]) for k in range(300)])
    for axis, tf in enumerate(DRONE_TRANSFER_FUNCTIONS):
        expected = _difference_equation(tf, np.clip(u[:, axis], -1.0, 1.0))
        np.testing.assert_allclose(out[:, axis], expected, rtol=0, atol=1e-12)
    assert plant.time == pytest.approx(300 * DRONE_SAMPLE_TIME)


def test_paper_controller_model_is_the_rounded_plant():
    A, B = paper_drone_arx()
    for axis, tf in enumerate(DRONE_TRANSFER_FUNCTIONS):
        assert A[0, axis, axis] == pytest.approx(-tf.a1, abs=5e-5)
        assert A[1, axis, axis] == pytest.approx(-tf.a2, abs=5e-5)
        assert B[0, axis, axis] == pytest.approx(tf.b1, abs=5e-5)
        assert B[1, axis, axis] == pytest.approx(tf.b2, abs=1e-4)


@pytest.mark.parametrize(
    ("u", "dt", "message"),
    [
        ([0, 0, 0], 0.066, r"drone commands must have shape \(4,\), got \(3,\)"),
        ([0, np.nan, 0, 0], 0.066, "drone commands must be finite"),
        ([0, 0, 0, 0], 0.1, "the drone model is discrete at T = 0.066 s, got dt = 0.1"),
    ],
)
def test_bad_inputs_are_refused(u, dt, message):
    with pytest.raises(ModelError, match=message):
        DroneModel().step(np.array(u, dtype=float), dt)

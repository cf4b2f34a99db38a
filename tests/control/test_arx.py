from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.control import ArxModel, DimensionError, incremental_to_absolute


def test_theta_round_trip_and_layout(rng):
    A = rng.normal(size=(2, 3, 3))
    B = rng.normal(size=(3, 3, 2))
    c = rng.normal(size=3)
    model = ArxModel(A, B, c)
    theta = model.to_theta()
    assert theta.shape == (3 * 2 + 2 * 3 + 1, 3)
    # eq. (37): Theta stacks A_1^T, ..., A_n^T, B_1^T, ..., B_m^T
    np.testing.assert_array_equal(theta[:3], A[0].T)
    np.testing.assert_array_equal(theta[3:6], A[1].T)
    np.testing.assert_array_equal(theta[6:8], B[0].T)
    np.testing.assert_array_equal(theta[-1], c)
    back = ArxModel.from_theta(theta, 3, 2, 2, 3)
    np.testing.assert_array_equal(back.A, A)
    np.testing.assert_array_equal(back.B, B)
    np.testing.assert_array_equal(back.c, c)


def test_predict_one_matches_equation_1(rng):
    model = ArxModel(rng.normal(size=(2, 2, 2)), rng.normal(size=(2, 2, 3)))
    yp, up = rng.normal(size=(2, 2)), rng.normal(size=(2, 3))
    expected = model.A[0] @ yp[0] + model.A[1] @ yp[1] + model.B[0] @ up[0] + model.B[1] @ up[1]
    np.testing.assert_allclose(model.predict_one(yp, up), expected, rtol=1e-14)


def test_incremental_model_equals_its_absolute_expansion(rng):
    A = rng.normal(size=(2, 2, 2)) * 0.2
    B = rng.normal(size=(2, 2, 2))
    A_abs, B_abs = incremental_to_absolute(A, B)
    absolute = ArxModel(A_abs, B_abs)
    u = rng.normal(size=(30, 2))
    y = absolute.simulate(u)
    y_full = np.vstack([np.zeros((3, 2)), y])  # y(k) = 0 for k <= 0
    u_full = np.vstack([np.zeros((3, 2)), u])
    dy = np.diff(y_full, axis=0)
    du = np.diff(u_full, axis=0)
    # Dy(k) = A1 Dy(k-1) + A2 Dy(k-2) + B1 Du(k-1) + B2 Du(k-2)
    for k in range(4, 30):
        rhs = A[0] @ dy[k - 1] + A[1] @ dy[k - 2] + B[0] @ du[k] + B[1] @ du[k - 1]
        np.testing.assert_allclose(dy[k], rhs, atol=1e-10)
    assert np.any(np.isclose(np.abs(absolute.poles()), 1.0))


@pytest.mark.parametrize(
    ("A", "B", "message"),
    [
        (
            np.zeros((2, 2, 3)),
            np.zeros((1, 2, 1)),
            r"A must have shape \(n, r, r\), got \(2, 2, 3\)",
        ),
        (
            np.zeros((1, 2, 2)),
            np.zeros((1, 3, 1)),
            r"B must have shape \(m, 2, s\), got \(1, 3, 1\)",
        ),
        (np.full((1, 1, 1), np.nan), np.zeros((1, 1, 1)), "A must contain only finite numbers"),
    ],
)
def test_bad_shapes_are_refused(A, B, message):
    with pytest.raises(ValueError, match=message):
        ArxModel(A, B)


def test_regressor_shape_error_names_the_argument():
    model = ArxModel(np.zeros((2, 2, 2)), np.zeros((1, 2, 2)))
    with pytest.raises(DimensionError, match=r"y_past must have shape \(2, 2\), got \(1, 2\)"):
        model.regressor(np.zeros((1, 2)), np.zeros((1, 2)))

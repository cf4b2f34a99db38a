"""Eq. (19) with the coefficients of eqs. (20)-(25) against direct simulation of eq. (1)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from apc_gateway.control import ArxModel, HorizonPredictor, prediction_coefficients


@st.composite
def cases(draw):
    r, s = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    n, m = draw(st.integers(1, 5)), draw(st.integers(1, 5))
    horizon = draw(st.integers(1, 10))
    seed = draw(st.integers(0, 2**32 - 1))
    bias = draw(st.booleans())
    return r, s, n, m, horizon, seed, bias


def _draw_model(rng, r, s, n, m, bias):
    # Scaled so that 10-step predictions stay O(1) without restricting the structure.
    A = rng.normal(size=(n, r, r)) / (n * np.sqrt(r))
    B = rng.normal(size=(m, r, s))
    c = rng.normal(size=r) if bias else None
    return ArxModel(A, B, c)


def _rel_err(a, b):
    return np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b)))


@settings(max_examples=200, deadline=None)
@given(cases())
def test_prediction_equals_direct_simulation(case):
    r, s, n, m, horizon, seed, bias = case
    rng = np.random.default_rng(seed)
    model = _draw_model(rng, r, s, n, m, bias)
    coeffs = prediction_coefficients(model, horizon)
    y_hist = rng.normal(size=(n, r))  # y(k), ..., y(k-n+1)
    u_past = rng.normal(size=(m, s))  # u(k-1), ..., u(k-m)
    u_hold = rng.normal(size=s)
    direct = model.simulate(np.tile(u_hold, (horizon, 1)), y_hist, u_past)
    for j in range(1, horizon + 1):
        predicted = coeffs.predict(j, y_hist, u_past, u_hold)
        assert _rel_err(predicted, direct[j - 1]) < 1e-9
    # H of eq. (27) is the sum of the first Markov parameters G_1^(i)
    np.testing.assert_allclose(coeffs.H, coeffs.G[:, 0].sum(axis=0), rtol=1e-12)


@settings(max_examples=200, deadline=None)
@given(cases())
def test_in_place_predictor_equals_reference_recursion(case):
    r, s, n, m, horizon, seed, bias = case
    rng = np.random.default_rng(seed)
    model = _draw_model(rng, r, s, n, m, bias)
    ref = prediction_coefficients(model, horizon)
    fast = HorizonPredictor(r, s, n, m, horizon, bias=bias)
    fast.update(model.parameter_matrix())
    # Second update with another model must not keep anything of the first.
    model = _draw_model(rng, r, s, n, m, bias)
    ref = prediction_coefficients(model, horizon)
    fast.update(model.parameter_matrix())
    scale = max(1.0, np.abs(ref.E).max(), np.abs(ref.G).max())
    K_ref = np.concatenate(
        [np.concatenate(list(ref.E[-1]), axis=1), np.concatenate(list(ref.G[-1]), axis=1)]
        + ([ref.d[-1].reshape(-1, 1)] if bias else []),
        axis=1,
    )
    assert np.max(np.abs(fast.K - K_ref)) / scale < 1e-12
    assert _rel_err(fast.H, ref.H) < 1e-12
    # free response + H u equals the direct simulation at k + Np
    y_hist = rng.normal(size=(n, r))
    u_past = rng.normal(size=(m, s))
    u_hold = rng.normal(size=s)
    x0 = np.concatenate(
        [y_hist.ravel(), np.zeros(s), u_past[:-1].ravel()] + ([np.ones(1)] if bias else [])
    )
    direct = model.simulate(np.tile(u_hold, (horizon, 1)), y_hist, u_past)[-1]
    assert _rel_err(fast.free_response(x0) + fast.H @ u_hold, direct) < 1e-9


def test_coefficients_of_a_known_siso_model():
    # y(k) = a y(k-1) + b u(k-1): E^(j) = a^j, G_1^(j) = a^(j-1) b, H = b (1 + a + ... )
    a, b = 0.5, 2.0
    coeffs = prediction_coefficients(ArxModel([[[a]]], [[[b]]]), 3)
    np.testing.assert_allclose(coeffs.E[:, 0, 0, 0], [0.5, 0.25, 0.125])
    np.testing.assert_allclose(coeffs.G[:, 0, 0, 0], [2.0, 1.0, 0.5])
    np.testing.assert_allclose(coeffs.H, [[3.5]])

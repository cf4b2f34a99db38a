"""The bounded law, the constraint-aware driver's scales and the operating limits."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from apc_gateway.control import (
    ActuatorLimits,
    ArxModel,
    DriverBlock,
    MimoApc,
    OperatingLimits,
    ParameterError,
    approach_scale,
    at_limits,
    bounded_law,
    clamp_setpoints,
    input_box,
)


def test_bounded_law_is_the_bounded_least_squares_optimum(rng):
    """Against scipy's bounded least squares on 200 random problems, r, s in 1..4."""
    for _ in range(200):
        r, s = int(rng.integers(1, 5)), int(rng.integers(1, 5))
        H = rng.normal(size=(r, s))
        rhs = 3.0 * rng.normal(size=r)
        u_prev = rng.uniform(-0.5, 0.5, size=s)
        lo, hi = -np.ones(s), np.ones(s)
        w = rng.uniform(0.5, 3.0, size=r)
        delta = 1e-3
        sol = bounded_law(H, rhs, u_prev, lo, hi, w, delta)
        J = np.vstack([w[:, None] * H, delta * np.eye(s)])
        b = np.concatenate([w * rhs, delta * u_prev])
        ref = lsq_linear(J, b, bounds=(lo, hi), tol=1e-12, lsmr_tol="auto").x
        cost = np.sum((J @ sol.u - b) ** 2)
        cost_ref = np.sum((J @ ref - b) ** 2)
        assert np.all(sol.u >= lo) and np.all(sol.u <= hi)
        assert cost <= cost_ref * (1 + 1e-9) + 1e-12
        assert sol.iterations <= 4 * s + 8


def test_spare_freedom_meets_both_outputs_with_one_input_saturated():
    """r = 2 < s = 3: the third input takes over from the saturated first one."""
    H = np.array([[1.0, 0.2, 0.5], [0.1, 1.0, 0.4]])
    rhs = np.array([1.4, 0.1])  # the exact minimum-norm move needs u1 = 1.22 > 1
    sol = bounded_law(H, rhs, np.zeros(3), -np.ones(3), np.ones(3), np.ones(2), 1e-6)
    assert sol.fixed[0] and sol.u[0] == 1.0
    np.testing.assert_allclose(H @ sol.u, rhs, atol=1e-5)


def test_priority_decides_which_output_gives_way():
    H = np.array([[1.0, 0.3], [0.4, 1.0]])
    rhs = np.array([1.0, 1.6])  # needs u = (0.59, 1.36): u2 above its limit 1
    res = {}
    for w in ((10.0, 1.0), (1.0, 10.0)):
        sol = bounded_law(H, rhs, np.zeros(2), -np.ones(2), np.ones(2), np.array(w), 1e-6)
        res[w] = np.abs(H @ sol.u - rhs)
    assert res[(10.0, 1.0)][0] < 0.002  # output 1 first: met (measured 0.0013)
    assert res[(1.0, 10.0)][1] < res[(10.0, 1.0)][1] - 0.1  # output 2 first: 0.20 vs 0.32
    assert res[(1.0, 10.0)][0] > res[(10.0, 1.0)][0] + 0.2  # and output 1 gives way


def test_approach_scale_slows_decoupled_outputs_independently_and_coupled_jointly():
    u_stop = np.zeros(2)
    approach = np.array([1.0, 1.0])
    lo, hi = -np.ones(2), np.ones(2)
    beta = approach_scale(np.diag([4.0, 0.5]), u_stop, approach, np.ones(2, bool), lo, hi)
    np.testing.assert_allclose(beta, [0.25, 1.0])  # only the first axis is slowed
    F = np.array([[2.0, 1.0], [1.0, 2.0]])
    beta = approach_scale(F, u_stop, approach, np.ones(2, bool), lo, hi)
    np.testing.assert_allclose(beta, [1 / 3, 1 / 3])  # coupled: the move's direction kept
    assert np.all(np.abs(F @ (beta * approach)) <= 1 + 1e-12)
    # an output that is not constraint-aware keeps its approach; nothing feasible -> None
    assert approach_scale(F, u_stop, approach, np.array([True, False]), lo, hi) is None
    assert approach_scale(F, np.array([3.0, 0.0]), approach, np.ones(2, bool), lo, hi) is None


def test_input_box_and_at_limits():
    lim = ActuatorLimits(0.0, 10.0, rate_max=1.0, size=2)
    lo, hi = input_box(lim, np.array([0.5, 5.0]), 1.0)
    np.testing.assert_allclose(lo, [0.0, 4.0])
    np.testing.assert_allclose(hi, [1.5, 6.0])
    lo, hi = input_box(lim, np.array([0.5, 5.0]), 1.0, margin=0.02)
    np.testing.assert_allclose(lo, [0.2, 4.02])
    np.testing.assert_allclose(hi, [1.48, 5.98])
    u_prev = np.array([0.5, 5.0])
    assert at_limits(np.array([0.0, 5.5]), u_prev, lim, 1.0).tolist() == [True, False]
    assert at_limits(np.array([0.3, 6.0]), u_prev, lim, 1.0).tolist() == [False, True]


def test_clamp_setpoints_reports_what_it_clamped():
    out = clamp_setpoints([1.0, 9.0, 5.0], [2.0, -np.inf, 0.0], [8.0, 8.5, np.inf])
    np.testing.assert_array_equal(out.values, [2.0, 8.5, 5.0])
    assert out.clamped.tolist() == [True, True, False] and out.any
    np.testing.assert_array_equal(out.requested, [1.0, 9.0, 5.0])
    with pytest.raises(ParameterError):
        clamp_setpoints([1.0], [2.0], [1.0])
    with pytest.raises(ParameterError):
        OperatingLimits([3.0, 0.0], [2.0, 1.0], size=2)


def _plant_2x2() -> ArxModel:
    return ArxModel(np.array([[[0.8, 0.0], [0.0, 0.7]]]), np.array([[[0.2, 0.08], [0.1, 0.3]]]))


def _run_2x2(priority, sp, limits=None, operating=None, steps=300):
    model = _plant_2x2()
    ctrl = MimoApc(
        model,
        horizon=3,
        sample_time=1.0,
        driver=DriverBlock.first_order(2.0, 1.0, 3, outputs=2),
        limits=ActuatorLimits(-1.0, 1.0, size=2) if limits is None else limits,
        offset="none",
        priority=priority,
        operating_limits=operating,
    )
    y, u = np.zeros(2), np.zeros(2)
    for _ in range(steps):
        y = model.A[0] @ y + model.B[0] @ u
        u = ctrl.step(y, sp)
    return y, u, ctrl


def test_controller_priority_decides_which_output_yields_at_steady_state():
    """Static gain [[1, 0.4], [1/3, 1]]: setpoints (1, 1.5) need u2 = 1.35 > 1. With y1
    first the loop holds y1 (u1 = 0.6, y2 = 1.2); with y2 first it drives u1 to its limit
    to bring y2 as close as the pumps allow (1.33) and y1 gives way (1.4)."""
    sp = np.array([1.0, 1.5])
    y1_first, u_a, ctrl = _run_2x2((10.0, 1.0), sp)
    y2_first, u_b, _ = _run_2x2((1.0, 10.0), sp)
    assert abs(y1_first[0] - 1.0) < 2e-3 and u_a[1] == pytest.approx(1.0)
    assert abs(y2_first[1] - 1.5) < abs(y1_first[1] - 1.5) - 0.1
    assert abs(y2_first[0] - 1.0) > 0.3 and u_b.tolist() == pytest.approx([1.0, 1.0])
    assert ctrl.diagnostics.saturated == (False, True)


def test_operating_limits_clamp_the_setpoint_and_the_diagnostics_say_so():
    ops = OperatingLimits([-np.inf, -0.5], [np.inf, 0.4], size=2)
    y, _, ctrl = _run_2x2((1.0, 1.0), np.array([0.5, 0.8]), operating=ops)
    assert ctrl.diagnostics.setpoint_clamped == (False, True)
    np.testing.assert_allclose(y, [0.5, 0.4], atol=1e-6)
    clamp = ctrl.clamp_setpoints([0.5, 0.8])
    assert clamp.clamped.tolist() == [False, True] and clamp.values[1] == 0.4
    ctrl.set_operating_limits([-np.inf, -np.inf], [np.inf, np.inf])
    assert not ctrl.clamp_setpoints([0.5, 0.8]).any

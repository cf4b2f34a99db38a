from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.control import (
    ActuatorLimits,
    ParameterError,
    iae,
    ise,
    itae,
    overshoot,
    settling_time,
)


def test_rate_then_range():
    lim = ActuatorLimits([0.0, -1.0], [10.0, 1.0], rate_max=[1.0, np.inf], size=2)
    u = lim.apply(np.array([5.0, 3.0]), np.array([2.0, 0.0]), 0.5)
    np.testing.assert_array_equal(u, [2.5, 1.0])

    # a previous input outside the range (manual value) still gives an in-range result
    u = lim.apply(np.array([12.0, 0.0]), np.array([11.0, 0.0]), 0.5)
    assert u[0] == 10.0


def test_bad_limits():
    with pytest.raises(ParameterError, match=r"u_min\[1\] = 2.0 is above u_max\[1\] = 1.0"):
        ActuatorLimits([0.0, 2.0], [1.0, 1.0], size=2)
    with pytest.raises(ParameterError, match=r"rate_max\[0\] must be > 0, got 0.0"):
        ActuatorLimits(0.0, 1.0, rate_max=0.0, size=1)


def test_indices_are_scaled_sums():
    T = 0.5
    y = np.array([[0.0, 1.0], [0.5, 1.0], [1.0, 1.0]])
    sp = np.array([1.0, 2.0])
    e = sp - y
    np.testing.assert_allclose(ise(y, sp, T), T * (e**2).sum(axis=0))
    np.testing.assert_allclose(iae(y, sp, T), T * np.abs(e).sum(axis=0))
    t = np.array([0.0, 0.5, 1.0])
    np.testing.assert_allclose(itae(y, sp, T), T * (t[:, None] * np.abs(e)).sum(axis=0))


def test_overshoot_and_settling():
    t = np.arange(0, 10, 0.1)
    y = 1 - np.exp(-t) * np.cos(3 * t)
    os_pct = overshoot(y, 0.0, 1.0)
    assert os_pct == pytest.approx(100 * (y.max() - 1.0), rel=1e-12)
    assert overshoot(-y, 0.0, -1.0) == pytest.approx(os_pct)
    ts = settling_time(t, y, 1.0, 0.02)
    assert np.all(np.abs(y[t >= ts] - 1.0) <= 0.02)
    assert np.abs(y[t < ts][-1] - 1.0) > 0.02
    assert settling_time(t, t, 1.0, 0.02) == float("inf")

"""Tests of the decentralised discrete PID baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from apc_gateway.baselines.pid import DecentralizedPid, PidGains
from apc_gateway.control import MeasurementError, ParameterError, overshoot


def _first_order_run(antiwindup: str, n: int = 600) -> np.ndarray:
    """PI on y(k+1) = a y + (1 - a) u (gain 1, tau 10 s, T = 0.1 s), u in [0, 1.5]."""
    T, a = 0.1, math.exp(-0.1 / 10.0)
    pid = DecentralizedPid([PidGains(kp=5.0, ti=5.0)], T, 0.0, 1.5, 0.0, antiwindup=antiwindup)
    y, ys = 0.0, []
    for _ in range(n):
        ys.append(y)
        u = pid.step([y], [1.0])[0]
        y = a * y + (1 - a) * u
    return np.array(ys)


@pytest.mark.parametrize("mode", ["back-calculation", "conditional"])
def test_antiwindup_prevents_overshoot_after_long_saturation(mode: str) -> None:
    with_aw = overshoot(_first_order_run(mode), 0.0, 1.0)
    without = overshoot(_first_order_run("none"), 0.0, 1.0)
    # The actuator sits at its limit for about 30 s (10 s to reach 1.0 with u <= 1.5).
    assert with_aw < 3.0
    assert without > with_aw + 10.0


def test_no_derivative_kick_and_pd_bias() -> None:
    pid = DecentralizedPid([PidGains(kp=2.0, td=1.0)], 0.1, u0=0.5)
    u0 = pid.step([0.0], [0.0])
    assert u0[0] == pytest.approx(0.5)
    # A setpoint step moves u by kp * e only (derivative acts on the measurement).
    assert pid.step([0.0], [1.0])[0] == pytest.approx(0.5 + 2.0)
    # A measurement step kicks the derivative, filtered: kp td N / (td + N T) = 10.
    assert pid.step([0.1], [1.0])[0] == pytest.approx(0.5 + 2.0 * 0.9 - 10.0 * 0.1)


def test_output_limits_and_vector_channels() -> None:
    pid = DecentralizedPid([PidGains(1.0, 10.0), PidGains(-3.0)], 1.0, [-1.0, 0.0], [1.0, 2.0])
    u = pid.step([0.0, 0.0], [5.0, 5.0])
    np.testing.assert_allclose(u, [1.0, 0.0])
    assert pid.diagnostics["limited"] == [True, True]


def test_track_is_bumpless() -> None:
    pid = DecentralizedPid([PidGains(kp=2.0, ti=4.0, td=0.5)], 0.5, 0.0, 10.0, 3.0)
    for _ in range(5):
        pid.track([1.0], [6.5])
    # Back in automatic with the measurement unchanged and the setpoint at y: no bump.
    assert pid.step([1.0], [1.0])[0] == pytest.approx(6.5)


def test_invalid_arguments() -> None:
    with pytest.raises(ParameterError):
        PidGains(kp=1.0, ti=0.0)
    with pytest.raises(ParameterError):
        DecentralizedPid([PidGains(1.0)], 0.0)
    pid = DecentralizedPid([PidGains(1.0)], 1.0)
    with pytest.raises(MeasurementError):
        pid.step([math.nan], [0.0])

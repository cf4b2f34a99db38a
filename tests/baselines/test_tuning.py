"""Tests of the baseline tuning: min-ITAE PD for the drone, Johansson's PI for the tank."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from apc_gateway.baselines.pid import DecentralizedPid, PidGains
from apc_gateway.baselines.tuning import (
    _RIGS,
    JOHANSSON_P_MINUS,
    diagonal_lag,
    johansson_pi,
    score_step,
    tune_pd_min_itae,
)
from apc_gateway.control import overshoot, settling_time
from plant_emulators.models import (
    DRONE_SAMPLE_TIME,
    QUADTANK_PARAMETER_SETS,
    DroneModel,
    QuadTankModel,
    equilibrium,
)

T = DRONE_SAMPLE_TIME
BOX = {"sample_time": T, "duration": 12.0, "u_min": -1.0, "u_max": 1.0}
X_STEPS = [1.0, 2.0]  # the x-axis step sizes of DRONE_WAYPOINTS


@pytest.fixture(scope="module")
def tuned_x():
    return tune_pd_min_itae(DroneModel, 0, X_STEPS, grid=7, **BOX)


def _score(gains: PidGains):
    scores = [score_step(DroneModel, 0, s, gains, **BOX) for s in X_STEPS]
    return sum(s.itae for s in scores), max(s.overshoot for s in scores)


def test_drone_pd_meets_overshoot_bound(tuned_x) -> None:
    assert tuned_x.overshoot <= 5.0
    assert math.isinf(tuned_x.gains.ti)
    assert tuned_x.gains.kp > 0 and tuned_x.gains.td > 0
    assert _score(tuned_x.gains) == pytest.approx((tuned_x.itae, tuned_x.overshoot))


def test_drone_pd_is_minimum_of_a_grid_around_it(tuned_x) -> None:
    g = tuned_x.gains
    for fk, fd in itertools.product((0.8, 0.9, 1.0, 1.1, 1.25), repeat=2):
        itae_v, os_v = _score(PidGains(kp=g.kp * fk, td=g.td * fd, n=g.n))
        if os_v <= 5.0:
            assert itae_v >= tuned_x.itae * (1 - 1e-6), (fk, fd, itae_v, tuned_x.itae)


def test_rig_copy_matches_emulator_parameter_sets() -> None:
    for name, (A, a, k, gam, kc, g, v) in _RIGS.items():
        p = QUADTANK_PARAMETER_SETS[name]
        assert (p.A, p.a, p.k, p.gamma, p.kc, p.g, p.v_nominal) == (A, a, k, gam, kc, g, v)
    # Johansson's P- time constants are 62 s and 90 s.
    np.testing.assert_allclose(diagonal_lag("johansson-minus")[1], [62.0, 90.0], atol=1.0)
    h = equilibrium(QUADTANK_PARAMETER_SETS["paper"], (2.5, 2.5))
    _, Tc = diagonal_lag("paper")
    np.testing.assert_allclose(Tc, 4.9 / 0.03 * np.sqrt(2 * h[:2] / 981.0))


def _tank_step(name: str, sample_time: float, gains, duration: float = 600.0):
    plant = QuadTankModel(QUADTANK_PARAMETER_SETS[name])
    y = plant.outputs()
    v0 = QUADTANK_PARAMETER_SETS[name].v_nominal
    pid = DecentralizedPid(gains, sample_time, 0.0, 10.0, v0, y0=y)
    sp = y + 0.25
    n = round(duration / sample_time)
    ys = np.empty((n, 2))
    for k in range(n):
        ys[k] = y
        y = plant.step(pid.step(y, sp), sample_time)
    return sample_time * np.arange(n), ys, sp


@pytest.mark.parametrize("sample_time", [1.0, 5.0])
def test_johansson_pi_tracks_on_p_minus(sample_time: float) -> None:
    assert johansson_pi("johansson-minus") == JOHANSSON_P_MINUS
    t, ys, sp = _tank_step("johansson-minus", sample_time, JOHANSSON_P_MINUS)
    for i in range(2):
        # Settles into a 2 % band of the step (no sustained oscillation) well inside 600 s.
        assert settling_time(t, ys[:, i], sp[i], 0.02 * 0.25) < 200.0
        assert overshoot(ys[:, i], ys[0, i], sp[i]) < 30.0


def test_rescaled_pi_tracks_on_paper_tank() -> None:
    gains = johansson_pi("paper")
    assert gains[0].ti < JOHANSSON_P_MINUS[0].ti  # the small rig is about 3x faster
    t, ys, sp = _tank_step("paper", 1.0, gains, duration=300.0)
    for i in range(2):
        assert settling_time(t, ys[:, i], sp[i], 0.02 * 0.25) < 100.0

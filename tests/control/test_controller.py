from __future__ import annotations

import numpy as np
import pytest
from conftest import random_stable_arx

from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DimensionError,
    DriverBlock,
    MeasurementError,
    MimoApc,
    StateError,
    overshoot,
)
from plant_emulators.models import DRONE_SAMPLE_TIME, DroneModel, paper_drone_arx

T = DRONE_SAMPLE_TIME
WAYPOINTS = np.array(
    [[1.0, 1.0, 1.0, 0.5], [2.0, -1.0, 1.5, 0.0], [0.0, 0.0, 0.5, -0.5], [-1.0, 2.0, 1.0, 1.0]]
)


def _drone_controller(adaptation=None):
    A, B = paper_drone_arx()
    return MimoApc(
        ArxModel(A, B),
        horizon=4,
        sample_time=T,
        driver=DriverBlock.first_order(0.3, T, 4, outputs=4),
        limits=ActuatorLimits(-1.0, 1.0, size=4),
        adaptation=adaptation,
        offset="none",
    )


def test_drone_flies_four_waypoints_without_overshoot():
    """The paper's case: fixed model (eqs. 43-47) on the plant of eqs. (39)-(42)."""
    ctrl = _drone_controller()
    plant = DroneModel()
    y = plant.outputs()
    seg = round(12.0 / T)
    start = np.zeros(4)
    for wp in WAYPOINTS:
        ys, us = [], []
        for _ in range(seg):
            u = ctrl.step(y, wp)
            assert np.isfinite(u).all() and np.all(np.abs(u) <= 1.0)
            y = plant.step(u, T)
            ys.append(y)
            us.append(u)
        ys = np.array(ys)
        for axis in range(4):
            if wp[axis] != start[axis]:
                assert overshoot(ys[:, axis], start[axis], wp[axis]) <= 2.0
        np.testing.assert_allclose(ys[-1], wp, atol=1e-3)  # reached each waypoint
        assert np.any(np.abs(np.array(us)) == 1.0)  # the box was active (saturated moves)
        start = wp


def _affine_plant(rng):
    """A stable 2x2 ARX plant plus an operating-point offset: y = ARX(u) + y_off."""
    model = random_stable_arx(rng, 2, 2, 2, 2, radius=0.7)
    return model


def _run_affine(ctrl, model, y_offset, disturbance, k_dist, samples, rng, noise=0.0):
    n, m = model.n, model.m
    yh = np.zeros((n, 2))  # deviation outputs
    uh = np.zeros((m, 2))
    ysp = np.array([1.0, -0.5]) + y_offset
    out = []
    for k in range(samples):
        y_dev = model.predict_one(yh, uh)
        d = disturbance if k >= k_dist else 0.0
        y_meas = y_dev + y_offset + d + noise * rng.normal(size=2)
        u = ctrl.step(y_meas, ysp)
        yh = np.vstack([y_dev, yh[:-1]])
        uh = np.vstack([u, uh[:-1]])
        out.append(y_meas - ysp)
    return np.array(out)


@pytest.mark.parametrize("offset", ["bias", "delta"])
def test_offset_free_tracking_on_an_affine_plant_with_a_step_disturbance(rng, offset):
    model = _affine_plant(rng)
    y_offset = np.array([5.0, 3.0])
    disturbance = np.array([0.4, -0.3])
    driver = DriverBlock.first_order(2.0, 1.0, 4, outputs=2)
    # The covariance reset of section 3 fires when the disturbance makes the prediction
    # error jump, so the constant term re-adapts at once.
    adaptation = AdaptationSettings(forgetting=0.995, p0=100.0, reset_threshold=0.1)
    ctrl = MimoApc(
        model,
        horizon=4,
        sample_time=1.0,
        driver=driver,
        adaptation=adaptation,
        offset=offset,
        y0=y_offset,
        u0=np.zeros(2),
    )
    err = _run_affine(ctrl, model, y_offset, disturbance, 150, 400, rng)
    assert np.max(np.abs(err[130:150])) < 1e-3  # settled before the disturbance
    assert np.max(np.abs(err[150])) > 0.1  # the disturbance hit
    assert np.max(np.abs(err[-20:])) < 1e-3  # and was removed
    if offset == "bias":
        assert ctrl.estimator.resets >= 1


def test_without_a_remedy_the_offset_stays(rng):
    model = _affine_plant(rng)
    y_offset = np.array([5.0, 3.0])
    driver = DriverBlock.first_order(2.0, 1.0, 4, outputs=2)
    ctrl = MimoApc(model, horizon=4, sample_time=1.0, driver=driver, offset="none", y0=y_offset)
    err = _run_affine(ctrl, model, y_offset, np.array([0.4, -0.3]), 150, 400, rng)
    assert np.max(np.abs(err[-20:])) > 0.05


def test_delta_form_is_offset_free_with_a_fixed_wrong_model(rng):
    model = _affine_plant(rng)
    wrong = ArxModel(model.A, model.B * 1.3)
    driver = DriverBlock.first_order(2.0, 1.0, 4, outputs=2)
    ctrl = MimoApc(wrong, horizon=4, sample_time=1.0, driver=driver, offset="delta", y0=[5.0, 3.0])
    err = _run_affine(ctrl, model, np.array([5.0, 3.0]), np.array([0.4, -0.3]), 150, 400, rng)
    assert np.max(np.abs(err[-20:])) < 1e-3


def test_model_learns_from_the_clipped_input_not_the_law_output(rng):
    """Identification with a tight box: the estimate converges only if MRLS sees the
    input the plant actually got."""
    model = random_stable_arx(rng, 2, 2, 2, 2, radius=0.6)
    prior = ArxModel(model.A * 0.5, model.B * 0.5)
    ctrl = MimoApc(
        prior,
        horizon=3,
        sample_time=1.0,
        driver=DriverBlock.first_order(0.5, 1.0, 3, outputs=2),
        limits=ActuatorLimits(-0.3, 0.3, size=2),
        # noise-free identification from random moves: no noise dead zone (the output is
        # not smooth at the sampling rate, see docs/control.md)
        adaptation=AdaptationSettings(
            forgetting=1.0, p0=1e4, dead_zone_sigma=0.0, excitation_sigma=0.0
        ),
        offset="none",
        saturation_aware=False,  # clip only: the law's output is then never applied
    )
    yh = np.zeros((2, 2))
    uh = np.zeros((2, 2))
    clipped = 0
    for k in range(600):
        ysp = np.array([3.0, -3.0]) if (k // 15) % 2 else np.array([-3.0, 3.0])
        y = model.predict_one(yh, uh)
        u = ctrl.step(y, ysp)
        clipped += int(any(ctrl.diagnostics.limited))
        assert np.all(np.abs(u) <= 0.3)
        yh = np.vstack([y, yh[:-1]])
        uh = np.vstack([u, uh[:-1]])
    assert clipped > 300
    err = np.max(np.abs(ctrl.model.to_theta() - model.to_theta()))
    assert err < 1e-3


def test_track_learns_from_the_manual_input(rng):
    model = random_stable_arx(rng, 2, 2, 2, 2)
    ctrl = MimoApc(
        ArxModel(np.zeros((2, 2, 2)), np.zeros((2, 2, 2))),
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(2.0, 1.0, 4, outputs=2),
        adaptation=AdaptationSettings(p0=1e4, dead_zone_sigma=0.0, excitation_sigma=0.0),
        offset="none",
    )
    yh, uh = np.zeros((2, 2)), np.zeros((2, 2))
    for _ in range(300):
        u = rng.choice([-1.0, 1.0], size=2)  # the operator's moves
        y = model.predict_one(yh, uh)
        ctrl.track(y, u)
        yh = np.vstack([y, yh[:-1]])
        uh = np.vstack([u, uh[:-1]])
    assert np.max(np.abs(ctrl.model.to_theta() - model.to_theta())) < 1e-3
    np.testing.assert_array_equal(ctrl.u, uh[0])


def test_rate_limit_bounds_each_move():
    ctrl = MimoApc(
        ArxModel([[[0.9]]], [[[0.5]]]),
        horizon=2,
        sample_time=0.5,
        driver=DriverBlock.first_order(0.0, 0.5, 2, outputs=1),
        limits=ActuatorLimits(0.0, 10.0, rate_max=2.0, size=1),
        u0=[1.0],
        y0=[5.0],
        offset="none",
    )
    u = ctrl.step([5.0], [50.0])
    assert u[0] == pytest.approx(2.0)  # 1 V + 2 V/s * 0.5 s
    assert ctrl.diagnostics.limited == (True,)
    assert ctrl.diagnostics.u_law[0] > 2.0


@pytest.mark.parametrize(
    ("y", "ysp", "error", "message"),
    [
        ([np.nan, 0, 0, 0], [0, 0, 0, 0], MeasurementError, r"y\[0\] is not a finite number: nan"),
        ([0, 0, np.inf, 0], [0, 0, 0, 0], MeasurementError, r"y\[2\] is not a finite number: inf"),
        ([0, 0, 0, 0], [0, np.nan, 0, 0], MeasurementError, r"ysp\[1\] is not a finite number"),
        ([0, 0, 0], [0, 0, 0, 0], DimensionError, r"y must have shape \(4,\), got \(3,\)"),
    ],
)
def test_bad_measurements_raise_and_change_nothing(y, ysp, error, message):
    ctrl = _drone_controller(AdaptationSettings(forgetting=0.99))
    ctrl.step(np.zeros(4), WAYPOINTS[0])
    before = ctrl.state()
    with pytest.raises(error, match=message):
        ctrl.step(y, ysp)
    after = ctrl.state()
    np.testing.assert_array_equal(after["x"], before["x"])
    np.testing.assert_array_equal(after["estimator"]["theta"], before["estimator"]["theta"])
    assert after["sample"] == before["sample"]


def test_state_round_trip_gives_identical_next_input(rng):
    ctrl = _drone_controller(AdaptationSettings(forgetting=0.99, p0=10.0))
    plant = DroneModel()
    y = plant.outputs()
    for _ in range(50):
        y = plant.step(ctrl.step(y, WAYPOINTS[0]) + 0.1 * rng.normal(size=4), T)
    other = _drone_controller(AdaptationSettings(forgetting=0.99, p0=10.0))
    other.restore(ctrl.state())
    np.testing.assert_allclose(other.step(y, WAYPOINTS[1]), ctrl.step(y, WAYPOINTS[1]), rtol=1e-12)


def test_restore_refuses_another_structure():
    ctrl = _drone_controller()
    state = dict(ctrl.state())
    state["structure"] = {**state["structure"], "horizon": 5}
    with pytest.raises(StateError, match="stored controller structure"):
        ctrl.restore(state)


def test_bumpless_transfer_from_manual_to_auto(rng):
    model = random_stable_arx(rng, 2, 2, 2, 2)
    ctrl = MimoApc(
        model,
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(2.0, 1.0, 4, outputs=2),
        limits=ActuatorLimits(-10.0, 10.0, size=2),
        offset="none",
    )
    yh, uh = np.zeros((2, 2)), np.zeros((2, 2))
    u_manual = np.array([0.7, -0.4])
    for _ in range(5):  # manual, with the plant still moving
        y = model.predict_one(yh, uh)
        ctrl.track(y, u_manual)
        yh, uh = np.vstack([y, yh[:-1]]), np.vstack([u_manual, uh[:-1]])
    ysp = np.array([2.0, 1.0])
    y = model.predict_one(yh, uh)
    reference = MimoApc(
        model,
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(2.0, 1.0, 4, outputs=2),
        offset="none",
    )
    reference.restore(ctrl.state())
    jump = np.max(np.abs(reference.step(y, ysp) - u_manual))
    assert jump > 0.1  # without the transfer the first automatic input would step
    ctrl.begin_bumpless_transfer(10)
    u = ctrl.step(y, ysp)
    np.testing.assert_allclose(u, u_manual, rtol=0, atol=1e-12)  # no step at the switch
    us = [u]
    for _ in range(40):
        yh, uh = np.vstack([y, yh[:-1]]), np.vstack([us[-1], uh[:-1]])
        y = model.predict_one(yh, uh)
        us.append(ctrl.step(y, ysp))
    moves = np.abs(np.diff(np.array(us), axis=0))
    assert moves[:10].max() < jump  # the offset fades in smaller moves
    np.testing.assert_allclose(y, ysp, atol=1e-3)  # and tracking is unchanged afterwards


def test_bias_mode_keeps_the_prior_models_constant_term():
    model = ArxModel([[[0.9]]], [[[0.5]]], c=[3.0])  # at rest y = 30 at u = 0
    ctrl = MimoApc(
        model,
        horizon=2,
        sample_time=1.0,
        offset="bias",
        driver=DriverBlock.first_order(1.0, 1.0, 2, outputs=1),
    )
    assert ctrl.estimator.theta[-1, 0] == pytest.approx(3.0)

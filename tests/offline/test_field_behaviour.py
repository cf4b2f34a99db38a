"""Issue 11's tests: the controller of the shipped tank loop file in field conditions.

Every run is offline and deterministic (seeded noise), faster than real time; the
figures in the docstrings are the measured ones (`apc_gateway.offline.field`,
docs/results.md "Field behaviour").
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from apc_gateway.config.loader import load_loop_config
from apc_gateway.control import ArxModel, DriverBlock, MimoApc
from apc_gateway.offline import field
from apc_gateway.offline.loop_sim import make_plant, simulate_loop
from apc_gateway.offline.scenario import load_scenario
from apc_gateway.runtime.controller_factory import build_controller
from plant_emulators.models.arx_plant import ArxPlant

PAPER_STEPS_ISE_BEFORE = 2.9335  # docs/results.md, min-phase-paper, before this issue


@pytest.mark.parametrize("noise", [0.002, 0.005])
def test_quiet_operation_does_not_drift_and_the_next_step_is_clean(noise: float) -> None:
    """6000 s at the operating point: no B entry moves (measured 0.0 %, no sample fitted;
    before: B_11 0.112 -> 0.28 / 0.41); the +0.5 V step after it overshoots 0.8 / 1.9 %
    (before: 33.6 % at 5 mV), like a fresh controller's."""
    d = field.drift_test(noise, seconds=6000)
    assert d["b_drift_max"] <= 0.20
    assert d["overshoot_pct"] <= 5.0
    assert d["ise"] <= 1.1 * d["fresh_ise"]


def test_the_valve_change_scenario_recovers_within_the_current_figures() -> None:
    """`tank-valve-30s` (2 mV, the live loop and the shipped file): the levels never leave
    the 2 % band after the valve change (as before) and are back within 0.05 V after 6 s
    (0 s before: the noise filter answers the load change a few seconds later)."""
    cfg = load_loop_config(field.TANK_CONFIG)
    sc = load_scenario("tank-valve-30s")
    res, _ = asyncio.run(simulate_loop(cfg, sc, make_plant(sc)))
    k, end = 30, 100  # the valve at 30 s, the next event at 100 s
    err = np.abs(res.y[k:end] - res.ysp[k:end])
    assert np.all(err <= 0.02 * np.abs(res.ysp[k:end]))
    back = np.flatnonzero(~np.all(err <= 0.05, axis=1))
    assert (0 if back.size == 0 else back[-1] + 1) <= 10
    assert err.max() < 0.1  # measured 0.077 V


def test_the_covariance_reset_still_fires_at_the_valve_change_and_the_loop_re_adapts() -> None:
    """Noise-free, reset threshold 0.02 V: the valve change's one-step error (0.025 V)
    resets the covariance and the estimator fits the samples that follow."""
    cfg = load_loop_config(field.TANK_CONFIG)
    adapt = cfg.controller.adaptation.model_copy(update={"reset_threshold": 0.02})
    cfg = cfg.model_copy(
        update={"controller": cfg.controller.model_copy(update={"adaptation": adapt})}
    )
    plant, y = field._tank(0.0, 1)
    ctrl = build_controller(cfg, y, field._U0)
    y0 = y.copy()
    for k in range(200):
        if k == 30:
            plant.set_flow_ratios(0.6)
            before = ctrl.estimator.fits
        y = plant.step(ctrl.step(y, y0 + (0.5 if k >= 100 else 0.0)), 1.0)
    events = ctrl.drain_events()
    resets = [e for e in events if e.kind == "covariance_reset" and e.cause == "prediction_error"]
    assert resets and 30 <= resets[0].sample <= 40
    assert ctrl.estimator.fits > before
    assert np.abs(y - (y0 + 0.5)).max() < 0.02


@pytest.mark.parametrize("noise", [0.002, 0.005])
def test_sensor_noise_reaches_the_pumps_no_more_than_1p5_times_the_pi(noise: float) -> None:
    """std(u) / std(noise) 3.80 / 4.62 against the PI's 2.95 / 4.31 (before: 15.5 / 16.6
    adaptive, 52 / 64 frozen)."""
    r = field.noise_ratio(noise)
    assert np.all(np.array(r["apc"]) <= 1.5 * np.array(r["pi"]))


def test_the_paper_steps_cost_at_most_15_percent_more_ise() -> None:
    """Total ISE of `min-phase-paper` 2.97 against 2.93 before (+1.2 %)."""
    total, _, _ = field._paper_steps_ise()
    assert total <= 1.15 * PAPER_STEPS_ISE_BEFORE


def test_saturation_holds_y1_and_does_not_wind_up() -> None:
    """(6.5, 1.0) V: y1 0.0002 V off, v2 on its limit 0 V; back within 2 % after 18 s."""
    d = field.saturation_case()
    assert abs(d["y1_error_V"]) <= 0.002
    assert d["v2_V"] == 0.0
    assert d["return_within_2pct_s"] <= 18.0


def test_constraint_aware_driver_removes_saturation_time() -> None:
    """Drone (fixed model): 3.37 -> 0 s saturated, ISE +1.9 %; tank +2 V steps: 9 -> 0 s,
    ISE +2.0 %; every command inside its limits."""
    rows = {(d["case"], d["constraint_aware"]): d for d in field.constraint_aware_saturation()}
    for case in ("drone mimo-apc", "tank +2 V steps"):
        off, on = rows[(case, False)], rows[(case, True)]
        assert off["saturation_s"] > 1.0
        assert on["saturation_s"] <= 0.5 * off["saturation_s"], case
        assert on["ise"] <= 1.10 * off["ise"], case
    for (case, _), d in rows.items():
        limit = 1.0 if case.startswith("drone") else 10.0
        assert d["u_abs_max"] <= limit + 1e-12, case
    adaptive = rows[("drone mimo-apc-adaptive", True)]
    assert adaptive["saturation_s"] < rows[("drone mimo-apc-adaptive", False)]["saturation_s"]


def _run_2x3(**options: object) -> list[tuple[np.ndarray, list[float]]]:
    from apc_gateway.control import overshoot

    A = np.array([[[0.6, 0.1], [0.05, 0.7]]])
    B = np.array([[[0.3, 0.1, 0.2], [0.05, 0.25, 0.15]]])
    plant = ArxPlant(A, B, 1.0, c=np.array([1.5, -0.8]))
    ctrl = MimoApc(
        ArxModel(A, B),
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(2.0, 1.0, 4, outputs=2),
        y0=plant.outputs(),
        **options,  # type: ignore[arg-type]
    )
    y, prev, out = plant.outputs(), plant.outputs(), []
    for sp in (np.array([5.0, 2.0]), np.array([3.0, 4.0])):
        ys = []
        for _ in range(120):
            y = plant.step(ctrl.step(y, sp))
            ys.append(y)
        arr = np.array(ys)
        out.append((arr[-1] - sp, [overshoot(arr[:, i], prev[i], sp[i]) for i in range(2)]))
        prev = sp
    return out


def test_two_outputs_three_inputs_with_an_offset_track_with_the_defaults() -> None:
    """The plant a new user tries: 2 outputs, 3 inputs, an output offset, the plant's own
    A and B as the prior, every other setting the default (the offset-free increments
    form, no adaptation): zero steady-state error, overshoot at most 0.2 %. The paper's
    form (``offset="none"``) settles 3.7 / 2.4 V off and overshoots 210 %."""
    for err, ovs in _run_2x3():
        np.testing.assert_allclose(err, 0.0, atol=1e-6)
        assert max(ovs) < 1.0
    err, ovs = _run_2x3(offset="none")[0]
    assert np.all(np.abs(err) > 1.0) and max(ovs) > 100.0


def test_loop_file_cv_limits_and_priorities_reach_the_controller() -> None:
    from pydantic import ValidationError

    from apc_gateway.config.models import OutputSignal

    cfg = load_loop_config(field.TANK_CONFIG)
    outputs = [
        cfg.outputs[0].model_copy(update={"operating_limits": (4.0, 6.0)}),
        cfg.outputs[1],
    ]
    cfg = cfg.model_copy(update={"outputs": outputs})
    ctrl = build_controller(cfg, np.array([5.48, 3.67]), field._U0)
    assert ctrl.priority.tolist() == [10.0, 1.0]  # the shipped file: y2 gives way
    clamp = ctrl.clamp_setpoints([7.0, 3.0])
    assert clamp.values.tolist() == [6.0, 3.0] and clamp.clamped.tolist() == [True, False]
    ctrl.step(np.array([5.48, 3.67]), np.array([7.0, 3.0]))
    assert ctrl.diagnostics.setpoint_clamped == (True, False)
    base = cfg.outputs[0].model_dump()
    with pytest.raises(ValidationError, match="outside the operating limits"):
        OutputSignal.model_validate({**base, "operating_limits": (6.0, 7.0)})
    with pytest.raises(ValidationError, match="must lie inside the range"):
        OutputSignal.model_validate({**base, "operating_limits": (-1.0, 7.0)})

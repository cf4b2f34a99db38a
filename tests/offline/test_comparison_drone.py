"""Tests of the drone control-quality comparison and the quality report.

The whole 48 s flight is cheap (about 2 s with the documented PD gains), so the bounds
below are checked on the same run the report is made of; the PD is not retuned here
(``tune=False``, the tuning itself is tested in ``tests/baselines/test_tuning.py``).

Measured values at the time of writing (x / y): MIMO-APC ITAE 59.0 / 78.9, PD 52.2 /
71.0, MPC oracle 50.5 / 69.8; MIMO-APC ISE 3.06 / 4.65, MPC oracle 2.90 / 4.46. The
paper's claim (MIMO-APC ITAE at least 39 % below PD) is NOT met on this flight: MIMO-APC
is 11-13 % worse than the tuned PD; the bounds assert what is true, with margin.

Scenario ``drone-waypoints-tuned-driver`` (driver tau tuned like the PD; measured at the
time of writing): taus 0.06802 s (x, y) and 0.033 s (z, yaw, the lower bound); tuning
about 1.3 s. Tuned MIMO-APC ITAE x / y / z / yaw 51.623 / 70.589 / 38.779 / 24.295,
overshoot 2.43 / 2.43 / 0.47 / 0 %; tuned adaptive ITAE 51.883 / 70.726 / 39.681 /
24.283, overshoot 7.31 / 7.31 / 1.01 / 18.64 % (above the 5 % the tuning enforced on
the fixed model).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from apc_gateway.control import MimoApc, ParameterError
from apc_gateway.offline import comparison_drone as cd
from apc_gateway.offline import drone_scenario, quality, run_closed_loop
from apc_gateway.offline.closed_loop import summarize
from plant_emulators.models import paper_drone_arx


@pytest.fixture(scope="module")
def main_run() -> tuple[list[cd.Row], dict]:
    traces: dict = {}
    return cd.run_drone_comparison(tune=False, traces=traces), traces


@pytest.fixture(scope="module")
def rows(main_run) -> dict[tuple[str, str], cd.Row]:
    return {(r.controller, r.output): r for r in main_run[0]}


@pytest.fixture(scope="module")
def tuned_run() -> tuple[list[cd.Row], dict]:
    traces: dict = {}
    return cd.run_drone_tuned_driver(tune=False, traces=traces), traces


@pytest.fixture(scope="module")
def tuned(tuned_run) -> dict[tuple[str, str], cd.Row]:
    return {(r.controller, r.output): r for r in tuned_run[0]}


@pytest.fixture(scope="module")
def runs():
    sp = cd.drone_setpoints()
    r_best = cd.tune_mpc_r()[0]
    return {
        c: cd.simulate(c, sp, pd_gains=cd.DOCUMENTED_PD_GAINS, mpc_r=r_best) for c in cd.CONTROLLERS
    }


def test_every_controller_and_output_is_scored_and_finite(rows) -> None:
    assert set(rows) == {(c, o) for c in cd.CONTROLLERS for o in ("x", "y", "z", "yaw")}
    for row in rows.values():
        assert row.scenario == "drone-waypoints"
        for v in (row.ise, row.iae, row.itae, row.overshoot_pct, row.steady_state_error):
            assert math.isfinite(v) and v >= 0.0


def test_commands_stay_in_the_box_and_trajectories_are_finite(runs) -> None:
    for name, res in runs.items():
        assert res.y.shape == (728, 4), name
        assert np.isfinite(res.y).all() and np.isfinite(res.u).all(), name
        assert res.u.min() >= -1.0 - 1e-12 and res.u.max() <= 1.0 + 1e-12, name


def test_every_controller_settles_on_every_waypoint(rows) -> None:
    for key, row in rows.items():
        assert row.steady_state_error < 5e-3, key
        assert row.overshoot_pct < 6.0, key


def test_mimo_apc_ise_within_10_percent_of_the_mpc_oracle(rows) -> None:
    # Target: within 15 %; measured 5.5 % (x) and 4.3 % (y).
    for axis in ("x", "y"):
        for ctrl in ("mimo-apc", "mimo-apc-adaptive"):
            assert rows[(ctrl, axis)].ise <= 1.10 * rows[("mpc-oracle", axis)].ise, (ctrl, axis)


def test_itae_against_pd_as_measured(rows) -> None:
    # The paper's target (MIMO-APC ITAE >= 39 % below PD) is missed: MIMO-APC is 11-13 %
    # above PD here. Assert the measured ordering with margin instead.
    for axis in ("x", "y"):
        pd_itae = rows[("pd", axis)].itae
        assert rows[("mimo-apc", axis)].itae <= 1.20 * pd_itae, axis
        assert rows[("mpc-oracle", axis)].itae <= pd_itae, axis


def test_mpc_oracle_has_the_least_ise(rows) -> None:
    for axis in ("x", "y", "z", "yaw"):
        best = rows[("mpc-oracle", axis)].ise
        for ctrl in cd.CONTROLLERS:
            assert best <= rows[(ctrl, axis)].ise * (1 + 1e-6), (ctrl, axis)


def test_adaptation_beats_the_same_wrong_prior_kept_fixed(rows) -> None:
    controller, plant, _ = drone_scenario()
    fixed = MimoApc(
        cd.wrong_prior(),
        horizon=4,
        sample_time=controller.sample_time,
        driver=controller.driver,
        limits=controller.limits,
    )
    res = run_closed_loop(fixed, plant, cd.drone_setpoints())
    fixed_ise = sum(o.ise for o in summarize(res))
    adaptive_ise = sum(rows[("mimo-apc-adaptive", o)].ise for o in ("x", "y", "z", "yaw"))
    # measured 0.85 % lower: the information gate keeps the first manoeuvre (before the
    # noise level is known) from being fitted, the delta form's integral action already
    # removes the wrong prior's offsets
    assert adaptive_ise < 0.995 * fixed_ise


def test_wrong_prior_is_thirty_percent_off() -> None:
    A, B = paper_drone_arx()
    prior = cd.wrong_prior()
    np.testing.assert_allclose(prior.B, 1.3 * B)
    # the near-unit pole of x is kept, the fast one slowed
    poles = np.sort(np.roots([1.0, -prior.A[0, 0, 0], -prior.A[1, 0, 0]]).real)
    true_poles = np.sort(np.roots([1.0, -A[0, 0, 0], -A[1, 0, 0]]).real)
    assert poles[1] == pytest.approx(true_poles[1])
    tau, tau_true = (-0.066 / np.log(p[0]) for p in (poles, true_poles))
    assert tau == pytest.approx(1.3 * tau_true)


def test_markdown_table_has_table_1_shape(rows) -> None:
    md = cd.markdown_table(list(rows.values()))
    lines = md.strip().splitlines()
    assert lines[0].startswith("| axis | controller | ISE | IAE | ITAE |")
    assert len(lines) == 2 + 2 * len(cd.CONTROLLERS)
    assert "| x | pd |" in md and "| y | mimo-apc |" in md


def test_run_quality_shape_registry_and_render(rows, monkeypatch) -> None:
    monkeypatch.setitem(
        quality.SCENARIOS, "fixture", lambda seed, traces, details: list(rows.values())
    )
    result = quality.run_quality(["fixture"])
    assert set(result) == {"rows", "robustness"}
    assert result["robustness"] == []
    assert len(result["rows"]) == 16
    assert set(result["rows"][0]) == {
        "scenario",
        "controller",
        "output",
        "ise",
        "iae",
        "itae",
        "overshoot_pct",
        "steady_state_error",
    }
    json.dumps(result)
    md = quality.render_results_md(result)
    assert "## Scenario `drone-waypoints`" in md and "| x | mimo-apc |" in md
    assert "Not measured yet" in md
    with pytest.raises(KeyError):
        quality.run_quality(["no-such-scenario"])
    assert "drone-waypoints" in quality.SCENARIOS
    assert "drone-waypoints-tuned-driver" in quality.SCENARIOS


# --- traces -------------------------------------------------------------------------


def test_run_drone_comparison_fills_traces_with_the_scored_runs(main_run) -> None:
    rows_list, traces = main_run
    assert list(traces) == list(cd.CONTROLLERS)
    for name, res in traces.items():
        assert res.y.shape == (728, 4)
        assert cd.rows_of(res, name) == [r for r in rows_list if r.controller == name]


def test_paper_tau_run_is_the_drone_scenario_run(runs) -> None:
    controller, plant, setpoints = drone_scenario()
    res = run_closed_loop(controller, plant, setpoints)
    np.testing.assert_array_equal(runs["mimo-apc"].y, res.y)
    np.testing.assert_array_equal(runs["mimo-apc"].u, res.u)


# --- tuned driver ---------------------------------------------------------------------

# Flight ITAE measured with DOCUMENTED_APC_TAUS (x, y, z, yaw).
TUNED_ITAE = {  # as measured (tuned taus, default controller settings)
    "mimo-apc": (51.635, 70.599, 38.761, 24.297),
    "mimo-apc-adaptive": (52.058, 71.698, 39.566, 23.803),
}
ADAPTIVE_OVERSHOOT = (12.29, 12.29, 4.47, 7.63)  # %, above the 5 % bound, as measured


def test_documented_taus_meet_the_overshoot_bound_and_beat_the_paper_tau() -> None:
    lo, hi = cd.APC_TAU_BOUNDS
    assert lo == pytest.approx(0.033) and hi == 3.0
    for axis, tau in enumerate(cd.DOCUMENTED_APC_TAUS):
        assert lo * (1 - 1e-9) <= tau <= hi, axis
        j, os_ = cd.score_apc_steps(axis, tau)
        j_paper, _ = cd.score_apc_steps(axis, cd.OUR_TAU)
        assert math.isfinite(j) and os_ <= 5.0, axis
        assert j < 0.9 * j_paper, axis  # measured 28-59 % below


def test_documented_x_tau_is_a_local_minimum_of_the_step_itae() -> None:
    tau = cd.DOCUMENTED_APC_TAUS[0]
    j = cd.score_apc_steps(0, tau)[0]
    assert j <= cd.score_apc_steps(0, 1.1 * tau)[0]
    assert j <= cd.score_apc_steps(0, tau / 1.1)[0]


def test_retuning_reproduces_the_documented_taus() -> None:
    taus = cd.tune_apc_driver()  # about 1.3 s
    assert taus[0] == taus[1]
    np.testing.assert_allclose(taus, cd.DOCUMENTED_APC_TAUS, rtol=1e-3)


def test_tune_apc_axis_rejects_bad_bounds_and_infeasible_bounds() -> None:
    with pytest.raises(ParameterError):
        cd.tune_apc_axis(3, bounds=(0.0, 1.0))
    with pytest.raises(ParameterError):
        cd.tune_apc_axis(3, overshoot_max=-1.0)


def test_tuned_rows_are_complete_finite_and_in_the_box(tuned_run, tuned) -> None:
    rows_list, traces = tuned_run
    assert set(tuned) == {(c, o) for c in cd.TUNED_CONTROLLERS for o in ("x", "y", "z", "yaw")}
    assert len(rows_list) == 8
    assert {r.scenario for r in rows_list} == {"drone-waypoints-tuned-driver"}
    assert cd.TUNED_CONTROLLERS == ("mimo-apc", "mimo-apc-adaptive")
    for row in rows_list:
        for v in (row.ise, row.iae, row.itae, row.overshoot_pct, row.steady_state_error):
            assert math.isfinite(v) and v >= 0.0
    assert list(traces) == list(cd.TUNED_CONTROLLERS)
    for res in traces.values():
        assert res.y.shape == (728, 4) and np.isfinite(res.y).all()
        assert res.u.min() >= -1.0 - 1e-12 and res.u.max() <= 1.0 + 1e-12


def test_tuned_driver_flight_as_measured(tuned) -> None:
    for ctrl, itaes in TUNED_ITAE.items():
        for i, axis in enumerate(("x", "y", "z", "yaw")):
            row = tuned[(ctrl, axis)]
            assert row.itae <= 1.05 * itaes[i], (ctrl, axis)
            assert row.steady_state_error < 5e-3, (ctrl, axis)
            if ctrl == "mimo-apc":
                assert row.overshoot_pct <= 5.0, axis
            else:
                assert row.overshoot_pct <= 1.1 * ADAPTIVE_OVERSHOOT[i] + 0.1, axis


def test_tuned_driver_against_pd_oracle_and_paper_tau(tuned, rows) -> None:
    for axis in ("x", "y"):
        # measured 0.5-1.1 % below PD ITAE (fixed model; the adaptive one 0.3 % below to
        # 1.0 % above) and 0.3-0.5 % above the oracle's ISE
        assert tuned[("mimo-apc", axis)].itae < rows[("pd", axis)].itae, axis
        assert tuned[("mimo-apc-adaptive", axis)].itae < 1.02 * rows[("pd", axis)].itae, axis
        for ctrl in cd.TUNED_CONTROLLERS:
            assert tuned[(ctrl, axis)].ise <= 1.01 * rows[("mpc-oracle", axis)].ise, (ctrl, axis)
    for axis in ("x", "y", "z", "yaw"):
        for ctrl in cd.TUNED_CONTROLLERS:
            # measured 3.2 % (adaptive z) to 43 % (fixed yaw) below
            assert tuned[(ctrl, axis)].itae < 0.975 * rows[(ctrl, axis)].itae, (ctrl, axis)
    # yaw: still clearly worse than the PD even at the lower tau bound (measured +21 %)
    assert tuned[("mimo-apc", "yaw")].itae > rows[("pd", "yaw")].itae


def test_tuned_driver_note_states_the_measured_taus() -> None:
    note = cd.TUNED_DRIVER_NOTE_MD
    assert not note.lstrip().startswith("#")
    assert f"tau = {cd.DOCUMENTED_APC_TAUS[0]:.4f} s" in note
    assert f"tau = {cd.DOCUMENTED_APC_TAUS[2]:.3f} s" in note
    assert "[0.033, 3] s" in note and "overshoot <= 5 %" in note

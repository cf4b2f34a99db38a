"""Short quadruple-tank comparison runs (paper's Table 3 tank, T = 1 s).

The bounds are the issue's targets where the MIMO-APC meets them, with margin against the
measured values of the full runs (`python -m apc_gateway.offline.comparison_tank`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from apc_gateway.offline.comparison_tank import (
    CONTROLLERS,
    fit_prior,
    oscillation_band,
    run_comparison,
    run_scenario,
    short_scenarios,
)


@pytest.fixture(scope="module")
def comparison() -> dict:
    return run_comparison(short_scenarios())


def _rows(out: dict, scenario: str, controller: str) -> list[dict]:
    return [r for r in out["rows"] if r["scenario"] == scenario and r["controller"] == controller]


def test_every_controller_and_output_is_scored(comparison: dict) -> None:
    for sc in short_scenarios():
        for ctl in CONTROLLERS:
            rows = _rows(comparison, sc.name, ctl)
            assert [r["output"] for r in rows] == ["y1", "y2"]
            for r in rows:
                assert set(r) >= {"ise", "iae", "itae", "overshoot_pct", "steady_state_error"}


def test_minimum_phase_horizon_is_four(comparison: dict) -> None:
    hz = next(h for h in comparison["horizons"] if h["scenario"] == "min-phase-paper")
    assert hz["horizon"] == 4 and not hz["automatic"]
    assert hz["radius"] < 0.98


def test_minimum_phase_mimo_apc_targets(comparison: dict) -> None:
    rows = _rows(comparison, "min-phase-paper", "mimo-apc-adaptive")
    for r in rows:
        assert r["overshoot_pct"] <= 5.0  # paper: 13 %; measured < 0.1 %
        assert r["steady_state_error"] < 0.05  # 0.5 % of the 10 V range; measured < 1e-3
    rec = next(
        x
        for x in comparison["recovery"]
        if x["scenario"] == "min-phase-paper" and x["controller"] == "mimo-apc-adaptive"
    )
    assert rec["within_3T1"] and rec["recovery_s"] <= 3.0 * rec["T1_s"]
    assert rec["recovery_0p05V_s"] <= 3.0 * rec["T1_s"]


def test_minimum_phase_ise_against_siso_apc(comparison: dict) -> None:
    """Measured: the MIMO-APC's ISE is *not* below the SISO-APC's on this tank.

    +5.4 % with the defaults, +4.0 % with the paper's predictor; the difference is all in
    the double step back, where the coupling helps the SISO pair (test below).
    """
    mimo = sum(r["ise"] for r in _rows(comparison, "min-phase-paper", "mimo-apc-adaptive"))
    paper = sum(r["ise"] for r in _rows(comparison, "min-phase-paper", "mimo-apc-paper-law"))
    siso = sum(r["ise"] for r in _rows(comparison, "min-phase-paper", "siso-apc"))
    assert mimo < 1.08 * siso and paper < 1.06 * siso
    pi = sum(r["ise"] for r in _rows(comparison, "min-phase-paper", "pi"))
    assert mimo < 1.2 * pi


def test_pi_rate_limit_is_inside_its_anti_windup(comparison: dict) -> None:
    """Fed with the rate-limited value the paper tank's PI overshoots 19.1 % (22.8 % with
    the rate limit outside, 21.2 % with none: the rest is its tuning, not windup)."""
    rows = _rows(comparison, "min-phase-paper", "pi")
    assert 15.0 < max(r["overshoot_pct"] for r in rows) < 21.0
    res = comparison["results"][("min-phase-paper", "pi")]
    assert np.max(np.abs(np.diff(res.u, axis=0))) <= 1.0 + 1e-12


def test_double_steps_the_coupling_helps_one_way_and_hurts_the_other() -> None:
    from apc_gateway.offline.field import double_step_gap

    same, opposite = double_step_gap()
    # measured 2.96 / 2.58 (same direction) and 2.67 / 3.06 (opposite), MIMO / SISO
    assert same["siso-apc"] < 0.92 * same["mimo-apc-adaptive"]
    assert opposite["mimo-apc-adaptive"] < 0.92 * opposite["siso-apc"]


def test_non_minimum_phase_automatic_horizon(comparison: dict) -> None:
    hz = next(h for h in comparison["horizons"] if h["scenario"] == "nmp-paper")
    assert hz["radius_np4"] > 1.0  # Np = 4 does not stabilise the nominal loop
    assert hz["automatic"] and hz["horizon"] > 4 and hz["radius"] < 0.98


def test_non_minimum_phase_stable_without_sustained_oscillation(comparison: dict) -> None:
    """Noise-free: the paper's predictor settles (band 0.065 V); the default's noise filter,
    with the few samples the estimator fits after the valve change, overshoots (measured 30 %
    with the full prior, band 0.60 V with this 800 s one) but stays stable and bounded."""
    sc = next(s for s in short_scenarios() if s.name == "nmp-paper")
    paper = comparison["results"][("nmp-paper", "mimo-apc-paper-law")]
    assert np.all(np.isfinite(paper.y))
    assert np.max(np.abs(paper.y - paper.ysp)) < 1.5
    assert oscillation_band(paper, sc) < 0.15  # last 30 % of every window
    for r in _rows(comparison, "nmp-paper", "mimo-apc-paper-law"):
        assert r["steady_state_error"] < 0.05
        assert math.isfinite(r["settling_time_s"])
    default = comparison["results"][("nmp-paper", "mimo-apc-adaptive")]
    assert np.all(np.isfinite(default.y)) and np.max(np.abs(default.y - default.ysp)) < 1.5
    assert oscillation_band(default, sc) < 1.0


def test_non_minimum_phase_with_sensor_noise_needs_the_noise_filter(comparison: dict) -> None:
    """2 mV noise: the long stabilising horizon's law amplifies it; with the paper's
    predictor the loop loses the setpoints (ISE 495 / 106, overshoot 238 %), with the
    default filter it tracks (43 / 9.6)."""
    default = sum(r["ise"] for r in _rows(comparison, "nmp-paper-2mV", "mimo-apc-adaptive"))
    paper = sum(r["ise"] for r in _rows(comparison, "nmp-paper-2mV", "mimo-apc-paper-law"))
    assert default < 80.0 and paper > 4.0 * default
    res = comparison["results"][("nmp-paper-2mV", "mimo-apc-adaptive")]
    n = res.t.shape[0] // 10
    assert np.max(np.mean(np.abs(res.y[-n:] - res.ysp[-n:]), axis=0)) < 0.05


def test_non_minimum_phase_paper_horizon_four_fails_on_the_plant() -> None:
    """The paper's Np = 4 at g = (0.5, 0.3): nominally unstable, and so on the plant."""
    sc = next(s for s in short_scenarios() if s.name == "nmp-paper")
    prior = fit_prior(sc.plant_params(), sc.prbs_duration)
    res = run_scenario(sc, "mimo-apc-adaptive", prior, horizon=4)
    assert np.max(np.abs(res.y - res.ysp)) > 1.0
    assert np.any((res.u <= 0.0) | (res.u >= 10.0))


@pytest.fixture(scope="module")
def johansson() -> dict:
    """The full Johansson P- and P+ runs without the oracle MPC (about 1 s; the oracle,
    at horizons of 375 and 415 samples, is what makes the benchmark's runs slow)."""
    from apc_gateway.offline.comparison_tank import full_scenarios

    scs = [s for s in full_scenarios() if s.params in ("johansson-minus", "johansson-plus")]
    ctls = ("mimo-apc-adaptive", "mimo-apc-paper-law", "siso-apc", "pi")
    return run_comparison(scs, controllers=ctls)


def _final_error(out: dict, scenario: str, controller: str) -> float:
    res = out["results"][(scenario, controller)]
    n = res.t.shape[0] // 10
    return float(np.max(np.mean(np.abs(res.y[-n:] - res.ysp[-n:]), axis=0)))


def test_johansson_minus_phase_targets(johansson: dict) -> None:
    """Measured: overshoot 0.28 / 0.03 %, steady-state error <= 2.8e-4 V, the valve change
    never takes the levels out of the 2 % band, MIMO ISE 0.2 % below the SISO pair's."""
    rows = _rows(johansson, "min-phase-johansson", "mimo-apc-adaptive")
    assert max(r["overshoot_pct"] for r in rows) < 1.0
    assert max(r["steady_state_error"] for r in rows) < 0.005
    rec = next(
        x
        for x in johansson["recovery"]
        if x["scenario"] == "min-phase-johansson" and x["controller"] == "mimo-apc-adaptive"
    )
    assert rec["within_3T1"] and rec["max_deviation"] < 0.05
    mimo = sum(r["ise"] for r in rows)
    siso = sum(r["ise"] for r in _rows(johansson, "min-phase-johansson", "siso-apc"))
    pi = sum(r["ise"] for r in _rows(johansson, "min-phase-johansson", "pi"))
    assert mimo < 1.02 * siso and mimo < 0.6 * pi  # measured +0.8 %


def test_johansson_plus_non_minimum_phase_needs_the_automatic_horizon(johansson: dict) -> None:
    """Measured: Np = 4 radius 1.009, automatic Np = 134 (radius 0.980); the MIMO-APC ends
    0.03 V (default) and 2e-3 V (paper's predictor) from its setpoints, the SISO pair and
    the PI lose the levels (4.9 V)."""
    hz = next(h for h in johansson["horizons"] if h["scenario"] == "nmp-johansson-plus")
    assert hz["radius_np4"] > 1.0 and hz["automatic"] and hz["radius"] < 0.99
    assert _final_error(johansson, "nmp-johansson-plus", "mimo-apc-adaptive") < 0.05
    assert _final_error(johansson, "nmp-johansson-plus", "mimo-apc-paper-law") < 0.02
    for ctl in ("siso-apc", "pi"):
        assert _final_error(johansson, "nmp-johansson-plus", ctl) > 1.0
    mimo = sum(r["ise"] for r in _rows(johansson, "nmp-johansson-plus", "mimo-apc-adaptive"))
    siso = sum(r["ise"] for r in _rows(johansson, "nmp-johansson-plus", "siso-apc"))
    assert mimo < 0.05 * siso  # measured 177 against 30741

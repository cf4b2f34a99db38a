"""Robustness sweep on the paper's quadruple tank: sub-sweeps, the rules and the judge.

The full 100-draw sweep is in ``apc-gateway bench quality``; measured there (seed 0, 24
infeasible draws redrawn): 100 % success with and without supervision, one covariance
reset in 100 draws with supervision on (module documentation of
:mod:`apc_gateway.offline.robustness`). With the y1 transmitter fault in every draw: 100 %
success both ways; on the way back after the fault the true y1 overshoots its setpoint by
a median 3.1 % of the offset (max 6.6 %) with supervision and 9.2 % (max 15.7 %) without;
the largest setpoint-step overshoot has max 5.7 % (1 % of draws above 5 %) with and
12.8 % (18 % of draws above 5 %) without.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from apc_gateway.baselines.tuning import diagonal_lag
from apc_gateway.control import ArxModel
from apc_gateway.offline.robustness import (
    CONTROLLER,
    DESCRIPTION_MD,
    DURATION,
    MISMATCH,
    NOISE_MAX,
    SUPERVISION,
    TOLERANCE,
    Case,
    cold_start_prior,
    draw_cases,
    draw_cases_counted,
    fault_clear_overshoot,
    feasible,
    judge,
    prediction_error_std,
    reset_threshold,
    run_case,
    run_robustness,
    step_overshoot,
)

NOMINAL = Case(index=0, k_factor=(1.0, 1.0), a_factor=(1.0,) * 4, noise_std=0.0, noise_seed=0)
DRAWS = 15
N = int(DURATION)


@pytest.fixture(scope="module")
def sweep() -> list[dict]:
    return run_robustness(DRAWS, seed=0)


def test_json_keys_and_shape(sweep: list[dict]) -> None:
    assert [r["supervision"] for r in sweep] == [True, False]
    for r in sweep:
        assert {"controller", "draws", "success_share", "supervision"} <= set(r)
        assert r["controller"] == CONTROLLER
        assert r["draws"] == DRAWS
        assert r["horizon"] == 4  # the cold-start prior's nominal loop is stable at Np = 4
        assert r["rejected_draws"] >= 1  # the valve change makes some draws unreachable
        assert len(r["failures"]) == len(r["failure_reasons"])
    assert sweep[0]["reset_threshold"] == list(SUPERVISION.reset_threshold)
    assert sweep[1]["reset_threshold"] is None
    assert sweep[1]["covariance_resets"] == 0


def test_sub_sweep_meets_the_target_with_margin(sweep: list[dict]) -> None:
    # measured: 15 / 15 both ways, median worst tail error 0.012 V; the bound allows one
    # failure (93 %) so that the test is about the sweep, not about one unlucky draw
    for r in sweep:
        assert r["success_share"] >= 14 / DRAWS, r["failure_reasons"]
        assert r["worst_error_median"] < 0.03
        assert r["worst_error_max"] < TOLERANCE


def test_draws_are_seeded_in_range_and_feasible() -> None:
    a, b = draw_cases(5, seed=3), draw_cases(5, seed=3)
    assert a == b and a != draw_cases(5, seed=4)
    assert draw_cases(8, seed=3)[:5] == a  # prefix-stable
    cases, rejected = draw_cases_counted(100, seed=0)
    assert len(cases) == 100 and [c.index for c in cases] == list(range(100))
    assert 10 <= rejected <= 40  # measured 24 of 124
    for c in cases:
        assert all(MISMATCH[0] <= f <= MISMATCH[1] for f in (*c.k_factor, *c.a_factor))
        assert 0.0 <= c.noise_std <= NOISE_MAX
        assert feasible(c)


def test_feasibility_rejects_an_unreachable_draw() -> None:
    assert feasible(NOMINAL)
    # big outlet 1, small outlet 2: after g1 -> 0.6 the y2 setpoint needs v2 < 0
    bad = replace(NOMINAL, a_factor=(1.3, 0.7, 1.0, 1.0))
    assert not feasible(bad)


def test_cold_start_prior_is_the_decoupled_data_sheet_lag() -> None:
    prior = cold_start_prior()
    K, T = diagonal_lag("paper")
    assert prior.n == prior.m == 2 and prior.c is None
    assert np.all(prior.A[1] == 0.0) and np.all(prior.B[1] == 0.0)
    for M in (prior.A[0], prior.B[0]):
        assert M[0, 1] == M[1, 0] == 0.0  # no interaction at all
    np.testing.assert_allclose(np.diag(prior.A[0]), np.exp(-1.0 / T))
    # static gain of the lag (increments and absolute share it): B / (1 - A) = K
    np.testing.assert_allclose(np.diag(prior.B[0]) / (1.0 - np.diag(prior.A[0])), K)


def test_threshold_rule_matches_the_noise_it_is_built_on() -> None:
    prior = cold_start_prior()
    sig = prediction_error_std(prior, NOISE_MAX)
    np.testing.assert_allclose(sig, 2.4 * NOISE_MAX, rtol=0.01)
    # Monte Carlo: white noise through the increments one-step predictor of the prior
    rng = np.random.default_rng(5)
    v = rng.normal(0.0, NOISE_MAX, size=(200_000, 2))
    dv = np.diff(v, axis=0)
    e = dv[1:] - dv[:-1] * np.diag(prior.A[0])
    np.testing.assert_allclose(e.std(axis=0), sig, rtol=0.02)
    thr = reset_threshold()
    assert thr == SUPERVISION.reset_threshold
    np.testing.assert_allclose(thr, 4.0 * sig, atol=1e-4)
    assert SUPERVISION.dead_zone == 0.004 and SUPERVISION.reset_holdoff == 20


@pytest.mark.parametrize("supervision", [True, False])
def test_nominal_draw_succeeds_and_sees_the_valve(supervision: bool) -> None:
    res = run_case(NOMINAL, supervision=supervision)
    paper = run_case(NOMINAL, supervision=supervision, apc_options={"noise_filter_s": 0.0})
    for r in (res, paper):
        assert r.success, r.reason
        assert r.worst_error < 0.03
        assert np.abs(r.y[-1] - r.ysp[-1]).max() < 0.02
        assert r.u[365, 0] - r.u[245, 0] > 0.3  # v1 settles elsewhere after the valve
        # without noise the valve's one-step error stays below the 4-sigma threshold
        assert np.nanmax(np.abs(r.errors[250:260])) < min(SUPERVISION.reset_threshold)
        assert r.resets == 0
    assert not np.allclose(res.ysp[0], res.ysp[200])
    # the valve change knocks y1 off: by 0.041 V with the paper's predictor, by 0.142 V
    # with the default noise filter (it rejects the load change a few seconds later)
    dev = np.abs(res.y[250:270, 0] - res.ysp[250:270, 0]).max()
    dev_paper = np.abs(paper.y[250:270, 0] - paper.ysp[250:270, 0]).max()
    assert 0.02 < dev_paper < TOLERANCE
    assert dev_paper < dev < 0.2


def test_reset_fires_at_the_valve_change_below_its_error_only_with_supervision() -> None:
    # Noise-free nominal draw: the valve's one-step error is about 0.04 V. A threshold of
    # 0.03 V sees it (one reset, at the valve), the sweep's 0.096 V does not (test above);
    # even priors off by a factor 3-5 in gain stay below 0.096 V (rate limit 1 V/s).
    low = replace(SUPERVISION, reset_threshold=0.03)
    on = run_case(NOMINAL, supervision=True, adaptation=low)
    off = run_case(NOMINAL, supervision=False, adaptation=low)
    assert on.resets >= 1 and off.resets == 0
    assert np.abs(on.errors[250:253]).max() > 0.03 > np.nanmax(np.abs(on.errors[3:250]))
    assert on.success and off.success


def test_low_threshold_sub_sweep_resets_and_still_tracks() -> None:
    # sensitivity: 2 sigma (0.048 V) fires in some draws (measured 7 resets in 4 of 10),
    # mostly right after events; tracking is unaffected
    (row,) = run_robustness(10, seed=0, samples=(True,), threshold_sigmas=2.0)
    assert row["reset_threshold"] == pytest.approx([0.048, 0.0478], abs=1e-4)
    assert row["covariance_resets"] >= 3 and row["draws_with_reset"] >= 2
    assert row["success_share"] >= 0.9


@pytest.mark.parametrize("supervision", [True, False])
def test_wrong_sign_prior_fails(supervision: bool) -> None:
    prior = cold_start_prior()
    broken = ArxModel(prior.A, -10.0 * prior.B)  # wildly wrong gain, wrong sign
    res = run_case(NOMINAL, supervision=supervision, prior=broken, horizon=4)
    assert not res.success
    assert res.reason != "ok"
    assert res.worst_error >= TOLERANCE or not math.isfinite(res.worst_error)


def _perfect() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ysp = np.tile([5.0, 4.0], (N, 1))
    ysp[10:] += [0.5, 0.0]
    ysp[130:] += [0.0, 0.5]
    u = np.full((N, 2), 3.0)
    levels = np.tile([10.0, 8.0, 2.0, 2.0], (N, 1))
    return ysp.copy(), ysp, u, levels


def test_judge_accepts_perfect_tracking() -> None:
    y, ysp, u, levels = _perfect()
    ok, reason, worst = judge(y, ysp, u, levels, 20.0)
    assert ok and reason == "ok" and worst == 0.0


def test_judge_rejects_offset_oscillation_limits_and_nan() -> None:
    y, ysp, u, levels = _perfect()
    y_off = y.copy()
    y_off[300:370, 1] += 1.5 * TOLERANCE  # steady offset in the valve window's tail
    ok, reason, worst = judge(y_off, ysp, u, levels, 20.0)
    assert not ok and reason.startswith("error") and worst == pytest.approx(0.15)
    y_small = y.copy()
    y_small[300:370, 1] += 0.5 * TOLERANCE  # inside the tolerance
    assert judge(y_small, ysp, u, levels, 20.0)[0]
    u_osc = u.copy()
    u_osc[:, 0] += 0.6 * np.sign(np.sin(2 * np.pi * np.arange(N) / 10.0))  # 1.2 V p-p
    ok, reason, _ = judge(y, ysp, u_osc, levels, 20.0)
    assert not ok and reason.startswith("input oscillation")
    lv = levels.copy()
    lv[440:, 3] = 20.0  # an upper tank at its rim in the last tail
    ok, reason, _ = judge(y, ysp, u, lv, 20.0)
    assert not ok and reason.startswith("level at a limit")
    y_nan = y.copy()
    y_nan[100, 0] = np.nan
    assert judge(y_nan, ysp, u, levels, 20.0) == (False, "non-finite", math.inf)


def test_description_states_the_settings() -> None:
    assert not any(line.startswith("#") for line in DESCRIPTION_MD.splitlines())
    for text in ("0.7 -> 0.6", "[0.7, 1.3]", "0.0960", "0.0956", "0.1 V", "95 %", "Np = 4"):
        assert text in DESCRIPTION_MD, text


@pytest.mark.parametrize(
    ("apc_options", "clear_max"), [(None, 35.0), ({"noise_filter_s": 0.0}, 8.0)]
)
def test_sensor_fault_sub_sweep_shows_what_supervision_is_for(apc_options, clear_max) -> None:
    """Measured on 12 draws, supervision on / off, largest step overshoot 6.6 / 42.6 %
    (default predictor) and 5.3 / 48.2 % (paper's); fault-clearing overshoot max 29.8 %
    with the default noise filter (its output-disturbance overshoot), 6.9 % without."""
    on, off = run_robustness(12, 0, sensor_fault=True, apc_options=apc_options)
    assert on["sensor_fault"] and off["sensor_fault"]
    assert on["success_share"] == 1.0 and off["success_share"] >= 0.9  # 11 of 12 (paper's)
    assert on["covariance_resets"] >= 24 and off["covariance_resets"] == 0  # both edges
    assert on["fault_clear_overshoot_max"] < clear_max
    assert on["overshoot_max"] < 8.0 and off["overshoot_max"] > 4.0 * on["overshoot_max"]


def test_step_overshoot_is_judged_per_step_window() -> None:
    res = run_case(NOMINAL, supervision=True)
    base = step_overshoot(res.y, res.ysp)
    assert 0.0 < base < 5.0
    y = res.y.copy()
    y[140, 1] = res.ysp[140, 1] + 0.1  # a 20 % overshoot of the +0.5 V y2 step at 130 s
    assert step_overshoot(y, res.ysp) == pytest.approx(20.0, rel=1e-9)


def test_fault_clear_overshoot_is_relative_to_the_offset() -> None:
    res = run_case(NOMINAL, supervision=True)
    assert fault_clear_overshoot(res.y, res.ysp) < 1.0  # no fault in this run
    y = res.y.copy()
    y[80, 0] = res.ysp[80, 0] + 0.03  # 10 % of the 0.3 V offset, after the fault cleared
    assert fault_clear_overshoot(y, res.ysp) == pytest.approx(10.0, rel=1e-9)

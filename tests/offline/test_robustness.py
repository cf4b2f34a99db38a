"""Short robustness sweep on the paper's quadruple tank (the full 100-draw sweep is in
``apc-gateway bench quality``; measured there: 100 % success with and without supervision).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from apc_gateway.control import ArxModel
from apc_gateway.offline.robustness import (
    CONTROLLER,
    MISMATCH,
    NOISE_MAX,
    Case,
    draw_cases,
    nominal_prior,
    run_case,
    run_robustness,
)

NOMINAL = Case(index=0, k_factor=(1.0, 1.0), a_factor=(1.0,) * 4, noise_std=0.0, noise_seed=0)


@pytest.fixture(scope="module")
def sweep() -> list[dict]:
    return run_robustness(8, seed=0)


def test_json_keys_and_shape(sweep: list[dict]) -> None:
    assert [r["supervision"] for r in sweep] == [True, False]
    for r in sweep:
        assert {"controller", "draws", "success_share", "supervision"} <= set(r)
        assert r["controller"] == CONTROLLER
        assert r["draws"] == 8
        assert 0.0 <= r["success_share"] <= 1.0
        assert r["horizon"] == 4  # the nominal prior's loop is stable at Np = 4


def test_short_sweep_mostly_succeeds(sweep: list[dict]) -> None:
    # measured: 8 / 8 both ways; a loose bound (the full sweep's target is not asserted)
    for r in sweep:
        assert r["success_share"] >= 0.75


def test_draws_are_seeded_and_in_range() -> None:
    a, b = draw_cases(5, seed=3), draw_cases(5, seed=3)
    assert a == b and a != draw_cases(5, seed=4)
    for c in a:
        assert all(MISMATCH[0] <= f <= MISMATCH[1] for f in (*c.k_factor, *c.a_factor))
        assert 0.0 <= c.noise_std <= NOISE_MAX


@pytest.mark.parametrize("supervision", [True, False])
def test_nominal_draw_succeeds(supervision: bool) -> None:
    res = run_case(NOMINAL, supervision=supervision)
    assert res.success, res.reason
    assert res.worst_error < 0.05
    # it really tracked the steps
    assert np.abs(res.y[-1] - res.ysp[-1]).max() < 0.05
    assert not np.allclose(res.ysp[0], res.ysp[200])


@pytest.mark.parametrize("supervision", [True, False])
def test_wrong_sign_prior_fails(supervision: bool) -> None:
    prior = nominal_prior()
    broken = ArxModel(prior.A, -10.0 * prior.B)  # wildly wrong gain, wrong sign
    res = run_case(NOMINAL, supervision=supervision, prior=broken, horizon=4)
    assert not res.success
    assert res.reason != "ok"
    assert res.worst_error >= 0.1 or not math.isfinite(res.worst_error)

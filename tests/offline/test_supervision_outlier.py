"""Covariance-reset supervision against a step on a level sensor (paper's tank, T = 1 s).

A +0.3 V offset appears on the y1 measurement at 60 s and goes away at 200 s; each edge
triggers a covariance reset. The sample that triggers it is never fitted, and with
``reset_skip`` neither are the next ones, whose regressor still holds the jump (default in
the increments form used here: n + 1 = 3, since a one-sample spike enters two increments).
Measured: the +0.5 V setpoint step at 260 s overshoots 0.0 % with the default (also with
1 or 2) and 25.6 % with ``reset_skip=0``. A one-sample 1 V spike on y1 moves the true
level by at most 0.20 V with the default, 0.71 V with 2 and 1.53 V with 0.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from apc_gateway.control import ActuatorLimits, DriverBlock, MimoApc, overshoot
from apc_gateway.offline.comparison_tank import ADAPTATION, fit_prior
from plant_emulators.models.quadtank import QUADTANK_PARAMETER_SETS, QuadTankModel

PARAMS = QUADTANK_PARAMETER_SETS["paper"]


@pytest.fixture(scope="module")
def prior():
    return fit_prior(PARAMS, 800.0)


def _controller(prior, reset_skip: int | None, y0: np.ndarray) -> MimoApc:
    """The tank comparison's MIMO-APC (delta form, Np = 4, tau = 3 s) with ``reset_skip``."""
    return MimoApc(
        prior,
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(3.0, 1.0, 4, outputs=2),
        limits=ActuatorLimits(0.0, 10.0, 1.0, size=2),
        adaptation=replace(ADAPTATION, reset_skip=reset_skip),
        offset="delta",
        y0=y0,
        u0=np.asarray(PARAMS.v_nominal, dtype=float),
    )


def _run(prior, reset_skip: int | None) -> tuple[MimoApc, float, np.ndarray]:
    plant = QuadTankModel(PARAMS)
    y0 = plant.outputs()
    ctrl = _controller(prior, reset_skip, y0)
    y = y0.copy()
    ys = np.empty((360, 2))
    for k in range(360):
        offset = np.array([0.3, 0.0]) if 60 <= k < 200 else np.zeros(2)
        sp = y0 + (np.array([0.5, 0.0]) if k >= 260 else 0.0)
        ys[k] = y + offset
        y = plant.step(ctrl.step(ys[k], sp), 1.0)
    return ctrl, float(overshoot(ys[260:, 0], y0[0], y0[0] + 0.5)), ys - ys[0]


def test_the_controller_skips_its_output_order_after_an_error_triggered_reset(prior) -> None:
    ctrl, over, dev = _run(prior, None)
    assert ctrl._settings is not None and ctrl._settings.reset_skip == prior.n + 1 == 3
    assert ctrl.diagnostics.resets == 2  # one per edge of the sensor step
    assert over < 2.0  # measured 0.0 %
    # the measured level is back on its setpoint within 40 s of each edge
    assert abs(dev[100, 0]) < 0.02 and abs(dev[240, 0]) < 0.02


def test_fitting_right_after_the_reset_spoils_the_model(prior) -> None:
    ctrl, over, _ = _run(prior, 0)
    assert ctrl.diagnostics.resets == 2
    assert over > 10.0  # measured 25.6 %: what the skip prevents


def _spike(prior, reset_skip: int | None) -> float:
    """Largest true-level deviation after a one-sample +1 V spike on the y1 sensor."""
    plant = QuadTankModel(PARAMS)
    y0 = plant.outputs()
    ctrl = _controller(prior, reset_skip, y0)
    y = y0.copy()
    worst = 0.0
    for k in range(200):
        seen = y + (np.array([1.0, 0.0]) if k == 60 else 0.0)
        y = plant.step(ctrl.step(seen, y0), 1.0)
        worst = max(worst, float(np.abs(y - y0).max()))
    return worst


def test_a_one_sample_spike_in_delta_form_needs_n_plus_one_skipped_samples(prior) -> None:
    assert _spike(prior, None) < 0.3  # measured 0.20 V (the one move the spike causes)
    assert _spike(prior, 2) > 0.5  # measured 0.71 V: the fourth sample still held it

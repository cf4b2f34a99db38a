"""Closed-loop spectral radius of the law (28) and the automatic stable horizon."""

from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.control import ArxModel, DriverBlock, MimoApc, ParameterError
from apc_gateway.control.horizon import (
    choose_stable_horizon,
    closed_loop_matrix,
    closed_loop_spectral_radius,
)


def driver(horizon: int, outputs: int = 2) -> DriverBlock:
    return DriverBlock.first_order(3.0, 1.0, horizon, outputs=outputs)


def tank_like(g1: float, g2: float) -> ArxModel:
    """2x2 model with the quadruple tank's structure: static gain [[g1, 1-g2], [1-g1, g2]].

    Both rows share ``D = (1 - 0.9 q^-1)(1 - 0.8 q^-1)``; the direct paths are first order
    (``0.1 g (q^-1 - 0.8 q^-2) / D``), the cross paths second order (``0.02 (1-g) q^-2 / D``),
    so ``det G(1) = g1 + g2 - 1``: non-minimum phase iff ``g1 + g2 < 1``.
    """
    eye = np.eye(2)
    A = np.stack([1.7 * eye, -0.72 * eye])
    B1 = np.diag([0.1 * g1, 0.1 * g2])
    B2 = np.array([[-0.08 * g1, 0.02 * (1 - g2)], [0.02 * (1 - g1), -0.08 * g2]])
    return ArxModel(A, np.stack([B1, B2]))


def simulate(model: ArxModel, horizon: int, samples: int = 400) -> np.ndarray:
    """Regulate the model itself from y = (1, -0.5) to 0 with MimoApc; return |y| per sample."""
    ctrl = MimoApc(
        model,
        horizon=horizon,
        sample_time=1.0,
        driver=driver(horizon),
        offset="none",
        noise_filter_s=0.0,
    )
    yh = np.zeros((model.n, 2))
    yh[:] = [1.0, -0.5]
    uh = np.zeros((model.m, 2))
    ctrl.reset_history(yh[0], uh[0])
    out = []
    for _ in range(samples):
        u = ctrl.step(yh[0], np.zeros(2))
        uh = np.vstack([u, uh[:-1]])
        y = np.einsum("irc,ic->r", model.A, yh) + np.einsum("irc,ic->r", model.B, uh)
        yh = np.vstack([y, yh[:-1]])
        out.append(float(np.max(np.abs(y))))
        if out[-1] > 1e6:
            break
    return np.array(out)


@pytest.mark.parametrize("horizon", [1, 2, 4, 8])
def test_first_order_pole_matches_analytic(horizon: int) -> None:
    a, b = 0.9, 0.2
    model = ArxModel([[[a]]], [[[b]]])
    drv = driver(horizon, outputs=1)
    H = b * sum(a**i for i in range(horizon))
    pole = a + b * (drv.phi0[0] - a**horizon) / H
    Acl = closed_loop_matrix(model, horizon, drv)
    assert Acl.shape == (1, 1)
    assert Acl[0, 0] == pytest.approx(pole, rel=1e-12)
    assert closed_loop_spectral_radius(model, horizon, drv) == pytest.approx(abs(pole))


def test_incremental_radius_matches_simulated_decay() -> None:
    a, b, Np = 0.9, 0.2, 3
    model = ArxModel([[[a]]], [[[b]]])  # increments model Dy = a Dy(-1) + b Du(-1)
    drv = driver(Np, outputs=1)
    rho = closed_loop_spectral_radius(model, Np, drv, incremental=True)
    # the analysis is of the paper's law (no observer polynomial: noise_filter_s=0)
    ctrl = MimoApc(model, horizon=Np, sample_time=1.0, driver=drv, offset="delta", noise_filter_s=0)
    y, yp, up, ys = 1.0, 1.0, 0.0, []
    for _ in range(60):
        u = float(ctrl.step([y], [0.0])[0])
        y, yp, up = y + a * (y - yp) + b * (u - up), y, u
        ys.append(y)
    assert ys[40] / ys[39] == pytest.approx(rho, rel=1e-6)
    # the input level is not a loop mode: no eigenvalue at 1
    eig = np.abs(np.linalg.eigvals(closed_loop_matrix(model, Np, drv, incremental=True)))
    assert np.all(np.abs(eig - 1.0) > 1e-3)


def test_non_minimum_phase_short_horizon_unstable_chosen_stable() -> None:
    model = tank_like(0.3, 0.3)  # g1 + g2 = 0.6 < 1
    assert closed_loop_spectral_radius(model, 1, driver(1)) > 1.0
    assert closed_loop_spectral_radius(model, 4, driver(4)) > 1.0
    Np = choose_stable_horizon(model, driver_factory=driver)
    assert Np > 4
    assert closed_loop_spectral_radius(model, Np, driver(Np)) < 0.98
    assert closed_loop_spectral_radius(model, Np - 1, driver(Np - 1)) >= 0.98
    stable = simulate(model, Np)
    assert stable[-1] < 1e-6
    unstable = simulate(model, 1)
    assert unstable[-1] > 10.0


def test_minimum_phase_every_horizon_stable() -> None:
    model = tank_like(0.7, 0.7)
    for Np in range(1, 16):
        assert closed_loop_spectral_radius(model, Np, driver(Np)) < 0.98
    assert choose_stable_horizon(model, driver_factory=driver) == 1
    assert simulate(model, 1)[-1] < 1e-6


def test_min_rcond_skips_nearly_singular_h() -> None:
    model = tank_like(0.3, 0.3)
    Np = choose_stable_horizon(model, driver_factory=driver)
    Np_cond = choose_stable_horizon(model, range(1, 200), driver, min_rcond=0.2)
    assert Np_cond >= Np


def test_no_stable_horizon_raises() -> None:
    model = tank_like(0.3, 0.3)
    with pytest.raises(ParameterError, match="no stable horizon"):
        choose_stable_horizon(model, [1, 2, 3], driver)
    with pytest.raises(ParameterError):
        choose_stable_horizon(model, [1, 2])

"""Tests of the decentralised SISO-APC baseline on the paper's quadruple tank."""

from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.baselines.siso_apc import decentralized_siso_apc
from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    DimensionError,
    DriverBlock,
    MimoApc,
    fit_arx,
    ise,
)
from plant_emulators.models import QUADTANK_PARAMETER_SETS, QuadTankModel

P = QUADTANK_PARAMETER_SETS["paper"]
T = 1.0
V0 = np.array(P.v_nominal)


@pytest.fixture(scope="module")
def prior():
    """n = m = 2 increments model identified from a PRBS run around the operating point."""
    plant = QuadTankModel(P)
    rng = np.random.default_rng(0)
    u = V0 + 0.3 * np.repeat(rng.choice([-1.0, 1.0], size=(150, 2)), 10, axis=0)
    y = np.empty_like(u)
    y_now = plant.outputs()
    for k in range(u.shape[0]):
        y[k] = y_now
        y_now = plant.step(u[k], T)
    return fit_arx(y, u, 2, 2, incremental=True)


def _kwargs():
    return {
        "horizon": 4,
        "sample_time": T,
        "driver": DriverBlock.first_order(3.0, T, 4, outputs=2),
        "limits": ActuatorLimits(0.0, 10.0, size=2),
        "adaptation": AdaptationSettings(forgetting=1.0, p0=10.0),
        "offset": "delta",
        "y0": QuadTankModel(P).outputs(),
        "u0": V0,
    }


def _run(ctrl, step):
    plant = QuadTankModel(P)
    y = plant.outputs()
    y0 = y.copy()
    ys, sps = np.empty((300, 2)), np.empty((300, 2))
    for k in range(300):
        sp = y0 + (step if k >= 10 else 0.0)
        ys[k], sps[k] = y, sp
        y = plant.step(ctrl.step(y, sp), T)
    return ys, sps


def test_loops_use_only_the_diagonal(prior) -> None:
    pair = decentralized_siso_apc(prior.A, prior.B, **_kwargs())
    assert len(pair.loops) == 2
    for i, loop in enumerate(pair.loops):
        np.testing.assert_allclose(loop.model.A[:, 0, 0], prior.A[:, i, i])
        np.testing.assert_allclose(loop.model.B[:, 0, 0], prior.B[:, i, i])
    with pytest.raises(DimensionError):
        pair.step([1.0], [1.0])


def test_siso_pair_tracks_a_step_and_compare_with_mimo(prior) -> None:
    step = np.array([0.3, -0.3])  # opposite steps: the couplings work against each loop
    siso = decentralized_siso_apc(prior.A, prior.B, **_kwargs())
    ys, sps = _run(siso, step)
    np.testing.assert_allclose(ys[-1], sps[-1], atol=1e-3)
    ys_m, sps_m = _run(MimoApc(prior, **_kwargs()), step)
    ise_siso, ise_mimo = ise(ys, sps, T).sum(), ise(ys_m, sps_m, T).sum()
    # Measured (see the report): MIMO 0.468, SISO 0.495 on this step. On this rig at
    # T = 1 s the identified couplings are small (|B_12| ~ 3 % of |B_11|), so the gap is
    # modest; on equal-sign steps the SISO pair was measured slightly better.
    assert ise_mimo < ise_siso


def test_track_feeds_every_loop(prior) -> None:
    pair = decentralized_siso_apc(prior.A, prior.B, **_kwargs())
    y = QuadTankModel(P).outputs()
    pair.track(y, V0 + 0.1)
    np.testing.assert_allclose(pair.u, V0 + 0.1)

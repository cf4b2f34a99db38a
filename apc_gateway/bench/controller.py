"""``apc-gateway bench controller``: time one full adaptive MIMO-APC step.

A full step is what :meth:`MimoApc.step` does every sample: MRLS update with supervision,
prediction coefficients ``E, G, H``, driver block, control law and actuator limits. Each
case runs the controller in closed loop against a plant (only ``step`` is timed) with
setpoint changes, so the estimator, the law and the limits all work as in service.

The drone is timed twice: adaptive (the benchmark's subject) and with the paper's fixed
model, where the law's factorisation of ``H`` is reused. The same run times a reference
linear MPC in alternating blocks of samples: a condensed QP over horizon 10 with the same
input box, solved by OSQP and warm-started
(:class:`apc_gateway.baselines.CondensedMpc`), once driving OSQP's compiled
solver directly (the fastest way we found) and once through OSQP's public API. The ratio
APC/MPC is against the faster of the two.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
    fit_arx,
)
from plant_emulators.models import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    QUADTANK_PARAMETER_SETS,
    DroneModel,
    QuadTankModel,
    paper_drone_arx,
)
from plant_emulators.models.arx_plant import ArxPlant

__all__ = ["CaseResult", "run_controller_bench"]

_BLOCK = 250


@dataclass(frozen=True)
class CaseResult:
    """Figures of one case (times in microseconds)."""

    name: str
    apc_step_us_median: float
    apc_step_us_p90: float
    mpc_step_us_median: float | None
    mpc_public_api_step_us_median: float | None
    ratio: float | None
    samples: int

    def as_json(self) -> dict[str, object]:
        """The JSON object of this case."""
        return {
            "name": self.name,
            "apc_step_us_median": round(self.apc_step_us_median, 3),
            "apc_step_us_p90": round(self.apc_step_us_p90, 3),
            "mpc_step_us_median": _r(self.mpc_step_us_median),
            "mpc_public_api_step_us_median": _r(self.mpc_public_api_step_us_median),
            "ratio": _r(self.ratio),
            "samples": self.samples,
        }


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def _timed(fn: Callable[[], np.ndarray], out: list[int]) -> np.ndarray:
    t0 = time.perf_counter_ns()
    u = fn()
    out.append(time.perf_counter_ns() - t0)
    return u


def _schedule(rng: np.random.Generator, samples: int, lo, hi, every: int) -> np.ndarray:
    levels = rng.uniform(lo, hi, size=(samples // every + 1, len(lo)))
    return np.repeat(levels, every, axis=0)[:samples]


def _drone_apc(adaptive: bool) -> MimoApc:
    T = DRONE_SAMPLE_TIME
    A, B = paper_drone_arx()
    return MimoApc(
        ArxModel(A, B),
        horizon=4,
        sample_time=T,
        driver=DriverBlock.first_order(0.3, T, 4, outputs=4),
        limits=ActuatorLimits(-1.0, 1.0, size=4),
        adaptation=(
            AdaptationSettings(forgetting=0.995, p0=1.0, reset_threshold=0.05) if adaptive else None
        ),
    )


def _drone_cases(samples: int, with_mpc: bool) -> list[CaseResult]:
    """Adaptive and fixed-model (the paper's case) APC, and the MPC, in ABAB blocks."""
    T = DRONE_SAMPLE_TIME
    rng = np.random.default_rng(7)
    sp = _schedule(rng, samples, [-2, -2, 0, -1], [2, 2, 2, 1], 76)  # a new target every 5 s
    apcs = [(_drone_apc(True), DroneModel(), []), (_drone_apc(False), DroneModel(), [])]
    mpcs = []
    if with_mpc:
        from apc_gateway.baselines import CondensedMpc, arx_state, arx_to_state_space

        # The MPC knows the true plant (the transfer functions of eqs. 39-42).
        At = np.stack([np.diag([-tf.a1 for tf in DRONE_TRANSFER_FUNCTIONS])])
        At = np.concatenate([At, np.diag([-tf.a2 for tf in DRONE_TRANSFER_FUNCTIONS])[None]])
        Bt = np.stack(
            [
                np.diag([tf.b1 for tf in DRONE_TRANSFER_FUNCTIONS]),
                np.diag([tf.b2 for tf in DRONE_TRANSFER_FUNCTIONS]),
            ]
        )
        Phi, Gamma, C = arx_to_state_space(At, Bt)
        for direct in (True, False):
            mpc = CondensedMpc(
                Phi,
                Gamma,
                C,
                horizon=10,
                Q=1.0,
                R=1e-3,
                u_min=-1.0,
                u_max=1.0,
                direct_solver=direct,
            )
            mpcs.append((mpc, DroneModel(), [], np.zeros(4), np.zeros((2, 4))))
    # ABAB blocks: each controller runs BLOCK samples in turn, so all see the same machine
    # noise over the run while each keeps its own working set warm within a block (a
    # sample-by-sample alternation would charge each with the other's cache misses).
    ys = [plant.outputs() for _, plant, _ in apcs]
    for start in range(0, samples, _BLOCK):
        stop = min(start + _BLOCK, samples)
        for i, (ctrl, plant, ns) in enumerate(apcs):
            y = ys[i]
            for k in range(start, stop):
                u = _timed(lambda: ctrl.step(y, sp[k]), ns)  # noqa: B023
                y = plant.step(u, T)
            ys[i] = y
        for i, (mpc, mplant, ns, u_prev, y_hist) in enumerate(mpcs):
            for k in range(start, stop):
                x = arx_state(y_hist, u_prev[None, :])
                u_m = _timed(lambda: mpc.step(x, sp[k], u_prev), ns)  # noqa: B023
                y_hist = np.vstack([mplant.step(u_m, T), y_hist[:-1]])
                u_prev = u_m
            mpcs[i] = (mpc, mplant, ns, u_prev, y_hist)
    mpc_direct = _stats(mpcs[0][2])[0] if mpcs else None
    mpc_public = _stats(mpcs[1][2])[0] if mpcs else None
    best = min(v for v in (mpc_direct, mpc_public) if v is not None) if mpcs else None
    out = []
    for name, (_, _, ns) in zip(
        ("drone (r=s=4, n=m=2, Np=4)", "drone, fixed model (paper's case)"), apcs, strict=True
    ):
        med, p90 = _stats(ns)
        out.append(
            CaseResult(
                name=name,
                apc_step_us_median=med,
                apc_step_us_p90=p90,
                mpc_step_us_median=best,
                mpc_public_api_step_us_median=mpc_public,
                ratio=None if best is None else med / best,
                samples=samples,
            )
        )
    return out


def _tank_case(samples: int) -> CaseResult:
    """The paper's tank (Table 3 parameters), prior fitted from a PRBS test, T = 1 s."""
    params = QUADTANK_PARAMETER_SETS["paper"]
    plant = QuadTankModel(params, noise_std=0.005, seed=3)
    rng = np.random.default_rng(3)
    v0 = np.array(params.v_nominal)
    u_id = v0 + 0.3 * rng.choice([-1.0, 1.0], size=(80, 2)).repeat(5, axis=0)  # PRBS
    y_id = np.empty((400, 2))
    for k in range(400):
        y_id[k] = plant.outputs()
        plant.step(u_id[k], 1.0)
    prior = fit_arx(y_id, u_id, 2, 2, incremental=True)
    ctrl = MimoApc(
        prior,
        horizon=4,
        sample_time=1.0,
        driver=DriverBlock.first_order(3.0, 1.0, 4, outputs=2),
        limits=ActuatorLimits(0.0, params.v_max, rate_max=1.0, size=2),
        adaptation=AdaptationSettings(forgetting=1.0, p0=10.0, reset_threshold=0.2),
        offset="delta",
        y0=plant.outputs(),
        u0=u_id[-1],
    )
    y0 = plant.outputs()
    sp = _schedule(rng, samples, y0 - 0.5, y0 + 0.5, 60)
    ns: list[int] = []
    y = y0
    for k in range(samples):
        u = _timed(lambda: ctrl.step(y, sp[k]), ns)  # noqa: B023
        y = plant.step(u, 1.0)
    med, p90 = _stats(ns)
    return CaseResult("tank (r=s=2, n=m=2, Np=4)", med, p90, None, None, None, samples)


def _large_case(samples: int) -> CaseResult:
    """A random stable coupled plant, r = s = 20, n = m = 3, Np = 10, 20 %-wrong prior."""
    rng = np.random.default_rng(11)
    r, n = 20, 3
    while True:
        A = rng.normal(size=(n, r, r)) * (0.5 / (n * np.sqrt(r)))
        B = rng.normal(size=(n, r, r)) * 0.3 + np.eye(r)[None] * 0.5
        if np.max(np.abs(ArxModel(A, B).poles())) < 0.9:
            break
    plant = ArxPlant(A, B, 1.0, noise_std=0.001, seed=5)
    prior = ArxModel(A * 0.8, B * 1.2)
    ctrl = MimoApc(
        prior,
        horizon=10,
        sample_time=1.0,
        driver=DriverBlock.first_order(3.0, 1.0, 10, outputs=r),
        limits=ActuatorLimits(-10.0, 10.0, rate_max=5.0, size=r),
        adaptation=AdaptationSettings(forgetting=0.995, p0=1.0, reset_threshold=0.5),
        offset="none",  # an absolute model of a plant without offset
    )
    sp = _schedule(rng, samples, -np.ones(r), np.ones(r), 50)
    ns: list[int] = []
    y = plant.outputs()
    for k in range(samples):
        u = _timed(lambda: ctrl.step(y, sp[k]), ns)  # noqa: B023
        y = plant.step(u)
    med, p90 = _stats(ns)
    return CaseResult("large (r=s=20, n=m=3, Np=10)", med, p90, None, None, None, samples)


def _stats(ns: list[int]) -> tuple[float, float]:
    arr = np.asarray(ns[len(ns) // 10 :], dtype=float) / 1e3  # drop the first 10 % (warm-up)
    return float(np.median(arr)), float(np.percentile(arr, 90))


def run_controller_bench(samples: int = 5000, *, with_mpc: bool = True) -> list[CaseResult]:
    """Run every case; ``with_mpc=False`` skips the OSQP reference."""
    gc_was = gc.isenabled()
    gc.disable()  # no collector pauses inside timed steps (nothing here makes cycles)
    try:
        return [
            *_drone_cases(samples, with_mpc),
            _tank_case(samples),
            _large_case(max(samples // 5, 200)),
        ]
    finally:
        if gc_was:
            gc.enable()

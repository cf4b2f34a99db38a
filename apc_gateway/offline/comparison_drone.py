"""Control-quality comparison on the drone flight: MIMO-APC against tuned baselines.

Scenario ``"drone-waypoints"``
------------------------------
The plant is :class:`~plant_emulators.models.DroneModel` (eqs. 39-42 of the paper, four
decoupled second-order axes, ``T = 66 ms``, commands clamped to ``[-1, 1]``), starting at
rest at the origin. The setpoint schedule is
:data:`~apc_gateway.offline.scenarios.DRONE_WAYPOINTS`: four waypoints ``(x, y, z, yaw)``
held 12 s each (48 s, 728 samples). Every controller sees the same plant, schedule and
input box; its commands are what the plant gets (the plant clamps nothing else).

Controllers
-----------
``"mimo-apc"``
    The paper's controller: fixed model of eqs. (43)-(47) (:func:`paper_drone_arx`),
    ``Np = 4``, first-order driver ``tau = 0.3 s`` per axis, no adaptation
    (:func:`~apc_gateway.offline.scenarios.drone_scenario`).
``"mimo-apc-adaptive"``
    The same controller started from a prior model about 30 % wrong (:func:`wrong_prior`:
    every ``B_i`` times 1.3 and the fast pole of every axis slowed by 30 %, the near-unit
    pole kept), with the adaptation mechanism on (:data:`ADAPTIVE_SETTINGS`).
``"pd"``
    Decentralised PD per axis, tuned by :func:`~apc_gateway.baselines.tune_pd_min_itae`
    (minimum ITAE of the flight's step sizes on that axis, 12 s each from rest, overshoot
    at most 5 %, on the same plant and box; derivative filter ``N = 10``).
``"mpc-oracle"``
    :class:`~apc_gateway.baselines.CondensedMpc` on the *true* plant coefficients
    (:data:`DRONE_TRANSFER_FUNCTIONS`, so no model error), horizon 10, box ``[-1, 1]``,
    ``Q = I``, move weight ``R = r I`` with ``r`` chosen on a log grid for the minimum
    total ISE of the flight (:func:`tune_mpc_r`), constant reference (no preview of the
    next waypoint, like the other controllers).

Indices per output: ``ISE = T sum e^2``, ``IAE = T sum |e|``, ``ITAE = T sum t |e|`` over
the whole 48 s flight with ``t`` from 0, the largest overshoot over the setpoint steps (%
of each step) and the steady-state error, the largest ``|e|`` at the last sample of each
12 s segment.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from apc_gateway.baselines import (
    CondensedMpc,
    DecentralizedPid,
    PidGains,
    arx_state,
    arx_to_state_space,
    tune_pd_min_itae,
)
from apc_gateway.control import AdaptationSettings, ArxModel
from plant_emulators.models import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    DroneModel,
    paper_drone_arx,
)

from .closed_loop import ClosedLoopResult, run_closed_loop, summarize
from .scenarios import DRONE_SEGMENT_S, DRONE_WAYPOINTS, drone_scenario

__all__ = [
    "ADAPTIVE_SETTINGS",
    "CONTROLLERS",
    "DOCUMENTED_PD_GAINS",
    "MPC_HORIZON",
    "MPC_R_GRID",
    "SCENARIO",
    "Row",
    "drone_setpoints",
    "drone_step_sizes",
    "markdown_table",
    "rows_of",
    "run_drone_comparison",
    "simulate",
    "true_drone_arx",
    "tune_drone_pd",
    "tune_mpc_r",
    "wrong_prior",
]

SCENARIO = "drone-waypoints"
CONTROLLERS = ("mimo-apc", "mimo-apc-adaptive", "pd", "mpc-oracle")
U_MIN, U_MAX = -1.0, 1.0
MPC_HORIZON = 10
MPC_R_GRID = tuple(float(v) for v in np.logspace(-6, 0, 13))
"""Move weights ``r`` (``R = r I``, ``Q = I``) searched for the minimum total ISE."""

ADAPTIVE_SETTINGS = AdaptationSettings(
    forgetting=0.995,
    p0=100.0,
    reset_threshold=None,
    dead_zone=1e-4,
)
"""Adaptation of ``"mimo-apc-adaptive"``; see :func:`run_drone_comparison` for why."""

DOCUMENTED_PD_GAINS = (
    PidGains(kp=9.107, td=0.2336, n=10.0),
    PidGains(kp=9.107, td=0.2336, n=10.0),
    PidGains(kp=55.53, td=0.0835, n=10.0),
    PidGains(kp=4.274, td=0.0211, n=10.0),
)
"""The tuned drone PD gains as documented (x, y, z, yaw); :func:`tune_drone_pd` recomputes."""


@dataclass(frozen=True)
class Row:
    """Indices of one output of one controller on one scenario (units of the output)."""

    scenario: str
    controller: str
    output: str
    ise: float
    iae: float
    itae: float
    overshoot_pct: float
    steady_state_error: float

    def as_dict(self) -> dict[str, object]:
        """Return a JSON-friendly dict with the keys of the quality report."""
        return asdict(self)


def drone_setpoints() -> np.ndarray:
    """The flight's setpoint schedule, shape ``(N, 4)`` (12 s per waypoint)."""
    per = round(DRONE_SEGMENT_S / DRONE_SAMPLE_TIME)
    return np.repeat(DRONE_WAYPOINTS, per, axis=0)


def drone_step_sizes(axis: int) -> list[float]:
    """Distinct absolute setpoint step sizes of one axis over the flight, from rest."""
    path = np.concatenate(([0.0], DRONE_WAYPOINTS[:, axis]))
    sizes = sorted({round(abs(float(v)), 9) for v in np.diff(path) if abs(v) > 1e-9})
    return sizes


def true_drone_arx() -> tuple[np.ndarray, np.ndarray]:
    """MIMO-ARX ``(A, B)``, shapes ``(2, 4, 4)``, of the plant's exact coefficients."""
    tfs = DRONE_TRANSFER_FUNCTIONS
    A = np.zeros((2, 4, 4))
    B = np.zeros((2, 4, 4))
    A[0] = np.diag([-tf.a1 for tf in tfs])
    A[1] = np.diag([-tf.a2 for tf in tfs])
    B[0] = np.diag([tf.b1 for tf in tfs])
    B[1] = np.diag([tf.b2 for tf in tfs])
    return A, B


def wrong_prior(gain_factor: float = 1.3, tau_factor: float = 1.3) -> ArxModel:
    """The paper's drone model made about 30 % wrong, for the adaptive case.

    Every ``B_i`` is multiplied by ``gain_factor`` (static gain 30 % too high). Each axis'
    denominator ``1 - A1 q^-1 - A2 q^-2 = (1 - p1 q^-1)(1 - p2 q^-1)`` keeps its slow,
    near-unit pole ``p1`` (the integrator-like part; moving it changes the DC gain by
    orders of magnitude) while the fast pole's time constant ``-T / ln p2`` is multiplied
    by ``tau_factor`` (the "off-unit" part of ``A``).
    """
    A, B = paper_drone_arx()
    A_new = np.zeros_like(A)
    T = DRONE_SAMPLE_TIME
    for i in range(A.shape[1]):
        p_slow, p_fast = sorted(np.roots([1.0, -A[0, i, i], -A[1, i, i]]).real, reverse=True)
        p_fast = math.exp(-T / (tau_factor * (-T / math.log(p_fast))))
        A_new[0, i, i] = p_slow + p_fast
        A_new[1, i, i] = -p_slow * p_fast
    return ArxModel(A_new, B * gain_factor)


def _run(
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray], setpoints: np.ndarray
) -> ClosedLoopResult:
    """Closed loop of ``u = policy(y, ysp)`` on a fresh drone at rest."""
    plant = DroneModel()
    T = DRONE_SAMPLE_TIME
    N = setpoints.shape[0]
    y_log = np.empty((N, 4))
    u_log = np.empty((N, 4))
    y = plant.outputs()
    for k in range(N):
        y_log[k] = y
        u = np.asarray(policy(y, setpoints[k]), dtype=float)
        u_log[k] = u
        y = plant.step(u, T)
    return ClosedLoopResult(
        t=T * np.arange(N),
        y=y_log,
        ysp=np.array(setpoints, dtype=float),
        u=u_log,
        prediction_error=np.zeros((N, 4)),
        resets=0,
        sample_time=T,
        output_names=DroneModel.output_names,
        input_names=DroneModel.input_names,
    )


def _pd_result(gains: Sequence[PidGains], setpoints: np.ndarray) -> ClosedLoopResult:
    pid = DecentralizedPid(gains, DRONE_SAMPLE_TIME, U_MIN, U_MAX, 0.0, y0=np.zeros(4))
    return _run(pid.step, setpoints)


def _mpc_result(r_weight: float, setpoints: np.ndarray) -> ClosedLoopResult:
    Phi, Gamma, C = arx_to_state_space(*true_drone_arx())
    mpc = CondensedMpc(
        Phi, Gamma, C, horizon=MPC_HORIZON, Q=1.0, R=r_weight, u_min=U_MIN, u_max=U_MAX
    )
    hist = {"y_prev": np.zeros(4), "u_prev": np.zeros(4)}

    def policy(y: np.ndarray, ysp: np.ndarray) -> np.ndarray:
        x = arx_state(np.vstack([y, hist["y_prev"]]), hist["u_prev"][None, :])
        u = mpc.step(x, ysp, hist["u_prev"])
        hist["y_prev"], hist["u_prev"] = y.copy(), u.copy()
        return u

    return _run(policy, setpoints)


def _apc_result(adaptive: bool, setpoints: np.ndarray) -> ClosedLoopResult:
    if not adaptive:
        controller, plant, _ = drone_scenario(tau=0.3)
    else:
        controller, plant, _ = drone_scenario(tau=0.3, adaptation=ADAPTIVE_SETTINGS)
        # Same driver, horizon and box, but the 30 %-wrong prior model.
        controller = type(controller)(
            wrong_prior(),
            horizon=controller.horizon,
            sample_time=controller.sample_time,
            driver=controller.driver,
            limits=controller.limits,
            adaptation=ADAPTIVE_SETTINGS,
        )
    return run_closed_loop(controller, plant, setpoints)


def simulate(
    controller: str,
    setpoints: np.ndarray | None = None,
    *,
    pd_gains: Sequence[PidGains] | None = None,
    mpc_r: float | None = None,
) -> ClosedLoopResult:
    """Run one controller of :data:`CONTROLLERS` on the drone flight (or ``setpoints``)."""
    sp = drone_setpoints() if setpoints is None else np.asarray(setpoints, dtype=float)
    if controller == "mimo-apc":
        return _apc_result(False, sp)
    if controller == "mimo-apc-adaptive":
        return _apc_result(True, sp)
    if controller == "pd":
        return _pd_result(tune_drone_pd() if pd_gains is None else pd_gains, sp)
    if controller == "mpc-oracle":
        return _mpc_result(tune_mpc_r()[0] if mpc_r is None else mpc_r, sp)
    raise ValueError(f"unknown controller {controller!r}; known: {CONTROLLERS}")


@lru_cache(maxsize=1)
def tune_drone_pd() -> tuple[PidGains, ...]:
    """Tune the four PD loops (x and y share the plant and step sizes, so the gains).

    Each axis: :func:`tune_pd_min_itae` with that axis' step sizes of the flight
    (:func:`drone_step_sizes`), 12 s from rest, box ``[-1, 1]``, overshoot <= 5 %.
    About 6 s; the result matches :data:`DOCUMENTED_PD_GAINS` to the printed digits.
    """
    out: dict[int, PidGains] = {}
    for axis in (0, 2, 3):
        out[axis] = tune_pd_min_itae(
            DroneModel,
            axis,
            drone_step_sizes(axis),
            sample_time=DRONE_SAMPLE_TIME,
            duration=DRONE_SEGMENT_S,
            u_min=U_MIN,
            u_max=U_MAX,
        ).gains
    return (out[0], out[0], out[2], out[3])


def _total_ise(result: ClosedLoopResult) -> float:
    return float(sum(o.ise for o in summarize(result)))


@lru_cache(maxsize=1)
def tune_mpc_r(grid: tuple[float, ...] = MPC_R_GRID) -> tuple[float, dict[float, float]]:
    """Pick the MPC move weight ``r`` of the grid with the minimum total ISE of the flight.

    Returns the best ``r`` and the total ISE (sum over the four outputs) of every ``r``.
    """
    sp = drone_setpoints()
    scores = {r: _total_ise(_mpc_result(r, sp)) for r in grid}
    best = min(scores, key=scores.__getitem__)
    return best, scores


def rows_of(result: ClosedLoopResult, controller: str, scenario: str = SCENARIO) -> list[Row]:
    """Indices of every output of a run (see the module documentation)."""
    changes = np.flatnonzero(np.any(np.diff(result.ysp, axis=0) != 0.0, axis=1)) + 1
    ends = [*(changes - 1).tolist(), result.ysp.shape[0] - 1]
    err = np.abs(result.y - result.ysp)
    rows = []
    for i, o in enumerate(summarize(result)):
        rows.append(
            Row(
                scenario=scenario,
                controller=controller,
                output=o.name,
                ise=o.ise,
                iae=o.iae,
                itae=o.itae,
                overshoot_pct=o.overshoot_pct,
                steady_state_error=float(err[ends, i].max()),
            )
        )
    return rows


def run_drone_comparison(seed: int = 0, *, tune: bool = True) -> list[Row]:
    """Run the four controllers on the drone flight and score them.

    Parameters
    ----------
    seed : int
        Unused: the scenario is deterministic (no noise); kept for the registry's
        uniform signature.
    tune : bool
        ``True`` (default) retunes the PD (:func:`tune_drone_pd`, about 6 s); ``False``
        uses :data:`DOCUMENTED_PD_GAINS`. The MPC weight is always tuned
        (:func:`tune_mpc_r`).

    Returns
    -------
    list of Row
        One per controller (:data:`CONTROLLERS` order) and output (x, y, z, yaw).

    Notes
    -----
    Adaptation settings of ``"mimo-apc-adaptive"`` (:data:`ADAPTIVE_SETTINGS`), picked
    on a small grid (forgetting 1 / 0.995 / 0.98, ``p0`` 0.1 / 1 / 100, dead zone 0 /
    1e-4) for the flight's total ISE: forgetting 0.995 (the paper's range), ``p0 = 100``,
    dead zone 1e-4 (updates stop once the prediction error is at rounding level, so no
    drift while hovering, where the regressor carries no excitation) and no
    error-triggered resets (the plant does not change during the flight; the trace bound,
    ``10 d p0``, still limits covariance wind-up). Its total ISE is within 0.2 % of the
    grid's best (``p0 = 1``), which however overshoots 25 % on yaw; this one stays below
    1 % on every axis.
    """
    del seed
    sp = drone_setpoints()
    gains = tune_drone_pd() if tune else DOCUMENTED_PD_GAINS
    mpc_r = tune_mpc_r()[0]
    rows: list[Row] = []
    for name in CONTROLLERS:
        rows += rows_of(simulate(name, sp, pd_gains=gains, mpc_r=mpc_r), name)
    return rows


def _improvement(value: float, ref: float) -> str:
    return f"{100.0 * (ref - value) / ref:.1f}" if ref > 0 else "n/a"


def markdown_table(rows: Sequence[Row], outputs: Sequence[str] = ("x", "y")) -> str:
    """Table-1-shaped markdown: per axis and controller, ISE/IAE/ITAE and % better than PD."""
    by = {(r.scenario, r.controller, r.output): r for r in rows}
    lines = [
        "| axis | controller | ISE | IAE | ITAE | ISE vs PD % | IAE vs PD % | ITAE vs PD % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    scenarios = list(dict.fromkeys(r.scenario for r in rows))
    controllers = list(dict.fromkeys(r.controller for r in rows))
    for scen, out, ctrl in itertools.product(scenarios, outputs, controllers):
        row = by.get((scen, ctrl, out))
        if row is None:
            continue
        pd = by.get((scen, "pd", out))
        imp = (
            [_improvement(getattr(row, k), getattr(pd, k)) for k in ("ise", "iae", "itae")]
            if pd is not None and ctrl != "pd"
            else ["-", "-", "-"]
        )
        lines.append(
            f"| {out} | {ctrl} | {row.ise:.4f} | {row.iae:.4f} | {row.itae:.3f} | "
            + " | ".join(imp)
            + " |"
        )
    return "\n".join(lines) + "\n"

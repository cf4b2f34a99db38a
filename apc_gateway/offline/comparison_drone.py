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
    ``Np = 4``, first-order driver ``tau = 0.3 s`` per axis (our choice: the paper does not
    give it), no adaptation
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

Scenario ``"drone-waypoints-tuned-driver"``
------------------------------------------
The same flight, plant, box, model, ``Np = 4`` and adaptation for ``"mimo-apc"`` and
``"mimo-apc-adaptive"``, but each axis' first-order driver time constant is tuned by the
PD's objective and constraint (:func:`tune_apc_driver`, :data:`DOCUMENTED_APC_TAUS`,
:data:`TUNED_DRIVER_NOTE_MD`): minimum ITAE of that axis' flight step sizes, each 12 s
from rest, overshoot at most 5 %. The main scenario keeps our ``tau = 0.3 s``,
so the PD there is tuned for the comparison's objective and the APC is not (0.3 s is ours,
not the paper's: it does not give the drone's driver); this one
tunes both the same way (:func:`run_drone_tuned_driver`). Search in ``log tau`` over
:data:`APC_TAU_BOUNDS` ``= [T/2, 3 s]``, 9-point grid then bounded Brent; result
``tau = 0.068 s`` for x and y and ``0.033 s`` (the lower bound) for z and yaw. The taus
are tuned on the fixed model; ``"mimo-apc-adaptive"`` with them overshoots more than 5 %
on the flight (7.3 % on x and y, 18.6 % on yaw).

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
from numpy.typing import ArrayLike
from scipy.optimize import minimize_scalar

from apc_gateway.baselines import (
    CondensedMpc,
    DecentralizedPid,
    PidGains,
    arx_state,
    arx_to_state_space,
    tune_pd_min_itae,
)
from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
    ParameterError,
    itae,
    overshoot,
)
from plant_emulators.models import (
    DRONE_SAMPLE_TIME,
    DRONE_TRANSFER_FUNCTIONS,
    DroneModel,
    paper_drone_arx,
)

from .closed_loop import ClosedLoopResult, run_closed_loop, summarize
from .scenarios import DRONE_SEGMENT_S, DRONE_WAYPOINTS

__all__ = [
    "ADAPTIVE_SETTINGS",
    "APC_TAU_BOUNDS",
    "CONTROLLERS",
    "DOCUMENTED_APC_TAUS",
    "DOCUMENTED_PD_GAINS",
    "MPC_HORIZON",
    "MPC_R_GRID",
    "OUR_TAU",
    "SCENARIO",
    "SCENARIO_TUNED",
    "TUNED_CONTROLLERS",
    "TUNED_DRIVER_NOTE_MD",
    "ApcTauTuning",
    "Row",
    "drone_setpoints",
    "drone_step_sizes",
    "markdown_table",
    "rows_of",
    "run_drone_comparison",
    "run_drone_tuned_driver",
    "score_apc_steps",
    "simulate",
    "true_drone_arx",
    "tune_apc_axis",
    "tune_apc_driver",
    "tune_drone_pd",
    "tune_mpc_r",
    "wrong_prior",
]

SCENARIO = "drone-waypoints"
SCENARIO_TUNED = "drone-waypoints-tuned-driver"
CONTROLLERS = ("mimo-apc", "mimo-apc-adaptive", "pd", "mpc-oracle")
TUNED_CONTROLLERS = ("mimo-apc", "mimo-apc-adaptive")
"""Controllers of :data:`SCENARIO_TUNED` (same names; the scenario carries the variant)."""
U_MIN, U_MAX = -1.0, 1.0
APC_HORIZON = 4
OUR_TAU = 0.3
"""Our driver time constant (s), every axis, of the main scenario. The paper does not give
the drone's driver block coefficients; 0.3 s is our choice (a^Np = e^-0.88 at Np = 4)."""
APC_TAU_BOUNDS = (DRONE_SAMPLE_TIME / 2.0, 3.0)
"""Search interval of the driver time constant (s), see :func:`tune_apc_driver`."""
OVERSHOOT_MAX = 5.0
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

DOCUMENTED_APC_TAUS = (0.06958, 0.06958, 0.033, 0.033)
"""Tuned driver time constants (s) as documented (x, y, z, yaw); :func:`tune_apc_driver`
recomputes. z and yaw sit on the lower bound of :data:`APC_TAU_BOUNDS`."""

TUNED_DRIVER_NOTE_MD = (
    "Scenario `drone-waypoints-tuned-driver` tunes the MIMO-APC the way the PD is tuned. "
    "Its only tuned parameter is the time constant tau of each axis' first-order driver "
    "(model of eqs. (43)-(47), Np = 4 and box [-1, 1] unchanged). The objective and "
    "method are the PD's: minimum ITAE summed over the axis' step sizes of the flight "
    "(x, y: 1 and 2 m; z: 0.5 and 1 m; yaw: 0.5 and 1.5 rad), each a 12 s step from rest "
    "on the same plant and box, subject to overshoot <= 5 %. The search runs in log tau "
    "over [T/2, 3 s] = [0.033, 3] s: a 9-point grid, then a bounded Brent refinement of "
    "the penalised objective ITAE (1 + 10 max(0, overshoot - 5)) "
    "(`comparison_drone.tune_apc_driver`, about 1.3 s). Below T/2 the driver asks for "
    "the setpoint itself at the end of the horizon (a^Np <= e^-8), so the lower bound is "
    "the 'as fast as the box allows' end. "
    f"Result: tau = {DOCUMENTED_APC_TAUS[0]:.4f} s for x and y (which share the plant and "
    "the step sizes; step-test ITAE 0.506 against 0.698 at our 0.3 s, overshoot "
    f"2.5 %) and tau = {DOCUMENTED_APC_TAUS[2]:.3f} s, the lower bound, for z and yaw, "
    "where the step-test ITAE keeps falling towards tau = 0. The overshoot bound is not "
    "active on any axis. On the flight the tuned `mimo-apc` has ITAE 51.64 (x) and 70.60 "
    "(y), 1.1 % and 0.5 % below the PD's 52.23 and 70.99, and ISE within 0.6 % of the MPC "
    "oracle's on x and y; on yaw its ITAE stays 21 % above the PD's. `mimo-apc-adaptive` "
    "uses the same taus, which were tuned on the fixed model. On the flight it overshoots "
    "12.3 % on x and y and 7.6 % on yaw, so it breaks the 5 % bound the tuning enforced."
)
"""How the driver of :data:`SCENARIO_TUNED` was tuned, markdown (for docs/results.md)."""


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


def _apc_controller(taus: float | ArrayLike, adaptive: bool) -> MimoApc:
    """MIMO-APC of the flight with first-order driver time constant(s) ``taus`` (s).

    ``adaptive=False``: the paper's fixed model (as
    :func:`~apc_gateway.offline.scenarios.drone_scenario`); ``True``: :func:`wrong_prior`
    with :data:`ADAPTIVE_SETTINGS`. ``Np = 4`` and the box ``[-1, 1]`` either way.
    """
    T = DRONE_SAMPLE_TIME
    model = wrong_prior() if adaptive else ArxModel(*paper_drone_arx())
    return MimoApc(
        model,
        horizon=APC_HORIZON,
        sample_time=T,
        driver=DriverBlock.first_order(taus, T, APC_HORIZON, outputs=4),
        limits=ActuatorLimits(U_MIN, U_MAX, size=4),
        adaptation=ADAPTIVE_SETTINGS if adaptive else None,
    )


def _apc_result(
    adaptive: bool, setpoints: np.ndarray, taus: float | ArrayLike = OUR_TAU
) -> ClosedLoopResult:
    return run_closed_loop(_apc_controller(taus, adaptive), DroneModel(), setpoints)


def simulate(
    controller: str,
    setpoints: np.ndarray | None = None,
    *,
    pd_gains: Sequence[PidGains] | None = None,
    mpc_r: float | None = None,
    taus: float | ArrayLike | None = None,
) -> ClosedLoopResult:
    """Run one controller of :data:`CONTROLLERS` on the drone flight (or ``setpoints``).

    Parameters
    ----------
    controller : str
        A name of :data:`CONTROLLERS`.
    setpoints : ndarray, shape (N, 4), optional
        Default :func:`drone_setpoints`.
    pd_gains : sequence of PidGains, optional
        ``"pd"`` only; default :func:`tune_drone_pd`.
    mpc_r : float, optional
        ``"mpc-oracle"`` only; default the best of :func:`tune_mpc_r`.
    taus : float or array_like, shape (4,), optional
        ``"mimo-apc"`` and ``"mimo-apc-adaptive"`` only: driver time constant(s) in s;
        default :data:`OUR_TAU` on every axis.

    Returns
    -------
    ClosedLoopResult
    """
    sp = drone_setpoints() if setpoints is None else np.asarray(setpoints, dtype=float)
    tau = OUR_TAU if taus is None else taus
    if controller == "mimo-apc":
        return _apc_result(False, sp, tau)
    if controller == "mimo-apc-adaptive":
        return _apc_result(True, sp, tau)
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


@dataclass(frozen=True)
class ApcTauTuning:
    """Result of tuning one axis' driver time constant (:func:`tune_apc_axis`).

    Attributes
    ----------
    tau : float
        The tuned time constant, s.
    itae : float
        Sum of the ITAEs of the axis' step tests (output units s^2).
    overshoot : float
        Largest overshoot of those steps, % of the step.
    evaluations : int
        Sets of step tests simulated.
    """

    tau: float
    itae: float
    overshoot: float
    evaluations: int


def score_apc_steps(
    axis: int, tau: float, steps: Sequence[float] | None = None
) -> tuple[float, float]:
    """Step tests of the fixed-model MIMO-APC on one axis, the PD's tuning experiment.

    Each step of ``steps`` (default :func:`drone_step_sizes` of ``axis``) is run from rest
    on a fresh :class:`~plant_emulators.models.DroneModel` for ``DRONE_SEGMENT_S`` (12 s),
    the other setpoints held at 0, with the paper's model, ``Np = 4``, box ``[-1, 1]``
    and driver time constant ``tau`` on every axis (the axes are decoupled, so only
    ``axis``' value matters).

    Returns
    -------
    itae : float
        Sum over the steps of ``T sum t |e|`` of output ``axis`` (t from each step).
    overshoot : float
        Largest overshoot over the steps, % of the step (:func:`apc_gateway.control.overshoot`).
    """
    T = DRONE_SAMPLE_TIME
    n = round(DRONE_SEGMENT_S / T)
    total, worst = 0.0, 0.0
    for step in drone_step_sizes(axis) if steps is None else steps:
        sp = np.zeros((n, 4))
        sp[:, axis] = step
        res = _apc_result(False, sp, tau)
        ys = res.y[:, axis]
        if not np.isfinite(ys).all():
            return math.inf, math.inf
        total += float(itae(ys, step, T))
        worst = max(worst, overshoot(ys, 0.0, float(step)))
    return total, worst


def tune_apc_axis(
    axis: int,
    *,
    bounds: tuple[float, float] = APC_TAU_BOUNDS,
    overshoot_max: float = OVERSHOOT_MAX,
    grid: int = 9,
) -> ApcTauTuning:
    """Minimum-ITAE driver time constant of one axis subject to ``overshoot <= overshoot_max``.

    The objective, constraint, experiment and grid size of
    :func:`~apc_gateway.baselines.tune_min_itae` (the PD's), in the one parameter
    ``log tau``: a ``grid``-point log grid over ``bounds``; the best feasible point is
    refined by bounded Brent (:func:`scipy.optimize.minimize_scalar`, ``xatol = 1e-4`` in
    ``log tau``) on the penalised objective ``ITAE (1 + 10 max(0, overshoot -
    overshoot_max))`` between the grid point's neighbours; the refined point is kept only
    if it is feasible and better. One parameter, so Brent replaces Nelder-Mead.

    Raises
    ------
    ParameterError
        If no grid point meets the overshoot bound or the bounds are not ``0 < lo < hi``.
    """
    if not (0.0 < bounds[0] < bounds[1]):
        raise ParameterError(f"bounds must satisfy 0 < low < high, got {bounds}")
    evaluations = 0

    def score(z: float) -> tuple[float, float]:
        nonlocal evaluations
        evaluations += 1
        return score_apc_steps(axis, math.exp(z))

    zs = np.linspace(math.log(bounds[0]), math.log(bounds[1]), grid)
    scores = [score(float(z)) for z in zs]
    feasible = [i for i, sc in enumerate(scores) if sc[1] <= overshoot_max]
    if not feasible:
        raise ParameterError(f"no grid point meets overshoot <= {overshoot_max} %")
    i_best = min(feasible, key=lambda i: scores[i][0])
    best_z, best = float(zs[i_best]), scores[i_best]

    def penalised(z: float) -> float:
        j, os_ = score(z)
        return j * (1.0 + 10.0 * max(0.0, os_ - overshoot_max))

    lo, hi = float(zs[max(i_best - 1, 0)]), float(zs[min(i_best + 1, grid - 1)])
    res = minimize_scalar(penalised, bounds=(lo, hi), method="bounded", options={"xatol": 1e-4})
    z_opt = float(np.clip(res.x, lo, hi))
    sc = score(z_opt)
    if sc[1] <= overshoot_max and sc[0] < best[0]:
        best_z, best = z_opt, sc
    return ApcTauTuning(math.exp(best_z), best[0], best[1], evaluations)


@lru_cache(maxsize=1)
def tune_apc_driver() -> tuple[float, float, float, float]:
    """Tune the first-order driver time constant of every axis (x, y, z, yaw), in s.

    Each axis: :func:`tune_apc_axis` (minimum ITAE of the axis' flight step sizes, 12 s
    each from rest, overshoot <= 5 %, the paper's fixed model, ``Np = 4``, box
    ``[-1, 1]``, ``tau`` in :data:`APC_TAU_BOUNDS`), the PD's objective and method
    (:func:`tune_drone_pd`). x and y share the plant and step sizes, so they share
    ``tau``. Under a second; the result matches :data:`DOCUMENTED_APC_TAUS`.
    """
    out = {axis: tune_apc_axis(axis).tau for axis in (0, 2, 3)}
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


def run_drone_comparison(
    seed: int = 0, *, tune: bool = True, traces: dict[str, ClosedLoopResult] | None = None
) -> list[Row]:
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
    traces : dict, optional
        If given, filled with ``{controller: ClosedLoopResult}`` of every run.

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
    ``10 d p0``, still limits covariance wind-up). Re-run with the noise-gated
    adaptation of this version: its total ISE is within 0.01 % of the grid's best
    (dead zone 0); every grid point overshoots 3-4.3 % (the first manoeuvre, before the
    noise level is known, is flown on the wrong prior).
    """
    del seed
    sp = drone_setpoints()
    gains = tune_drone_pd() if tune else DOCUMENTED_PD_GAINS
    mpc_r = tune_mpc_r()[0]
    rows: list[Row] = []
    for name in CONTROLLERS:
        result = simulate(name, sp, pd_gains=gains, mpc_r=mpc_r)
        if traces is not None:
            traces[name] = result
        rows += rows_of(result, name)
    return rows


def run_drone_tuned_driver(
    seed: int = 0, *, tune: bool = True, traces: dict[str, ClosedLoopResult] | None = None
) -> list[Row]:
    """Scenario :data:`SCENARIO_TUNED`: both MIMO-APCs with the tuned driver.

    Parameters
    ----------
    seed : int
        Unused (deterministic scenario); kept for the registry's uniform signature.
    tune : bool
        ``True`` (default) retunes the driver (:func:`tune_apc_driver`, about 1 s);
        ``False`` uses :data:`DOCUMENTED_APC_TAUS`.
    traces : dict, optional
        If given, filled with ``{controller: ClosedLoopResult}`` of every run.

    Returns
    -------
    list of Row
        One per controller (:data:`TUNED_CONTROLLERS` order) and output, scenario
        :data:`SCENARIO_TUNED`. Everything but the driver's time constants is as in
        :func:`run_drone_comparison` (same flight, plant, box, model, ``Np``;
        ``"mimo-apc-adaptive"`` keeps :func:`wrong_prior` and :data:`ADAPTIVE_SETTINGS`).
    """
    del seed
    sp = drone_setpoints()
    taus = tune_apc_driver() if tune else DOCUMENTED_APC_TAUS
    rows: list[Row] = []
    for name in TUNED_CONTROLLERS:
        result = simulate(name, sp, taus=taus)
        if traces is not None:
            traces[name] = result
        rows += rows_of(result, name, SCENARIO_TUNED)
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

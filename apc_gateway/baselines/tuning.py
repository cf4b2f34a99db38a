"""Tuning of the PID baselines: minimum ITAE under an overshoot bound, and Johansson's PI.

Method (:func:`tune_min_itae`)
------------------------------
One loop is tuned on the *same plant model and input box* as the comparison. The plant
starts at rest (``plant_factory()``), the other inputs are held at ``u0``, and the tuned
loop sees a setpoint step of size ``step`` on output ``axis`` at ``t = 0``. The objective
is the ITAE ``T sum t |e|`` of that output over ``duration`` seconds (the index of
:func:`apc_gateway.control.itae`), subject to ``overshoot <= overshoot_max`` percent of
the step. The search is bounded and runs in log-parameters:

1. a grid of ``grid`` points per parameter over the bounds; the best *feasible* point
   (overshoot within the bound) is kept;
2. a Nelder-Mead refinement from it on the penalised objective
   ``ITAE (1 + 10 max(0, overshoot - overshoot_max))``, parameters clipped to the bounds;
3. the refined point is accepted only if it is feasible and better than the grid point.

The optimum of such a problem normally lies on the overshoot bound, so the penalty is
steep; the feasibility check in step 3 makes the result honour the bound exactly.

Johansson's PI (:func:`johansson_pi`)
-------------------------------------
Johansson (2000), "The quadruple-tank process", section VI, gives a decentralised PI for
the minimum-phase point P-: ``(K1, Ti1) = (3.0, 30 s)`` (``v1`` from ``y1``) and
``(K2, Ti2) = (2.7, 40 s)`` (``v2`` from ``y2``), gains in V of pump voltage per V of
level signal ``y = kc h`` (kc = 0.5 V/cm). For another rig (the paper's Table 3, or P+)
the gains are *rescaled* loop by loop so that each loop keeps the same shape: with the
diagonal element approximated by a first-order lag ``g_ii(s) = K_ii / (1 + T_i s)`` at the
operating point (the direct path through tank ``i``), the PI ``K (1 + 1/(Ti s))`` gives the
same loop transfer function in normalised time ``s T_i`` when ``K K_ii`` and ``Ti / T_i``
are kept, so::

    K_new  = K_P- * K_ii(P-) / K_ii(new),    Ti_new = Ti_P- * T_i(new) / T_i(P-)

with ``K_ii = gamma_i k_i kc T_i / A_i`` and ``T_i = (A_i / a_i) sqrt(2 h_i / g)``
(Johansson's eqs. for the linearised model). This is chosen over re-tuning because it
carries Johansson's own (published, experimentally validated) trade-off to the other rig
instead of ours, and it is deterministic; :func:`tune_min_itae` with ``ti_bounds`` is
the alternative when a method-matched PI is wanted. The coupling (``1 - gamma``) is not
rescaled: on the paper's tank the diagonal gains carry ``gamma = 0.7/0.6`` like P-.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from apc_gateway.control import ParameterError, itae, overshoot

from .pid import DecentralizedPid, PidGains

__all__ = [
    "JOHANSSON_P_MINUS",
    "StepScore",
    "TuningResult",
    "diagonal_lag",
    "johansson_pi",
    "score_step",
    "tune_min_itae",
    "tune_pd_min_itae",
]

JOHANSSON_P_MINUS = (PidGains(kp=3.0, ti=30.0), PidGains(kp=2.7, ti=40.0))
"""Johansson (2000) decentralised PI at P-: loop 1 (v1, y1), loop 2 (v2, y2)."""


@dataclass(frozen=True)
class StepScore:
    """Score of one setpoint step: ITAE (output units s^2) and overshoot (% of the step)."""

    itae: float
    overshoot: float


@dataclass(frozen=True)
class TuningResult:
    """Result of :func:`tune_min_itae`.

    Attributes
    ----------
    gains : PidGains
        The tuned loop.
    itae : float
        Its ITAE on the tuning step.
    overshoot : float
        Its overshoot in % of the step.
    evaluations : int
        Closed-loop simulations run.
    """

    gains: PidGains
    itae: float
    overshoot: float
    evaluations: int


def score_step(
    plant_factory: Callable[[], object],
    axis: int,
    step: float,
    gains: PidGains,
    *,
    sample_time: float,
    duration: float,
    u_min: ArrayLike,
    u_max: ArrayLike,
    u0: ArrayLike = 0.0,
) -> StepScore:
    """Simulate one loop's setpoint step on a fresh plant and score it.

    Parameters
    ----------
    plant_factory : callable
        Returns a new plant at rest (``step(u, dt) -> y``, ``outputs()``).
    axis : int
        Index of the output and of the input of the loop.
    step : float
        Setpoint step on ``y[axis]`` from its initial value, output units.
    gains : PidGains
        The loop; the other inputs are held at ``u0``.
    sample_time, duration : float
        Seconds.
    u_min, u_max, u0 : array_like, shape (s,) or scalar
        The input box and the operating-point input.
    """
    plant = plant_factory()
    y = np.asarray(plant.outputs(), dtype=float)  # type: ignore[attr-defined]
    s = y.size
    u_hold = np.broadcast_to(np.asarray(u0, dtype=float), (s,)).copy()
    lo = np.broadcast_to(np.asarray(u_min, dtype=float), (s,))
    hi = np.broadcast_to(np.asarray(u_max, dtype=float), (s,))
    pid = DecentralizedPid(
        [gains], sample_time, lo[axis], hi[axis], u_hold[axis], y0=y[axis : axis + 1]
    )
    y_start = float(y[axis])
    sp = np.array([y_start + step])
    n_steps = round(duration / sample_time)
    ys = np.empty(n_steps)
    u = u_hold.copy()
    for k in range(n_steps):
        ys[k] = y[axis]
        u[axis] = pid.step(y[axis : axis + 1], sp)[0]
        y = plant.step(u, sample_time)  # type: ignore[attr-defined]
    if not np.isfinite(ys).all():
        return StepScore(math.inf, math.inf)
    return StepScore(float(itae(ys, sp[0], sample_time)), overshoot(ys, y_start, float(sp[0])))


def tune_min_itae(
    plant_factory: Callable[[], object],
    axis: int,
    step: float | ArrayLike,
    *,
    sample_time: float,
    duration: float,
    u_min: ArrayLike,
    u_max: ArrayLike,
    u0: ArrayLike = 0.0,
    kp_bounds: tuple[float, float],
    td_bounds: tuple[float, float] | None = None,
    ti_bounds: tuple[float, float] | None = None,
    n: float = 10.0,
    overshoot_max: float = 5.0,
    grid: int = 9,
    maxiter: int = 200,
) -> TuningResult:
    """Minimise the ITAE of a setpoint step subject to ``overshoot <= overshoot_max``.

    The structure follows the bounds given: ``td_bounds`` adds derivative action,
    ``ti_bounds`` integral action (P, PD, PI or PID). See the module documentation for
    the method. ``step`` may be a sequence of step sizes (each from rest): the objective
    is then the sum of their ITAEs and the bound applies to the largest overshoot, which
    matters on a saturating plant, where the response depends on the step size. ``kp``
    carries the loop's sign: give negative bounds for reverse action.

    Returns
    -------
    TuningResult

    Raises
    ------
    ParameterError
        If no grid point meets the overshoot bound.
    """
    sign = 1.0 if kp_bounds[0] > 0 else -1.0
    bounds = [tuple(sorted((abs(kp_bounds[0]), abs(kp_bounds[1]))))]
    names = ["kp"]
    for name, b in (("td", td_bounds), ("ti", ti_bounds)):
        if b is not None:
            if not (0 < b[0] < b[1]):
                raise ParameterError(f"{name}_bounds must satisfy 0 < low < high, got {b}")
            bounds.append(b)
            names.append(name)
    if not (0 < bounds[0][0] < bounds[0][1]):
        raise ParameterError(f"kp_bounds must not contain 0, got {kp_bounds}")
    lo = np.log([b[0] for b in bounds])
    hi = np.log([b[1] for b in bounds])
    evaluations = 0

    def gains_of(z: np.ndarray) -> PidGains:
        p = dict(zip(names, np.exp(np.clip(z, lo, hi)), strict=True))
        return PidGains(
            kp=sign * float(p["kp"]),
            ti=float(p.get("ti", math.inf)),
            td=float(p.get("td", 0.0)),
            n=n,
        )

    steps = [float(v) for v in np.atleast_1d(np.asarray(step, dtype=float))]

    def score(z: np.ndarray) -> StepScore:
        nonlocal evaluations
        evaluations += 1
        scores = [
            score_step(
                plant_factory,
                axis,
                v,
                gains_of(z),
                sample_time=sample_time,
                duration=duration,
                u_min=u_min,
                u_max=u_max,
                u0=u0,
            )
            for v in steps
        ]
        return StepScore(sum(x.itae for x in scores), max(x.overshoot for x in scores))

    def penalised(z: np.ndarray) -> float:
        sc = score(z)
        return sc.itae * (1.0 + 10.0 * max(0.0, sc.overshoot - overshoot_max))

    axes = [np.linspace(a, b, grid) for a, b in zip(lo, hi, strict=True)]
    best_z, best = None, None
    for point in np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(names)):
        sc = score(point)
        if sc.overshoot <= overshoot_max and (best is None or sc.itae < best.itae):
            best_z, best = point, sc
    if best is None or best_z is None:
        raise ParameterError(f"no grid point meets overshoot <= {overshoot_max} %")
    res = minimize(
        penalised,
        best_z,
        method="Nelder-Mead",
        options={"xatol": 1e-4, "fatol": 1e-6 * best.itae, "maxiter": maxiter},
    )
    z_opt = np.clip(res.x, lo, hi)
    sc = score(z_opt)
    if sc.overshoot <= overshoot_max and sc.itae < best.itae:
        best_z, best = z_opt, sc
    return TuningResult(gains_of(best_z), best.itae, best.overshoot, evaluations)


def tune_pd_min_itae(
    plant_factory: Callable[[], object],
    axis: int,
    step: float | ArrayLike,
    *,
    sample_time: float,
    duration: float,
    u_min: ArrayLike,
    u_max: ArrayLike,
    u0: ArrayLike = 0.0,
    kp_bounds: tuple[float, float] = (0.01, 1000.0),
    td_bounds: tuple[float, float] = (0.01, 10.0),
    n: float = 10.0,
    overshoot_max: float = 5.0,
    grid: int = 9,
) -> TuningResult:
    """PD version of :func:`tune_min_itae` (the drone's PD baseline of the paper's Table 1).

    Example, the drone's x axis on the comparison's box ``[-1, 1]``, with the step sizes
    of the flight's x axis (``DRONE_WAYPOINTS``) and its 12 s segments::

        tune_pd_min_itae(DroneModel, 0, [1.0, 2.0], sample_time=0.066, duration=12.0,
                         u_min=-1.0, u_max=1.0)
    """
    return tune_min_itae(
        plant_factory,
        axis,
        step,
        sample_time=sample_time,
        duration=duration,
        u_min=u_min,
        u_max=u_max,
        u0=u0,
        kp_bounds=kp_bounds,
        td_bounds=td_bounds,
        n=n,
        overshoot_max=overshoot_max,
        grid=grid,
    )


# The quadruple-tank rigs as in ``plant_emulators.models.QUADTANK_PARAMETER_SETS`` (the
# gateway must not import the emulators; a test checks the copy):
# (A, a, k, gamma, kc, g, v_nominal).
_RIGS: dict[str, tuple] = {
    "paper": ((4.9,) * 4, (0.03,) * 4, (1.6, 1.6), (0.7, 0.6), 0.5, 981.0, (2.5, 2.5)),
    "johansson-minus": (
        (28.0, 32.0, 28.0, 32.0),
        (0.071, 0.057, 0.071, 0.057),
        (3.33, 3.35),
        (0.70, 0.60),
        0.5,
        981.0,
        (3.0, 3.0),
    ),
    "johansson-plus": (
        (28.0, 32.0, 28.0, 32.0),
        (0.071, 0.057, 0.071, 0.057),
        (3.14, 3.29),
        (0.43, 0.34),
        0.5,
        981.0,
        (3.15, 3.15),
    ),
}


def diagonal_lag(params_name: str) -> tuple[np.ndarray, np.ndarray]:
    """Static gains ``K_ii`` (V/V) and time constants ``T_i`` (s) of the direct paths.

    ``K_ii = gamma_i k_i kc T_i / A_i``, ``T_i = (A_i / a_i) sqrt(2 h_i / g)`` at the
    equilibrium levels ``h`` of the rig's nominal pump voltages.
    """
    try:
        A, a, k, gam, kc, g, v = (np.asarray(x, dtype=float) for x in _RIGS[params_name])
    except KeyError:
        raise ParameterError(
            f"unknown parameter set {params_name!r}; known: {sorted(_RIGS)}"
        ) from None
    q1, q2 = k * v  # pump flows, cm^3/s
    # Outflow of each lower tank equals everything that enters it at equilibrium.
    flow = np.array([gam[0] * q1 + (1 - gam[1]) * q2, gam[1] * q2 + (1 - gam[0]) * q1])
    h = (flow / a[:2]) ** 2 / (2.0 * g)
    T = A[:2] / a[:2] * np.sqrt(2.0 * h / g)
    K = gam * k * kc * T / A[:2]
    return K, T


def johansson_pi(params_name: str) -> tuple[PidGains, PidGains]:
    """Johansson's (2000) decentralised PI, rescaled to a parameter set if needed.

    Parameters
    ----------
    params_name : str
        ``"johansson-minus"`` returns the published P- gains unchanged; ``"paper"`` and
        ``"johansson-plus"`` return them rescaled by the ratio of static gains and time
        constants of the diagonal elements (module documentation, :func:`diagonal_lag`).

    Returns
    -------
    tuple of PidGains
        Loop 1 (``v1`` from ``y1``) and loop 2 (``v2`` from ``y2``).

    Notes
    -----
    At the non-minimum-phase point P+ diagonal decentralised PI is a poor structure
    (Johansson uses a much slower, detuned design there); the rescaled gains are given
    for completeness and are not validated here.
    """
    K_new, T_new = diagonal_lag(params_name)
    if params_name == "johansson-minus":
        return JOHANSSON_P_MINUS
    K_ref, T_ref = diagonal_lag("johansson-minus")
    one, two = (
        PidGains(kp=float(g.kp * K_ref[i] / K_new[i]), ti=float(g.ti * T_new[i] / T_ref[i]))
        for i, g in enumerate(JOHANSSON_P_MINUS)
    )
    return one, two

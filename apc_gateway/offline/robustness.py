"""Robustness sweep of the adaptive MIMO-APC on the paper's quadruple tank (T = 1 s).

The sweep's design is :data:`DESCRIPTION_MD` (rendered into ``docs/results.md``); it is
built from the constants of this module, so the two cannot drift apart. In short:

plant-model mismatch
    The paper's Table 3 tank with ``k1, k2, a1..a4`` each scaled by an independent factor
    uniform in ``[0.7, 1.3]``. A draw whose schedule is physically unreachable (some
    setpoint's steady state needs a pump voltage outside ``[0, 10]`` V or a tank at its
    rim; mostly after ``g1 -> 0.6``, which narrows the reachable ratio of the lower tanks'
    outflows to ``[0.67, 1.5]``) is rejected and redrawn (:func:`feasible`): no controller
    can track it, so it says nothing about the controller. The count is reported.
sensor noise
    Gaussian, std uniform in ``[0, 0.01]`` V on both levels.
poor prior (cold start)
    :func:`cold_start_prior`: the model a commissioning engineer has *before any test on
    the rig*, from the nominal data sheet alone: each pump drives only its own lower tank
    through a first-order lag with Johansson's linearised gain and time constant
    (:func:`~apc_gateway.baselines.tuning.diagonal_lag`, ``K = (2.79, 1.96)``, ``T =
    (24.4, 20.0)`` s), ZOH-discretised at ``T = 1 s`` in the controller's increments form
    (``n = m = 2``, second lags zero). No interaction (the nominal linearisation's static
    gain has off-diagonal terms 1.59 and 0.98), no upper-tank dynamics, none of the drawn
    mismatch; the same for every draw. A short noisy bump test was the alternative; it
    would already carry part of the interaction, so the data-sheet model is the poorer and
    the more honest "cold start". The previous sweep's prior (800 s PRBS on the nominal
    plant) is kept as :func:`nominal_prior` for comparison only.
schedule (:data:`EVENTS`, 480 s)
    ``y1 + 0.5`` V at 10 s, ``y2 + 0.5`` V at 130 s, the paper's online valve change
    ``g1 0.7 -> 0.6`` at 250 s (setpoints held), both back at 370 s.
supervision
    The tank comparison's adaptation (:data:`~apc_gateway.offline.comparison_tank.ADAPTATION`:
    forgetting 1, ``p0 = 1``, hold-off 20, dead zone 0.004 V), but its 0.15 V threshold
    cannot fire on this slow tank. The sweep's threshold follows a documented rule,
    :func:`reset_threshold`: 4 standard deviations of the one-step prediction error that the
    *largest* specified sensor noise causes through the prior's predictor (std ``2.4 x
    0.01`` V, threshold ``(0.096, 0.0956)`` V), i.e. a rare false alarm from noise alone.
    Off: the same settings with ``reset_threshold=None``. :data:`SUPERVISION`.

Success (:func:`judge`, unchanged from the previous sweep, the windows now also split at
the valve change): on the noise-free outputs, finite; over the last 20 % of every window
between events ``|y - y_sp| < 0.1`` V on both outputs; no tank at its rim or lower tank
empty in those tails; each pump's peak-to-peak over those tails below 1 V.

Measured (100 draws, seed 0, 24 infeasible draws rejected; ``run_robustness(100, 0)``,
about 7-11 s for both settings): 100 % success with and without supervision, identical
median worst tail error 0.0125 V (max 0.025 V), median IAE 14.8 V s. Supervision on fired
**one** reset in 100 draws (at the return step, on a draw with noise std 0.009 V). The
reason: without noise, the valve change's one-step error on the drawn plants is
0.035 V median, 0.062 V max, below what the specified noise alone produces (std up to
0.024 V); one-step errors of a tank with ``T1 = 24`` s sampled at 1 s are small, so an
error threshold cannot separate the paper's valve move from sensor noise. Sensitivity
(``threshold_sigmas``): 3 sigma (0.072 V) gives 8 resets in 7 draws, all within 1 s
after an event; 2 sigma 130 resets in 56 draws, 1 sigma 975 in 96; success stays 100 %
and the medians move by < 0.001 V in every case. With adaptation frozen (the cold
prior alone, delta form) 98 %; with the identified prior 100 %. The target (>= 95 % with
supervision) is met; the sweep does not show a benefit of the supervision, because the
offset-free delta-form loop already recovers from every draw within the windows.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from apc_gateway.baselines.tuning import diagonal_lag
from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
    overshoot,
)
from plant_emulators.models.quadtank import (
    QUADTANK_PARAMETER_SETS,
    QuadTankModel,
    QuadTankParams,
    equilibrium,
    linearize,
)

from .comparison_tank import (
    ADAPTATION,
    RATE_MAX,
    SAMPLE_TIME,
    TAU,
    U_MAX,
    U_MIN,
    fit_prior,
    select_horizon,
)

__all__ = [
    "CONTROLLER",
    "DESCRIPTION_MD",
    "DURATION",
    "EVENTS",
    "MISMATCH",
    "NOISE_MAX",
    "SENSOR_FAULT",
    "SUPERVISION",
    "THRESHOLD_SIGMAS",
    "TOLERANCE",
    "Case",
    "DrawResult",
    "cold_start_prior",
    "draw_cases",
    "draw_cases_counted",
    "fault_clear_overshoot",
    "feasible",
    "judge",
    "nominal_prior",
    "prediction_error_std",
    "reset_threshold",
    "run_case",
    "run_robustness",
    "step_overshoot",
]

CONTROLLER = "mimo-apc-adaptive"
DURATION = 480.0
"""s; the schedule's length."""
EVENTS: tuple[tuple[float, str, tuple[float, float]], ...] = (
    (10.0, "setpoint", (0.5, 0.0)),
    (130.0, "setpoint", (0.5, 0.5)),
    (250.0, "gamma", (0.6, 0.6)),
    (370.0, "setpoint", (0.0, 0.0)),
)
"""``(t_s, kind, value)``: ``"setpoint"``: from ``t`` on ``y_sp = y0 + value`` (V);
``"gamma"``: the valves move to ``value = (g1, g2)`` (``g2`` stays 0.6)."""
VALVE_TIME = next(t for t, kind, _ in EVENTS if kind == "gamma")
TOLERANCE = 0.1
"""V; 1 % of the 10 V range."""
TAIL = 0.2
OSCILLATION_DU = 1.0
"""V; largest peak-to-peak of a pump voltage over a tail before it counts as oscillating."""
MISMATCH = (0.7, 1.3)
NOISE_MAX = 0.01
"""V; the largest sensor-noise std drawn (the sensor specification)."""
THRESHOLD_SIGMAS = 4.0
"""Reset threshold in standard deviations of the noise-caused prediction error."""
SENSOR_FAULT = (40.0, 70.0, 0.3)
"""``(start_s, end_s, offset_V)`` of the sensor-fault variant: from ``start`` to ``end``
the y1 level transmitter reads ``offset`` too high (a transmitter bump or re-ranging), then
reads right again. Both edges are outliers for the estimator."""
PRIOR_PRBS_S = 800.0
MAX_REJECTIONS_PER_DRAW = 10
"""Guard: give up when infeasible draws outnumber the wanted ones this many times."""

_NOMINAL = QUADTANK_PARAMETER_SETS["paper"]
_H_NOM = equilibrium(_NOMINAL, _NOMINAL.v_nominal)


# ------------------------------------------------------------------- prior
def cold_start_prior() -> ArxModel:
    """The data-sheet prior: decoupled first-order lags, increments form ``n = m = 2``.

    Returns
    -------
    ArxModel
        ``A_1 = diag(a_i)``, ``B_1 = diag(K_i (1 - a_i))``, ``A_2 = B_2 = 0`` with
        ``a_i = exp(-T / T_i)`` and ``K_i, T_i`` of
        :func:`~apc_gateway.baselines.tuning.diagonal_lag` for the nominal ``"paper"`` set
        (exact ZOH of ``K_i / (1 + T_i s)``; a lag model holds the same in increments).
    """
    K, Tc = diagonal_lag("paper")
    a = np.exp(-SAMPLE_TIME / Tc)
    A = np.zeros((2, 2, 2))
    B = np.zeros((2, 2, 2))
    A[0] = np.diag(a)
    B[0] = np.diag(K * (1.0 - a))
    return ArxModel(A, B)


_PRIOR: ArxModel | None = None


def nominal_prior() -> ArxModel:
    """The *identified* prior of the previous sweep (800 s PRBS on the nominal plant).

    Not used by the sweep (it is a good model, not a cold start); kept for comparisons.
    """
    global _PRIOR
    if _PRIOR is None:
        _PRIOR = fit_prior(_NOMINAL, PRIOR_PRBS_S)
    return _PRIOR


def prediction_error_std(model: ArxModel, noise_std: float) -> np.ndarray:
    """Std of the one-step prediction error that white sensor noise alone causes.

    For an increments model with diagonal ``A_1, A_2`` the error of output ``i`` is
    ``(1 - q^-1)(1 - A_1 q^-1 - A_2 q^-2) v_i``; its std is ``noise_std`` times the norm of
    that polynomial's coefficients (off-diagonal terms of ``A`` are included as further
    white contributions).

    Parameters
    ----------
    model : ArxModel
        Increments model, ``n <= 2``.
    noise_std : float
        Sensor-noise std (V), the same on every output.

    Returns
    -------
    ndarray, shape (r,)
    """
    r = model.r
    A = np.zeros((3, r, r))
    A[1 : model.n + 1] = -model.A[:2]
    A[0] = np.eye(r)
    # (1 - q^-1) * (I + A'_1 q^-1 + A'_2 q^-2): coefficients c_0..c_3
    c = np.zeros((4, r, r))
    c[:3] += A
    c[1:] -= A
    return noise_std * np.sqrt(np.sum(c**2, axis=(0, 2)))


def reset_threshold(
    model: ArxModel | None = None, sigmas: float = THRESHOLD_SIGMAS
) -> tuple[float, ...]:
    """The sweep's rule: ``sigmas`` x :func:`prediction_error_std` at :data:`NOISE_MAX`.

    Parameters
    ----------
    model : ArxModel, optional
        The prior (:func:`cold_start_prior` by default).
    sigmas : float
        Multiple of the noise-caused error std (:data:`THRESHOLD_SIGMAS` by default).

    Returns
    -------
    tuple of float
        Per output, V, rounded to 0.1 mV; ``(0.096, 0.0956)`` for the defaults.
    """
    model = cold_start_prior() if model is None else model
    s = prediction_error_std(model, NOISE_MAX)
    return tuple(round(float(sigmas * x), 4) for x in s)


SUPERVISION: AdaptationSettings = replace(ADAPTATION, reset_threshold=reset_threshold())
"""Adaptation of the sweep with supervision on (off: ``reset_threshold=None``)."""


# ------------------------------------------------------------------- draws
@dataclass(frozen=True)
class Case:
    """One draw: the factors on ``k1, k2`` and ``a1..a4``, the noise std and its seed."""

    index: int
    k_factor: tuple[float, float]
    a_factor: tuple[float, float, float, float]
    noise_std: float
    noise_seed: int

    def params(self) -> QuadTankParams:
        """The drawn plant at the start flow ratios (the nominal name kept)."""
        p = _NOMINAL
        return replace(
            p,
            k=tuple(k * f for k, f in zip(p.k, self.k_factor, strict=True)),  # type: ignore[arg-type]
            a=tuple(a * f for a, f in zip(p.a, self.a_factor, strict=True)),  # type: ignore[arg-type]
        )


@dataclass
class DrawResult:
    """Outcome of one case for one controller setting.

    ``y`` are the noise-free outputs, ``errors`` the estimator's one-step prediction
    errors, all ``(N, 2)``; ``resets`` counts covariance resets.
    """

    case: Case
    supervision: bool
    success: bool
    reason: str
    worst_error: float
    resets: int
    y: np.ndarray
    ysp: np.ndarray
    u: np.ndarray
    errors: np.ndarray


def _operating_point(p: QuadTankParams, h_low: np.ndarray) -> np.ndarray:
    """Pump voltages at which ``p`` rests with lower levels ``h_low`` (cm)."""
    g1, g2 = p.gamma
    k1, k2 = p.k
    q = np.asarray(p.a[:2]) * np.sqrt(2.0 * p.g * h_low)  # outflows of tanks 1, 2
    # q1 = g1 k1 v1 + (1 - g2) k2 v2 ; q2 = (1 - g1) k1 v1 + g2 k2 v2
    M = np.array([[g1 * k1, (1.0 - g2) * k2], [(1.0 - g1) * k1, g2 * k2]])
    return np.linalg.solve(M, q)


def _steady_states(p: QuadTankParams) -> list[tuple[QuadTankParams, np.ndarray]]:
    """``(plant, lower levels in cm)`` at the start and in every window after an event."""
    out = [(p, _H_NOM[:2])]
    cur, dy = p, np.zeros(2)
    for _, kind, value in EVENTS:
        if kind == "gamma":
            cur = cur.with_gamma(*value)
        else:
            dy = np.asarray(value, dtype=float)
        out.append((cur, _H_NOM[:2] + dy / p.kc))
    return out


def feasible(case: Case) -> bool:
    """Whether every setpoint of the schedule is a reachable steady state of the draw.

    Reachable: the pump voltages holding it lie in ``[U_MIN, U_MAX]`` and no tank is at
    or above its rim there.
    """
    for q, h_low in _steady_states(case.params()):
        v = _operating_point(q, h_low)
        if not (np.all(v >= U_MIN) and np.all(v <= U_MAX)):
            return False
        if np.any(equilibrium(q, v) >= q.h_max):
            return False
    return True


def _draw(rng: np.random.Generator, index: int) -> Case:
    f = rng.uniform(*MISMATCH, size=6)
    return Case(
        index=index,
        k_factor=(float(f[0]), float(f[1])),
        a_factor=(float(f[2]), float(f[3]), float(f[4]), float(f[5])),
        noise_std=float(rng.uniform(0.0, NOISE_MAX)),
        noise_seed=int(rng.integers(0, 2**31 - 1)),
    )


def draw_cases_counted(draws: int, seed: int = 0) -> tuple[list[Case], int]:
    """``draws`` seeded feasible cases and how many infeasible draws were rejected.

    Parameters
    ----------
    draws : int
        Number of feasible cases wanted.
    seed : int
        Seed of ``numpy.random.default_rng``; the list is prefix-stable in ``draws``.

    Returns
    -------
    cases : list of Case
        Indexed ``0 .. draws - 1`` in acceptance order.
    rejected : int
        Draws rejected by :func:`feasible` on the way.
    """
    rng = np.random.default_rng(seed)
    out: list[Case] = []
    rejected = 0
    while len(out) < draws:
        c = _draw(rng, len(out))
        if feasible(c):
            out.append(c)
        else:
            rejected += 1
            if rejected > 100 + MAX_REJECTIONS_PER_DRAW * draws:  # pragma: no cover
                raise RuntimeError("the mismatch box is almost never feasible")
    return out, rejected


def draw_cases(draws: int, seed: int = 0) -> list[Case]:
    """The seeded feasible cases of :func:`draw_cases_counted` (without the count)."""
    return draw_cases_counted(draws, seed)[0]


# ------------------------------------------------------------------- judge
def _event_samples() -> list[int]:
    return [round(t / SAMPLE_TIME) for t, _, _ in EVENTS]


def _windows(N: int) -> list[tuple[int, int]]:
    ks = [0, *_event_samples(), N]
    return [(a, b) for a, b in itertools.pairwise(ks) if b > a]


def judge(
    y: np.ndarray, ysp: np.ndarray, u: np.ndarray, levels: np.ndarray, h_max: float
) -> tuple[bool, str, float]:
    """``(success, reason, worst tail error)`` of one run (criteria: module documentation).

    Parameters
    ----------
    y, ysp, u : ndarray, shape (N, 2)
        Noise-free outputs, setpoints and pump voltages over :data:`DURATION`.
    levels : ndarray, shape (N, 4)
        The four levels (cm).
    h_max : float
        Tank height (cm).

    Returns
    -------
    tuple
        ``(success, reason, worst)``; ``reason`` is ``"ok"`` or the first failed check,
        ``worst`` the largest ``|y - y_sp|`` over the tails (V).
    """
    if not (np.isfinite(y).all() and np.isfinite(u).all()):
        return False, "non-finite", float("inf")
    worst = 0.0
    reason = ""
    for a, b in _windows(y.shape[0])[1:]:  # the first window is the rest before any step
        c = b - max(2, int(TAIL * (b - a)))
        err = float(np.max(np.abs(y[c:b] - ysp[c:b])))
        worst = max(worst, err)
        if not reason:
            if err >= TOLERANCE:
                reason = f"error {err:.3f} V at t {c}-{b} s"
            elif np.any(levels[c:b] >= h_max) or np.any(levels[c:b, :2] <= 0.0):
                reason = f"level at a limit at t {c}-{b} s"
            elif float(np.max(np.ptp(u[c:b], axis=0))) >= OSCILLATION_DU:
                reason = f"input oscillation at t {c}-{b} s"
    return not reason, reason or "ok", worst


def step_overshoot(y: np.ndarray, ysp: np.ndarray, cuts: Sequence[int] = ()) -> float:
    """Largest overshoot over the setpoint steps of both outputs, % of each step.

    ``y`` (noise-free) and ``ysp`` are ``(N, 2)``; each step is judged over its window, up
    to the next event or the next sample of ``cuts`` (the sensor fault's onset, so that the
    fault and its clearing are not scored as a setpoint response).
    """
    events = _event_samples()
    worst = 0.0
    for k in events:
        end = min([e for e in [*events, *cuts] if e > k] + [y.shape[0]])
        for i in range(y.shape[1]):
            a, b = float(ysp[k - 1, i]), float(ysp[k, i])
            if abs(b - a) > 1e-9 and np.isfinite(y[k:end, i]).all():
                worst = max(worst, float(overshoot(y[k:end, i], a, b)))
    return worst


def fault_clear_overshoot(y: np.ndarray, ysp: np.ndarray) -> float:
    """How far true y1 rises above its setpoint once the sensor fault clears, % of the offset.

    While the fault is active the controller holds the faulty reading on the setpoint, so
    the true y1 sits ``offset`` below it; this is the overshoot of its way back, over the
    window from the fault's end to the next event.
    """
    f1 = round(SENSOR_FAULT[1] / SAMPLE_TIME)
    end = min([e for e in _event_samples() if e > f1] + [y.shape[0]])
    seg = y[f1:end, 0] - ysp[f1:end, 0]
    if seg.size == 0 or not np.isfinite(seg).all():
        return float("nan")
    return max(0.0, 100.0 * float(seg.max()) / SENSOR_FAULT[2])


# --------------------------------------------------------------------- run
def run_case(
    case: Case,
    *,
    supervision: bool = True,
    prior: ArxModel | None = None,
    horizon: int | None = None,
    adaptation: AdaptationSettings | None = None,
    sensor_fault: bool = False,
    apc_options: dict[str, Any] | None = None,
) -> DrawResult:
    """Run one draw with one controller setting.

    Parameters
    ----------
    case : Case
    supervision : bool
        Covariance reset on (``adaptation`` as given) or off (its threshold removed).
    prior : ArxModel, optional
        Increments model; :func:`cold_start_prior` by default.
    horizon : int, optional
        ``select_horizon(prior)`` by default.
    adaptation : AdaptationSettings, optional
        :data:`SUPERVISION` by default.
    sensor_fault : bool
        Add the y1 transmitter fault of :data:`SENSOR_FAULT` (the controller sees it; the
        judged outputs are the true levels).
    apc_options : dict, optional
        Extra keyword arguments of :class:`~apc_gateway.control.MimoApc` (e.g.
        ``{"noise_filter_s": 0.0}``: the paper's predictor).

    Returns
    -------
    DrawResult
    """
    prior = cold_start_prior() if prior is None else prior
    if horizon is None:
        horizon = select_horizon(prior)[0]
    base = SUPERVISION if adaptation is None else adaptation
    settings = base if supervision else replace(base, reset_threshold=None)
    p = case.params()
    v0 = _operating_point(p, _H_NOM[:2])
    h0 = equilibrium(p, np.maximum(v0, 0.0))
    plant = QuadTankModel(
        p, h0=np.clip(h0, 0.0, p.h_max), noise_std=case.noise_std, seed=case.noise_seed
    )
    y0 = p.kc * h0[:2]
    N = int(DURATION / SAMPLE_TIME)
    sp = np.tile(y0, (N, 1))
    valve: dict[int, tuple[float, float]] = {}
    for k_ev, (_, kind, value) in zip(_event_samples(), EVENTS, strict=True):
        if kind == "gamma":
            valve[k_ev] = value
        else:
            sp[k_ev:] = y0 + np.asarray(value, dtype=float)
    ctrl = MimoApc(
        prior,
        horizon=horizon,
        sample_time=SAMPLE_TIME,
        driver=DriverBlock.first_order(TAU, SAMPLE_TIME, horizon, outputs=2),
        limits=ActuatorLimits(U_MIN, U_MAX, RATE_MAX, size=2),
        adaptation=settings,
        offset="delta",
        y0=y0,
        u0=np.clip(v0, U_MIN, U_MAX),
        **(apc_options or {}),
    )
    us, hs = np.empty((N, 2)), np.empty((N, 4))
    es = np.full((N, 2), np.nan)
    y = plant.outputs()
    resets = 0
    f0, f1, f_off = SENSOR_FAULT
    fault = np.array([f_off, 0.0])
    with np.errstate(all="ignore"):
        for k in range(N):
            if k in valve:
                plant.set_flow_ratios(*valve[k])
            hs[k] = plant.levels
            seen = y + fault if sensor_fault and f0 <= k * SAMPLE_TIME < f1 else y
            u = np.asarray(ctrl.step(seen, sp[k]), dtype=float)
            us[k] = u
            es[k] = ctrl.estimator.last_error
            resets += _count_resets(ctrl.drain_events())
            if not np.isfinite(u).all():
                us[k:], hs[k:] = np.nan, np.nan
                break
            y = plant.step(u, SAMPLE_TIME)
    y_true = p.kc * hs[:, :2]
    ok, reason, worst = judge(y_true, sp, us, hs, p.h_max)
    return DrawResult(case, supervision, ok, reason, worst, resets, y_true, sp, us, es)


def _count_resets(events: Sequence[Any]) -> int:
    return sum(1 for e in events if e.kind == "covariance_reset")


def _median(x: Sequence[float]) -> float:
    return float(np.median(x)) if len(x) else float("nan")


def run_robustness(
    draws: int = 100,
    seed: int = 0,
    *,
    samples: Sequence[bool] = (True, False),
    details: list[DrawResult] | None = None,
    threshold_sigmas: float | None = None,
    sensor_fault: bool = False,
    apc_options: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """The sweep: one row per supervision setting in ``samples`` (on, off by default).

    Parameters
    ----------
    draws : int
        Feasible draws per setting (the same draws for every setting).
    seed : int
        Seed of :func:`draw_cases_counted`.
    samples : sequence of bool
        Supervision settings to run.
    details : list, optional
        Receives every :class:`DrawResult`.
    threshold_sigmas : float, optional
        Override of :data:`THRESHOLD_SIGMAS` for a sensitivity study (the documented
        sweep uses the default).
    sensor_fault : bool
        The variant with the y1 transmitter fault of :data:`SENSOR_FAULT` in every draw.
    apc_options : dict, optional
        Extra :class:`~apc_gateway.control.MimoApc` arguments for every draw; the row's
        ``"noise_filter_s"`` says which predictor ran (``None``: the default).

    Returns
    -------
    list of dict
        ``{"controller": "mimo-apc-adaptive", "supervision", "draws", "success_share"}``
        plus ``"horizon"``, ``"failures"`` (draw indices), ``"failure_reasons"``
        (``"index: reason"``), ``"covariance_resets"`` (total), ``"draws_with_reset"``,
        ``"reset_threshold"`` (V per output, ``None`` when off), ``"worst_error_median"``
        and ``"worst_error_max"`` (worst tail error, V), ``"valve_peak_error_median"``
        (largest ``|y - y_sp|`` in the window after the valve change, V),
        ``"iae_median"`` (``T sum |y - y_sp|`` over the run, both outputs, V s),
        ``"overshoot_median"``, ``"overshoot_max"`` (:func:`step_overshoot`, %) and
        ``"overshoot_over_5pct_share"``, ``"fault_clear_overshoot_median"`` and
        ``"fault_clear_overshoot_max"`` (:func:`fault_clear_overshoot`, % of the fault's
        offset; ``None`` without the fault),
        ``"rejected_draws"`` (infeasible draws redrawn), ``"sensor_fault"`` (the variant)
        and ``"runtime_s"``.
    """
    cases, rejected = draw_cases_counted(draws, seed)
    prior = cold_start_prior()
    horizon = select_horizon(prior)[0]
    settings = SUPERVISION
    if threshold_sigmas is not None:
        # the asked-for threshold, not raised to reset_sigma noise deviations
        settings = replace(
            ADAPTATION,
            reset_threshold=reset_threshold(prior, threshold_sigmas),
            reset_sigma=0.0,
        )
    k_valve = round(VALVE_TIME / SAMPLE_TIME)
    k_next = min((k for k in _event_samples() if k > k_valve), default=None)
    out = []
    for sup in samples:
        t0 = time.perf_counter()
        res = [
            run_case(
                c,
                supervision=bool(sup),
                prior=prior,
                horizon=horizon,
                adaptation=settings,
                sensor_fault=sensor_fault,
                apc_options=apc_options,
            )
            for c in cases
        ]
        runtime = time.perf_counter() - t0
        if details is not None:
            details.extend(res)
        n_ok = sum(r.success for r in res)
        err = [np.abs(r.y - r.ysp) for r in res]
        cuts = [round(SENSOR_FAULT[0] / SAMPLE_TIME)] if sensor_fault else []
        ovs = [step_overshoot(r.y, r.ysp, cuts) for r in res]
        clear = [fault_clear_overshoot(r.y, r.ysp) for r in res] if sensor_fault else []
        out.append(
            {
                "controller": CONTROLLER,
                "supervision": bool(sup),
                "draws": draws,
                "success_share": n_ok / draws if draws else float("nan"),
                "horizon": horizon,
                "failures": [r.case.index for r in res if not r.success],
                "failure_reasons": [f"{r.case.index}: {r.reason}" for r in res if not r.success],
                "covariance_resets": sum(max(r.resets, 0) for r in res),
                "draws_with_reset": sum(r.resets > 0 for r in res),
                "reset_threshold": list(settings.reset_threshold) if sup else None,  # type: ignore[arg-type]
                "worst_error_median": _median([r.worst_error for r in res]),
                "worst_error_max": float(max((r.worst_error for r in res), default=float("nan"))),
                "valve_peak_error_median": _median(
                    [float(np.nanmax(e[k_valve:k_next])) for e in err]
                ),
                "iae_median": _median([float(SAMPLE_TIME * np.nansum(e)) for e in err]),
                "overshoot_median": _median(ovs),
                "overshoot_max": float(max(ovs, default=float("nan"))),
                "overshoot_over_5pct_share": (
                    sum(o > 5.0 for o in ovs) / len(ovs) if ovs else float("nan")
                ),
                "fault_clear_overshoot_median": _median(clear) if clear else None,
                "fault_clear_overshoot_max": float(max(clear)) if clear else None,
                "rejected_draws": rejected,
                "sensor_fault": sensor_fault,
                "noise_filter_s": (apc_options or {}).get("noise_filter_s"),
                "runtime_s": runtime,
            }
        )
    return out


# ------------------------------------------------------------- description
def _description() -> str:
    K, Tc = diagonal_lag("paper")
    Al, Bl, Cl = linearize(_NOMINAL, _H_NOM)
    G = -Cl @ np.linalg.solve(Al, Bl)
    thr = SUPERVISION.reset_threshold
    thr_s = ", ".join(f"{x:.4f}" for x in thr)  # type: ignore[union-attr]
    sig = prediction_error_std(cold_start_prior(), NOISE_MAX)
    lo, hi = MISMATCH
    ev = {kind: t for t, kind, _ in EVENTS}
    g_new = next(v for _, kind, v in EVENTS if kind == "gamma")
    y0 = _NOMINAL.kc * _H_NOM[:2]
    steps = [(t, v) for t, kind, v in EVENTS if kind == "setpoint"]
    return "\n\n".join(
        [
            "Seeded draws (`apc_gateway.offline.robustness.run_robustness`, 100 by default, "
            "seed 0) on the paper's quadruple tank (Table 3, T = 1 s). Plant-model mismatch: "
            f"pump gains k1, k2 and outlet areas a1..a4 each scaled by an independent factor "
            f"uniform in [{lo}, {hi}], which moves the static gains, the time constants "
            "(T_i = A_i/a_i sqrt(2 h_i/g)) and the interactions. Sensor noise: Gaussian, std "
            f"uniform in [0, {NOISE_MAX}] V on both levels. A draw whose schedule is not "
            "physically reachable (some setpoint would need a pump voltage outside "
            f"[{U_MIN:g}, {U_MAX:g}] V or a tank at its rim; after the valve change the "
            "reachable ratio of the lower tanks' outflows narrows) is rejected and redrawn, "
            "since no controller could track it; the count is reported (`rejected_draws`).",
            "Poor prior (cold start), the same for every draw: the model a commissioning "
            "engineer has before any test on the rig, from the nominal data sheet only. Each "
            "pump drives only its own lower tank through a first-order lag with Johansson's "
            f"linearised gain and time constant (K = ({K[0]:.2f}, {K[1]:.2f}), "
            f"T = ({Tc[0]:.1f}, {Tc[1]:.1f}) s), ZOH-discretised and written in the "
            "controller's increments form (n = m = 2, second lags zero): no interaction (the "
            f"nominal linearisation's static gain has off-diagonal terms {G[0, 1]:.2f} and "
            f"{G[1, 0]:.2f} V/V), no "
            "upper-tank dynamics, and none of the drawn mismatch. The horizon is chosen from "
            f"this prior as in the tank comparison (Np = {select_horizon(cold_start_prior())[0]}).",
            f"Schedule ({DURATION:g} s): each drawn plant starts at rest where its lower levels "
            "equal "
            f"the nominal ones (y0 = ({y0[0]:.2f}, {y0[1]:.2f}) V); "
            + ", ".join(f"setpoint y0 + ({v[0]:g}, {v[1]:g}) V at {t:g} s" for t, v in steps[:2])
            + f", the paper's online valve change g1 {_NOMINAL.gamma[0]:g} -> {g_new[0]:g} "
            f"at {ev['gamma']:g} s "
            f"(setpoints held), back to y0 at {steps[-1][0]:g} s.",
            "Controller: MIMO-APC exactly as in the tank comparison (delta form, driver "
            "tau = 3 s, limits [0, 10] V, rate 1 V/s, MRLS with forgetting 1, p0 = 1, dead "
            f"zone {SUPERVISION.dead_zone} V, hold-off {SUPERVISION.reset_holdoff} samples). "
            f"Supervision on: covariance reset when a one-step prediction error exceeds "
            f"({thr_s}) V, i.e. {THRESHOLD_SIGMAS:g} standard deviations of the error that the "
            f"largest specified sensor noise causes through the prior's predictor "
            f"((1 - q^-1)(1 - a_i q^-1) v, std {sig[0]:.4f} V), so that noise alone rarely "
            "triggers it; the tank comparison's 0.15 V is above every one-step error this "
            "slow tank produces at T = 1 s and never fired. Supervision off: the same "
            "settings without a reset threshold; nothing else differs.",
            "Sensor-fault variant (`sensor_fault=True`, the same draws): from "
            f"{SENSOR_FAULT[0]:g} s to {SENSOR_FAULT[1]:g} s the y1 level transmitter reads "
            f"{SENSOR_FAULT[2]:g} V too high (a transmitter bump), then right again; the "
            "controller sees the faulty reading, the judged outputs are the true levels (so "
            "during the fault the true y1 is held off its setpoint, as any controller "
            "would). Both edges are outliers for the estimator: with supervision the "
            "triggering sample and the next n + 1 = 3 (in the increments form a jump "
            "enters two increments, and the regressor holds n of them) are not "
            "fitted; without, the estimator fits them. Step overshoot is the largest over the "
            "setpoint steps of both outputs on the true levels, % of each step, each judged "
            "up to the next event (the y1 step at 10 s up to the fault's onset); the "
            "fault-clearing overshoot is how far the true y1 rises above its setpoint on its "
            "way back after the fault, % of the fault's offset.",
            "Success of a draw, on the noise-free outputs: finite throughout; over the last "
            f"20 % of every window between events |y - y_sp| < {TOLERANCE} V (1 % of range) "
            "on both outputs; no tank at its rim and no lower tank empty in those tails; "
            f"each pump's peak-to-peak over those tails below {OSCILLATION_DU:g} V (no "
            "sustained oscillation). Target: at least 95 % of draws with supervision on.",
        ]
    )


DESCRIPTION_MD: str = _description()
"""Markdown paragraphs (no heading) describing the sweep, for ``docs/results.md``."""

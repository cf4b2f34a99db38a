"""Quadruple-tank comparison: MIMO-APC against decentralised PI, SISO-APC and an oracle MPC.

Scenarios are data: a parameter set, the flow ratios at the start, a duration and a list of
timed events (setpoint changes and valve moves), run on the in-process nonlinear
:class:`~plant_emulators.models.quadtank.QuadTankModel` at ``T = 1 s`` (the shipped
``configs/quadtank-modbus.toml`` period; the shortest tank time constant of the sets used
is about 6 s, so ``T = 1 s`` is well inside the usual ``T <= tau_min / 5`` rule). The plant
starts at the equilibrium of the set's nominal pump voltages, noise-free.

Controllers (all see the same plant, limits ``[0, 10] V`` and rate 1 V/s):

``mimo-apc-adaptive``
    :class:`~apc_gateway.control.MimoApc`, ``n = m = 2``, ``offset="delta"``, first-order
    driver ``tau = 3 s``, adaptation on with the shipped settings (forgetting 1, ``p0 = 1``,
    reset threshold 0.15 V, dead zone 0.004 V, the noise gates at their defaults), every
    other setting at its default (noise filter 1.5 T of order 4, saturation-aware law, equal
    priorities, no constraint-aware driver). The prior is fitted by
    ``fit_arx(..., incremental=True)`` to a PRBS test (+-0.4 V on both pumps, independent
    sequences, minimum hold 5 s) on the plant at the start conditions. Horizon ``Np = 4``
    unless the nominal closed loop of the prior at ``Np = 4`` is unstable; then the
    smallest stable horizon of :func:`~apc_gateway.control.horizon.choose_stable_horizon`
    (margin 0.02) is used and reported.
``mimo-apc-paper-law``
    The same, with the paper's predictor (``noise_filter_s=0``: no observer polynomial).
``siso-apc``
    :func:`~apc_gateway.baselines.decentralized_siso_apc` on the diagonal of the same prior,
    same horizon, driver, limits and adaptation.
``pi``
    Johansson's (2000) P- decentralised PI, rescaled by the ratio of static gains and time
    constants of the diagonal paths at the scenario's start conditions (the rule of
    :func:`~apc_gateway.baselines.johansson_pi`, evaluated for the scenario's flow ratios;
    it equals ``johansson_pi`` for the named sets). Back-calculation anti-windup fed with
    the rate-limited, clipped output (the actuator's 1 V/s is inside the PI).
``mpc-oracle``
    :class:`~apc_gateway.baselines.CondensedMpc` on the linearised four-state model at the
    start operating point, ZOH-discretised with scipy at ``T``; the oracle measures the four
    levels. ``Q = 1 / V^2`` on each output, ``R = 0.1 / V^2`` on input moves, horizon
    ``N = ceil(6 T1 / T)`` (with 1.5 or 3 T1 the non-minimum-phase loop kept a steady
    offset of 0.07-0.12 V on the paper tank: the plan keeps postponing the wrong-way move),
    box ``[0, 10] V`` and move bound 1 V per sample. Offset-free
    by a state-disturbance estimate ``d = x(k) - Phi x(k-1) - Gamma u(k-1)``, held constant
    over the horizon (it shifts the reference trajectory). The model is *not* updated at the
    valve change (it is the model of the start conditions).

Indices per output over the whole run (``ise``, ``iae``, ``itae``; rectangle sums, ``T``
scaled); ``overshoot_pct`` the largest overshoot over the steps of that output (percent of
the step); ``steady_state_error`` the largest mean ``|y - y_sp|`` over the last 10 % of
every window between events (so coupling steps and the valve change count);
``settling_time_s`` the largest 2 %-of-step settling time over that output's steps.
Recovery after a valve event: time until both outputs are back within 2 % of their
setpoints for good, compared with ``3 T1`` (``T1`` of eq. 56 at the new equilibrium).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.signal

from apc_gateway.baselines import CondensedMpc, DecentralizedPid, PidGains, decentralized_siso_apc
from apc_gateway.baselines.tuning import JOHANSSON_P_MINUS
from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
    fit_arx,
    iae,
    ise,
    itae,
    overshoot,
    settling_time,
)
from apc_gateway.control.horizon import choose_stable_horizon, closed_loop_spectral_radius
from plant_emulators.models.quadtank import (
    QUADTANK_PARAMETER_SETS,
    QuadTankModel,
    QuadTankParams,
    equilibrium,
    linearize,
    time_constants,
)

from .closed_loop import ClosedLoopResult

__all__ = [
    "CONTROLLERS",
    "Event",
    "Scenario",
    "ScenarioResult",
    "fit_prior",
    "full_scenarios",
    "run_comparison",
    "run_scenario",
    "short_scenarios",
]

CONTROLLERS = ("mimo-apc-adaptive", "mimo-apc-paper-law", "pi", "siso-apc", "mpc-oracle")
APC_CONTROLLERS = ("mimo-apc-adaptive", "mimo-apc-paper-law")
"""The MIMO-APC rows: the defaults, and the same controller with the paper's predictor
(``noise_filter_s = 0``: no observer polynomial), to show what the noise filter costs and
buys on each scenario."""
SAMPLE_TIME = 1.0
TAU = 3.0
DEFAULT_HORIZON = 4
U_MIN, U_MAX, RATE_MAX = 0.0, 10.0, 1.0
ADAPTATION = AdaptationSettings(
    forgetting=1.0, p0=1.0, reset_threshold=0.15, reset_holdoff=20, dead_zone=0.004
)


@dataclass(frozen=True)
class Event:
    """A timed change of the scenario.

    ``kind="setpoint"``: ``value = (ysp1, ysp2)`` in V; ``kind="gamma"``: ``value = (g1,
    g2)``. ``None`` keeps a value; ``t`` is in seconds from the start.
    """

    t: float
    kind: str
    value: tuple[float | None, float | None]


@dataclass(frozen=True)
class Scenario:
    """A parameter set, start flow ratios, duration (s), events and level-sensor noise (V).

    With noise the controllers see the noisy measurements and the indices are computed on
    the true levels ``kc (h1, h2)`` (the control, not the sensor, is judged).
    """

    name: str
    params: str
    gamma: tuple[float, float]
    duration: float
    events: tuple[Event, ...]
    minimum_phase: bool
    prbs_duration: float = 1500.0
    noise_std: float = 0.0
    seed: int = 1

    def plant_params(self) -> QuadTankParams:
        """The parameter set with the scenario's start flow ratios."""
        return QUADTANK_PARAMETER_SETS[self.params].with_gamma(*self.gamma)


@dataclass
class ScenarioResult:
    """Trajectories and scores of one controller on one scenario."""

    scenario: str
    controller: str
    t: np.ndarray
    y: np.ndarray
    ysp: np.ndarray
    u: np.ndarray
    rows: list[dict[str, Any]]
    recovery: list[dict[str, Any]] = field(default_factory=list)
    runtime_s: float = 0.0
    prediction_error: np.ndarray | None = None
    reset_times: tuple[float, ...] = ()

    def to_closed_loop(self) -> ClosedLoopResult:
        """The trajectories as a :class:`ClosedLoopResult` (for the plots)."""
        N = self.t.shape[0]
        return ClosedLoopResult(
            t=self.t,
            y=self.y,
            ysp=self.ysp,
            u=self.u,
            prediction_error=(
                np.zeros((N, 2)) if self.prediction_error is None else self.prediction_error
            ),
            resets=len(self.reset_times),
            sample_time=SAMPLE_TIME,
            output_names=("y1", "y2"),
            input_names=("v1", "v2"),
            reset_times=self.reset_times,
            u_min=np.full(2, U_MIN),
            u_max=np.full(2, U_MAX),
        )


# ---------------------------------------------------------------- scenarios
def _mp_scenario(name: str, params: str, scale: float, y0: np.ndarray) -> Scenario:
    """Steps on both levels, then g1 0.7 -> 0.6, then a step back; times in units of T1."""
    t = scale
    return Scenario(
        name=name,
        params=params,
        gamma=(0.7, 0.6),
        duration=round(16 * t),
        events=(
            Event(round(0.5 * t), "setpoint", (float(y0[0] + 0.5), None)),
            Event(round(3.5 * t), "setpoint", (None, float(y0[1] + 0.5))),
            Event(round(7.0 * t), "gamma", (0.6, None)),
            Event(round(11.0 * t), "setpoint", (float(y0[0]), float(y0[1]))),
        ),
        minimum_phase=True,
    )


def _nmp_scenario(name: str, params: str, scale: float, y0: np.ndarray) -> Scenario:
    """g1 = 0.5, g2 = 0.3 (g1 + g2 = 0.8 < 1), steps, then g1 0.5 -> 0.4 (0.7 < 1), a step."""
    t = scale
    return Scenario(
        name=name,
        params=params,
        gamma=(0.5, 0.3),
        duration=round(22 * t),
        events=(
            Event(round(0.5 * t), "setpoint", (float(y0[0] + 0.4), None)),
            Event(round(5.5 * t), "setpoint", (None, float(y0[1] + 0.4))),
            Event(round(10.5 * t), "gamma", (0.4, None)),
            Event(round(15.5 * t), "setpoint", (float(y0[0]), float(y0[1]))),
        ),
        minimum_phase=False,
        prbs_duration=3000.0,
    )


def _start(params: str, gamma: tuple[float, float]) -> tuple[np.ndarray, float]:
    p = QUADTANK_PARAMETER_SETS[params].with_gamma(*gamma)
    h = equilibrium(p, p.v_nominal)
    return p.kc * h[:2], float(time_constants(p, h)[0])


def full_scenarios() -> list[Scenario]:
    """The full runs: minimum phase (paper's set, P-) and non-minimum phase (P+, paper's).

    The paper's non-minimum-phase run also with 2 mV level-sensor noise.
    """
    out = []
    for name, params in (("min-phase-paper", "paper"), ("min-phase-johansson", "johansson-minus")):
        y0, T1 = _start(params, (0.7, 0.6))
        out.append(_mp_scenario(name, params, T1, y0))
    # The paper's own sequence: valve g1 0.7 -> 0.6 at 30 s (its set points are not given:
    # steps of +0.5 V on each level afterwards, then back).
    y0, T1 = _start("paper", (0.7, 0.6))
    out.append(
        Scenario(
            name="min-phase-paper-30s",
            params="paper",
            gamma=(0.7, 0.6),
            duration=400.0,
            events=(
                Event(30.0, "gamma", (0.6, None)),
                Event(100.0, "setpoint", (float(y0[0] + 0.5), None)),
                Event(200.0, "setpoint", (None, float(y0[1] + 0.5))),
                Event(300.0, "setpoint", (float(y0[0]), float(y0[1]))),
            ),
            minimum_phase=True,
        )
    )
    for name, params in (("nmp-johansson-plus", "johansson-plus"), ("nmp-paper", "paper")):
        y0, T1 = _start(params, (0.5, 0.3))
        out.append(_nmp_scenario(name, params, T1, y0))
    # The same non-minimum-phase run with the demo's 2 mV level-sensor noise: the long
    # stabilising horizon's law is very sensitive to noise (the noise filter's case).
    nmp = out[-1]
    out.append(replace(nmp, name="nmp-paper-2mV", noise_std=0.002, seed=1))
    return out


def short_scenarios() -> list[Scenario]:
    """Short versions for the tests: the paper's (fast) tank only, shorter PRBS.

    The non-minimum-phase run also with 2 mV noise (with the full prior).
    """
    y0, T1 = _start("paper", (0.7, 0.6))
    mp = _mp_scenario("min-phase-paper", "paper", T1, y0)
    y0n, T1n = _start("paper", (0.5, 0.3))
    nmp = _nmp_scenario("nmp-paper", "paper", T1n, y0n)
    nmp_short = Scenario(nmp.name, nmp.params, nmp.gamma, nmp.duration, nmp.events, False, 800.0)
    return [
        Scenario(mp.name, mp.params, mp.gamma, mp.duration, mp.events, True, 800.0),
        nmp_short,
        # the full prior: the noisy non-minimum-phase run depends on it (measured with the
        # 800 s PRBS prior: the default loses the levels too)
        replace(nmp, name="nmp-paper-2mV", noise_std=0.002, seed=1),
    ]


# ------------------------------------------------------------------- priors
def _prbs(n: int, hold: int, rng: np.random.Generator) -> np.ndarray:
    levels = rng.integers(0, 2, size=n // hold + 1) * 2.0 - 1.0
    return np.repeat(levels, hold)[:n]


def fit_prior(
    params: QuadTankParams, duration: float, *, amplitude: float = 0.4, seed: int = 1
) -> ArxModel:
    """PRBS test on the plant at its start conditions, increments model ``n = m = 2``."""
    plant = QuadTankModel(params)
    v0 = np.asarray(params.v_nominal)
    N = int(duration / SAMPLE_TIME)
    rng = np.random.default_rng(seed)
    u = v0 + amplitude * np.column_stack([_prbs(N, 5, rng), _prbs(N, 5, rng)])
    y = np.empty((N, 2))
    y[0] = plant.outputs()
    for k in range(N - 1):
        y[k + 1] = plant.step(u[k], SAMPLE_TIME)
    return fit_arx(y, u, 2, 2, incremental=True)


def select_horizon(prior: ArxModel) -> tuple[int, float, bool]:
    """``(Np, spectral radius at Np, automatic)``: 4 if its nominal loop is stable.

    Otherwise the smallest horizon with radius ``< 1 - margin`` *and* ``H`` at least half as well
    conditioned as the static gain (``sigma_min / sigma_max``): just past the horizon where
    ``det H`` changes sign the nominal loop is stable but the gain is huge (measured on the
    non-minimum-phase paper tank: the pure radius test gives Np = 29, rcond(H) = 0.01, and
    the loop saturates and oscillates; the conditioned choice is stable on the plant).
    ``margin = min(0.02, (1 - rho_ol) / 2)`` with ``rho_ol`` the prior's slowest open-loop
    pole: a long held-input horizon tends to the open-loop dynamics, so on a slow tank
    (Johansson P+, rho_ol = 0.987 at T = 1 s) no horizon reaches 0.98.
    """

    def drv(h: int) -> DriverBlock:
        return DriverBlock.first_order(TAU, SAMPLE_TIME, h, outputs=2)

    rho4 = closed_loop_spectral_radius(
        prior, DEFAULT_HORIZON, drv(DEFAULT_HORIZON), incremental=True
    )
    if rho4 < 1.0 - 0.02:
        return DEFAULT_HORIZON, rho4, False
    sig = np.linalg.svd(prior.dc_gain(), compute_uv=False)
    margin = min(0.02, 0.5 * (1.0 - float(np.max(np.abs(prior.poles())))))
    Np = choose_stable_horizon(
        prior, range(1, 401), drv, margin, incremental=True, min_rcond=0.5 * sig[-1] / sig[0]
    )
    return Np, closed_loop_spectral_radius(prior, Np, drv(Np), incremental=True), True


# -------------------------------------------------------------- controllers
def _pi_gains(params: QuadTankParams) -> tuple[PidGains, PidGains]:
    """Johansson's P- gains rescaled to ``params`` at its nominal equilibrium."""

    def lag(p: QuadTankParams) -> tuple[np.ndarray, np.ndarray]:
        h = equilibrium(p, p.v_nominal)
        T = time_constants(p, h)[:2]
        K = np.asarray(p.gamma) * np.asarray(p.k) * p.kc * T / np.asarray(p.A[:2])
        return K, T

    K_ref, T_ref = lag(QUADTANK_PARAMETER_SETS["johansson-minus"])
    K_new, T_new = lag(params)
    return tuple(  # type: ignore[return-value]
        PidGains(kp=float(g.kp * K_ref[i] / K_new[i]), ti=float(g.ti * T_new[i] / T_ref[i]))
        for i, g in enumerate(JOHANSSON_P_MINUS)
    )


class _OracleMpc:
    """CondensedMpc on the ZOH-discretised linearisation, full level measurement."""

    def __init__(self, params: QuadTankParams, horizon: int) -> None:
        self.h0 = equilibrium(params, params.v_nominal)
        self.v0 = np.asarray(params.v_nominal, dtype=float)
        self.y0 = params.kc * self.h0[:2]
        A, B, C = linearize(params, self.h0)
        Phi, Gamma, Cd, _, _ = scipy.signal.cont2discrete(
            (A, B, C, np.zeros((2, 2))), SAMPLE_TIME, method="zoh"
        )
        self.Phi, self.Gamma, self.C = Phi, Gamma, Cd
        self.N = horizon
        self.mpc = CondensedMpc(
            Phi,
            Gamma,
            Cd,
            horizon=horizon,
            Q=1.0,
            R=0.1,
            u_min=U_MIN - self.v0,
            u_max=U_MAX - self.v0,
            du_max=RATE_MAX * SAMPLE_TIME,
        )
        # Response of y(k+j), j = 1..N, to a unit constant state disturbance.
        acc = np.zeros((4, 4))
        P = np.eye(4)
        rows = []
        for _ in range(horizon):
            acc = acc + P
            P = Phi @ P
            rows.append(Cd @ acc)
        self.Dresp = np.stack(rows)  # (N, 2, 4)
        self.x_prev: np.ndarray | None = None
        self.du_prev = np.zeros(2)

    def step(self, levels: np.ndarray, ysp: np.ndarray) -> np.ndarray:
        x = levels - self.h0
        d = np.zeros(4)
        if self.x_prev is not None:
            d = x - self.Phi @ self.x_prev - self.Gamma @ self.du_prev
        yref = (ysp - self.y0)[None, :] - self.Dresp @ d
        du = self.mpc.step(x, yref, self.du_prev)
        self.x_prev, self.du_prev = x, du
        return self.v0 + du


# ---------------------------------------------------------------- the runs
def _schedule(sc: Scenario, y0: np.ndarray) -> tuple[np.ndarray, list[tuple[int, tuple]]]:
    N = int(sc.duration / SAMPLE_TIME)
    sp = np.tile(y0, (N, 1))
    valves = []
    for ev in sorted(sc.events, key=lambda e: e.t):
        k = round(ev.t / SAMPLE_TIME)
        if ev.kind == "setpoint":
            for i, v in enumerate(ev.value):
                if v is not None:
                    sp[k:, i] = v
        elif ev.kind == "gamma":
            valves.append((k, ev.value))
        else:
            raise ValueError(f"unknown event kind {ev.kind!r}")
    return sp, valves


def run_scenario(
    sc: Scenario,
    controller: str,
    prior: ArxModel | None = None,
    horizon: int | None = None,
    apc_options: dict[str, Any] | None = None,
) -> ScenarioResult:
    """Run one controller on one scenario (fits the prior and picks the horizon if needed).

    ``apc_options`` are extra keyword arguments of :class:`~apc_gateway.control.MimoApc`
    for ``"mimo-apc-adaptive"`` (e.g. the noise filter of the trade-off curve).
    """
    params = sc.plant_params()
    plant = QuadTankModel(params, noise_std=sc.noise_std, seed=sc.seed)
    v0 = np.asarray(params.v_nominal, dtype=float)
    y = plant.outputs()
    y0 = y.copy()
    sp, valves = _schedule(sc, y0)
    N = sp.shape[0]
    if controller in (*APC_CONTROLLERS, "siso-apc"):
        if prior is None:
            prior = fit_prior(params, sc.prbs_duration)
        if horizon is None:
            horizon = select_horizon(prior)[0]
    limits = ActuatorLimits(U_MIN, U_MAX, RATE_MAX, size=2)
    T1 = float(time_constants(params, equilibrium(params, v0))[0])
    if controller in APC_CONTROLLERS:
        assert prior is not None and horizon is not None
        opts = dict(apc_options or {})
        if controller == "mimo-apc-paper-law":
            opts["noise_filter_s"] = 0.0
        ctrl: Any = MimoApc(
            prior,
            horizon=horizon,
            sample_time=SAMPLE_TIME,
            driver=DriverBlock.first_order(TAU, SAMPLE_TIME, horizon, outputs=2),
            limits=limits,
            adaptation=ADAPTATION,
            offset="delta",
            y0=y0,
            u0=v0,
            **opts,
        )
    elif controller == "siso-apc":
        assert prior is not None and horizon is not None
        ctrl = decentralized_siso_apc(
            prior.A,
            prior.B,
            horizon=horizon,
            sample_time=SAMPLE_TIME,
            driver=DriverBlock.first_order(TAU, SAMPLE_TIME, horizon, outputs=2),
            limits=limits,
            adaptation=ADAPTATION,
            offset="delta",
            y0=y0,
            u0=v0,
        )
    elif controller == "pi":
        # the actuator's rate limit inside the PI, so its anti-windup sees it
        ctrl = DecentralizedPid(
            _pi_gains(params), SAMPLE_TIME, U_MIN, U_MAX, v0, y0=y0, rate_max=RATE_MAX
        )
    elif controller == "mpc-oracle":
        ctrl = _OracleMpc(params, max(10, math.ceil(6.0 * T1 / SAMPLE_TIME)))
    else:
        raise ValueError(f"unknown controller {controller!r}")
    ys = np.empty((N, 2))
    us = np.empty((N, 2))
    adaptive = controller in (*APC_CONTROLLERS, "siso-apc")
    es = np.zeros((N, 2))
    resets_seen = 0
    reset_times: list[float] = []
    valve_at = dict(valves)
    t0 = time.perf_counter()
    for k in range(N):
        if k in valve_at:
            plant.set_flow_ratios(*valve_at[k])
        ys[k] = params.kc * plant.levels[:2] if sc.noise_std > 0 else y
        # the oracle MPC measures the four levels, the others the two outputs
        u = ctrl.step(plant.levels if controller == "mpc-oracle" else y, sp[k])
        us[k] = u
        if adaptive:
            if controller == "siso-apc":
                es[k], resets = ctrl.prediction_error, ctrl.resets
            else:
                es[k], resets = ctrl.estimator.last_error, ctrl.estimator.resets
            if resets != resets_seen:
                resets_seen = resets
                reset_times.append(k * SAMPLE_TIME)
        y = plant.step(u, SAMPLE_TIME)
    runtime = time.perf_counter() - t0
    t = SAMPLE_TIME * np.arange(N)
    res = ScenarioResult(
        sc.name,
        controller,
        t,
        ys,
        sp,
        us,
        [],
        runtime_s=runtime,
        prediction_error=es if adaptive else None,
        reset_times=tuple(reset_times),
    )
    res.rows = _score(sc, res)
    res.recovery = _recovery(sc, res, valves)
    return res


def _windows(sc: Scenario, N: int) -> list[tuple[int, int]]:
    ks = sorted({0, *(round(e.t / SAMPLE_TIME) for e in sc.events)})
    return [(a, b) for a, b in zip(ks, [*ks[1:], N], strict=True) if b > a]


def _score(sc: Scenario, res: ScenarioResult) -> list[dict[str, Any]]:
    N = res.t.shape[0]
    rows = []
    wins = _windows(sc, N)
    for i in range(2):
        y, sp = res.y[:, i], res.ysp[:, i]
        ovs, sts = [], []
        for a, b in wins:
            if a > 0 and sp[a] != sp[a - 1]:
                ovs.append(overshoot(y[a:b], float(sp[a - 1]), float(sp[a])))
                band = 0.02 * abs(sp[a] - sp[a - 1])
                sts.append(settling_time(res.t[a:b], y[a:b], float(sp[a]), band))
        sse = max(
            float(abs(np.mean(y[b - max(1, (b - a) // 10) : b] - sp[b - 1]))) for a, b in wins
        )
        rows.append(
            {
                "scenario": sc.name,
                "controller": res.controller,
                "output": f"y{i + 1}",
                "ise": float(ise(y, sp, SAMPLE_TIME)),
                "iae": float(iae(y, sp, SAMPLE_TIME)),
                "itae": float(itae(y, sp, SAMPLE_TIME)),
                "overshoot_pct": max(ovs) if ovs else 0.0,
                "steady_state_error": sse,
                "settling_time_s": max(sts) if sts else 0.0,
            }
        )
    return rows


def _recovery(
    sc: Scenario, res: ScenarioResult, valves: Sequence[tuple[int, tuple]]
) -> list[dict[str, Any]]:
    out = []
    N = res.t.shape[0]
    base = sc.plant_params()
    for k, value in valves:
        p = base.with_gamma(*value)
        T1 = float(time_constants(p, equilibrium(p, p.v_nominal))[0])
        ends = [round(e.t / SAMPLE_TIME) for e in sc.events if e.t / SAMPLE_TIME > k]
        end = min([*ends, N])
        err = np.abs(res.y[k:end] - res.ysp[k:end])
        inside = np.all(err <= 0.02 * np.abs(res.ysp[k:end]), axis=1)
        if not inside[-1]:
            rec = math.inf
        else:
            outside = np.flatnonzero(~inside)
            rec = 0.0 if outside.size == 0 else float((outside[-1] + 1) * SAMPLE_TIME)
        out.append(
            {
                "scenario": sc.name,
                "controller": res.controller,
                "event_t_s": k * SAMPLE_TIME,
                "recovery_s": rec,
                "T1_s": T1,
                "within_3T1": rec <= 3.0 * T1,
                "max_deviation": float(err.max()),
                "recovery_0p05V_s": _back_within(err, 0.05),
            }
        )
    return out


def _back_within(err: np.ndarray, band: float) -> float:
    inside = np.all(err <= band, axis=1)
    if not inside[-1]:
        return math.inf
    outside = np.flatnonzero(~inside)
    return 0.0 if outside.size == 0 else float((outside[-1] + 1) * SAMPLE_TIME)


def oscillation_band(res: ScenarioResult, sc: Scenario, tail: float = 0.3) -> float:
    """Largest peak-to-peak of ``y - y_sp`` over the last ``tail`` of each window (V)."""
    worst = 0.0
    for a, b in _windows(sc, res.t.shape[0]):
        c = b - max(2, int(tail * (b - a)))
        e = res.y[c:b] - res.ysp[c:b]
        worst = max(worst, float(np.max(np.ptp(e, axis=0))))
    return worst


def run_comparison(
    scenarios: Sequence[Scenario] | None = None,
    controllers: Sequence[str] = CONTROLLERS,
    *,
    with_np4: bool = False,
) -> dict[str, Any]:
    """Run every controller on every scenario; rows, recovery, horizons and runtimes.

    ``with_np4`` also runs the MIMO-APC at the paper's ``Np = 4`` where the automatic
    horizon differs (rows labelled ``"mimo-apc-adaptive-np4"``).
    """
    scs = list(full_scenarios() if scenarios is None else scenarios)
    rows: list[dict[str, Any]] = []
    recovery: list[dict[str, Any]] = []
    horizons: list[dict[str, Any]] = []
    results: dict[tuple[str, str], ScenarioResult] = {}
    for sc in scs:
        t0 = time.perf_counter()
        prior = fit_prior(sc.plant_params(), sc.prbs_duration)
        Np, rho, auto = select_horizon(prior)

        def drv(h: int) -> DriverBlock:
            return DriverBlock.first_order(TAU, SAMPLE_TIME, h, outputs=2)

        rho4 = closed_loop_spectral_radius(prior, DEFAULT_HORIZON, drv(4), incremental=True)
        horizons.append(
            {
                "scenario": sc.name,
                "horizon": Np,
                "automatic": auto,
                "radius": rho,
                "radius_np4": rho4,
                "prior_fit_s": time.perf_counter() - t0,
            }
        )
        for name in controllers:
            res = run_scenario(sc, name, prior, Np)
            results[(sc.name, name)] = res
            rows.extend(res.rows)
            recovery.extend(res.recovery)
        if auto and with_np4 and "mimo-apc-adaptive" in controllers:
            # the paper's Np = 4 on the plant, to show what the nominal analysis predicts
            res = run_scenario(sc, "mimo-apc-adaptive", prior, DEFAULT_HORIZON)
            res.controller = "mimo-apc-adaptive-np4"
            res.rows = _score(sc, res)
            res.recovery = _recovery(sc, res, _schedule(sc, res.y[0])[1])
            results[(sc.name, res.controller)] = res
            rows.extend(res.rows)
            recovery.extend(res.recovery)
    return {"rows": rows, "recovery": recovery, "horizons": horizons, "results": results}


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main() -> None:  # pragma: no cover - a report printer
    t0 = time.perf_counter()
    out = run_comparison(with_np4=True)
    for key in ("horizons", "rows", "recovery"):
        items = out[key]
        if not items:
            continue
        cols = list(items[0])
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for it in items:
            print("| " + " | ".join(_fmt(it[c]) for c in cols) + " |")
        print()
    for (scn, ctl), res in out["results"].items():
        sc = next(s for s in full_scenarios() if s.name == scn)
        print(f"{scn} {ctl}: runtime {res.runtime_s:.2f} s, band {oscillation_band(res, sc):.4f} V")
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    main()

"""Robustness sweep of the adaptive MIMO-APC on the paper's quadruple tank (T = 1 s).

Every draw (seeded, :func:`draw_cases`) combines three kinds of trouble:

plant-model mismatch
    The plant is the paper's Table 3 tank (``g1 = 0.7, g2 = 0.6``) with the pump gains
    ``k1, k2`` and the four outlet areas ``a1..a4`` each scaled by an independent factor
    uniform in ``[0.7, 1.3]``: static gains and time constants move (``T_i = A_i / a_i
    sqrt(2 h_i / g)``, ``K ~ k T / A``), and so do the interactions.
sensor noise
    Gaussian noise on both measured levels, std uniform in ``[0, 0.01]`` V.
poor prior (cold start)
    The controller's prior is the model fitted once on the *nominal* plant
    (:func:`~apc_gateway.offline.comparison_tank.fit_prior`, PRBS +-0.4 V, 800 s), not on
    the drawn plant: the controller never saw the plant it runs on. The horizon is chosen
    from that prior (:func:`~apc_gateway.offline.comparison_tank.select_horizon`); it is
    ``Np = 4`` (nominal closed-loop radius 0.84), so every draw runs at ``Np = 4``.

Each drawn plant starts at rest at the operating point where its lower levels equal the
nominal ones (``y0 = (5.48, 3.67)`` V; the pump voltages solving the steady state of the
drawn plant, within ``[0, 10]`` V for every factor in the box), so the setpoints are the
same for every draw and no tank starts spilling. Scenario (:data:`STEPS`, 360 s): ``y1``
+0.5 V at 10 s, ``y2`` +0.5 V at 130 s, both back to ``y0`` at 250 s (windows of about 5
``T1``, ``T1 = 24`` s nominal).

Controller: :class:`~apc_gateway.control.MimoApc` exactly as in the tank comparison
(``n = m = 2``, ``offset="delta"``, driver ``tau = 3 s``, limits ``[0, 10]`` V, rate 1 V/s,
adaptation on with forgetting 1, ``p0 = 1``, dead zone 0.004 V, default trace bound), with
the covariance-reset supervision (``reset_threshold = 0.15`` V, holdoff 20) on or off;
nothing else differs.

Success of a draw (:func:`judge`), on the noise-free outputs ``kc (h1, h2)`` (noise is not
a tracking error): finite throughout; over the last 20 % of every setpoint window
``|y - y_sp| < 0.1`` V (1 % of the 10 V range) on both outputs; no tank at its rim and
no lower level empty in those tails (no output pinned at a limit); no sustained
oscillation, i.e. the peak-to-peak of each pump voltage over those tails is below 1 V.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from apc_gateway.control import (
    ActuatorLimits,
    AdaptationSettings,
    ArxModel,
    DriverBlock,
    MimoApc,
)
from plant_emulators.models.quadtank import (
    QUADTANK_PARAMETER_SETS,
    QuadTankModel,
    QuadTankParams,
    equilibrium,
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
    "DURATION",
    "STEPS",
    "TOLERANCE",
    "Case",
    "DrawResult",
    "draw_cases",
    "judge",
    "nominal_prior",
    "run_case",
    "run_robustness",
]

CONTROLLER = "mimo-apc-adaptive"
DURATION = 360.0
STEPS: tuple[tuple[float, float, float], ...] = (
    (10.0, 0.5, 0.0),
    (130.0, 0.0, 0.5),
    (250.0, 0.0, 0.0),
)
"""``(t_s, dy1, dy2)``: from ``t`` on the setpoint is ``y0 + (dy1, dy2)``."""
TOLERANCE = 0.1
"""V; 1 % of the 10 V range."""
TAIL = 0.2
OSCILLATION_DU = 1.0
"""V; largest peak-to-peak of a pump voltage over a tail before it counts as oscillating."""
MISMATCH = (0.7, 1.3)
NOISE_MAX = 0.01
PRIOR_PRBS_S = 800.0

_NOMINAL = QUADTANK_PARAMETER_SETS["paper"]


@dataclass(frozen=True)
class Case:
    """One draw: the factors on ``k1, k2`` and ``a1..a4``, the noise std and its seed."""

    index: int
    k_factor: tuple[float, float]
    a_factor: tuple[float, float, float, float]
    noise_std: float
    noise_seed: int

    def params(self) -> QuadTankParams:
        """The drawn plant (the nominal name kept)."""
        p = _NOMINAL
        return replace(
            p,
            k=tuple(k * f for k, f in zip(p.k, self.k_factor, strict=True)),  # type: ignore[arg-type]
            a=tuple(a * f for a, f in zip(p.a, self.a_factor, strict=True)),  # type: ignore[arg-type]
        )


@dataclass
class DrawResult:
    """Outcome of one case for one controller setting."""

    case: Case
    supervision: bool
    success: bool
    reason: str
    worst_error: float
    resets: int
    y: np.ndarray
    ysp: np.ndarray
    u: np.ndarray


def draw_cases(draws: int, seed: int = 0) -> list[Case]:
    """``draws`` seeded cases (the same list for a given ``(draws, seed)`` prefix-wise)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(draws):
        f = rng.uniform(*MISMATCH, size=6)
        out.append(
            Case(
                index=i,
                k_factor=(float(f[0]), float(f[1])),
                a_factor=(float(f[2]), float(f[3]), float(f[4]), float(f[5])),
                noise_std=float(rng.uniform(0.0, NOISE_MAX)),
                noise_seed=int(rng.integers(0, 2**31 - 1)),
            )
        )
    return out


_PRIOR: ArxModel | None = None


def nominal_prior() -> ArxModel:
    """The controller's prior for every draw: fitted on the nominal plant (cached)."""
    global _PRIOR
    if _PRIOR is None:
        _PRIOR = fit_prior(_NOMINAL, PRIOR_PRBS_S)
    return _PRIOR


def _operating_point(p: QuadTankParams, h_low: np.ndarray) -> np.ndarray:
    """Pump voltages at which ``p`` rests with lower levels ``h_low`` (cm)."""
    g1, g2 = p.gamma
    k1, k2 = p.k
    q = np.asarray(p.a[:2]) * np.sqrt(2.0 * p.g * h_low)  # outflows of tanks 1, 2
    # q1 = g1 k1 v1 + (1 - g2) k2 v2 ; q2 = (1 - g1) k1 v1 + g2 k2 v2
    M = np.array([[g1 * k1, (1.0 - g2) * k2], [(1.0 - g1) * k1, g2 * k2]])
    return np.linalg.solve(M, q)


def _schedule(y0: np.ndarray) -> np.ndarray:
    N = int(DURATION / SAMPLE_TIME)
    sp = np.tile(y0, (N, 1))
    for t, d1, d2 in STEPS:
        sp[round(t / SAMPLE_TIME) :] = y0 + np.array([d1, d2])
    return sp


def _windows(N: int) -> list[tuple[int, int]]:
    ks = [0, *(round(t / SAMPLE_TIME) for t, _, _ in STEPS), N]
    return [(a, b) for a, b in itertools.pairwise(ks) if b > a]


def judge(
    y: np.ndarray, ysp: np.ndarray, u: np.ndarray, levels: np.ndarray, h_max: float
) -> tuple[bool, str, float]:
    """``(success, reason, worst tail error)`` of one run (criteria: module documentation).

    ``y`` are the noise-free outputs, ``levels`` the four levels (cm), all ``(N, .)``.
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


def run_case(
    case: Case,
    *,
    supervision: bool = True,
    prior: ArxModel | None = None,
    horizon: int | None = None,
) -> DrawResult:
    """Run one draw with one controller setting (prior: :func:`nominal_prior` by default)."""
    prior = nominal_prior() if prior is None else prior
    if horizon is None:
        horizon = select_horizon(prior)[0]
    p = case.params()
    h_eq = equilibrium(_NOMINAL, _NOMINAL.v_nominal)
    v0 = _operating_point(p, h_eq[:2])
    h0 = equilibrium(p, v0)
    plant = QuadTankModel(
        p, h0=np.clip(h0, 0.0, p.h_max), noise_std=case.noise_std, seed=case.noise_seed
    )
    y0 = p.kc * h0[:2]
    sp = _schedule(y0)
    adaptation: AdaptationSettings = (
        ADAPTATION if supervision else replace(ADAPTATION, reset_threshold=None)
    )
    ctrl = MimoApc(
        prior,
        horizon=horizon,
        sample_time=SAMPLE_TIME,
        driver=DriverBlock.first_order(TAU, SAMPLE_TIME, horizon, outputs=2),
        limits=ActuatorLimits(U_MIN, U_MAX, RATE_MAX, size=2),
        adaptation=adaptation,
        offset="delta",
        y0=y0,
        u0=v0,
    )
    N = sp.shape[0]
    ys, us, hs = np.empty((N, 2)), np.empty((N, 2)), np.empty((N, 4))
    y = plant.outputs()
    resets = 0
    with np.errstate(all="ignore"):
        for k in range(N):
            hs[k] = plant.levels
            u = np.asarray(ctrl.step(y, sp[k]), dtype=float)
            us[k] = u
            if not np.isfinite(u).all():
                ys[k:], us[k:], hs[k:] = np.nan, np.nan, np.nan
                break
            y = plant.step(u, SAMPLE_TIME)
            resets += _count_resets(ctrl.drain_events())
    y_true = p.kc * hs[:, :2]
    ok, reason, worst = judge(y_true, sp, us, hs, p.h_max)
    return DrawResult(case, supervision, ok, reason, worst, resets, y_true, sp, us)


def _count_resets(events: Sequence[Any]) -> int:
    return sum(1 for e in events if e.kind == "covariance_reset")


def run_robustness(
    draws: int = 100,
    seed: int = 0,
    *,
    samples: Sequence[bool] = (True, False),
    details: list[DrawResult] | None = None,
) -> list[dict[str, Any]]:
    """The sweep: one row per supervision setting in ``samples`` (on, off by default).

    Returns
    -------
    list of dict
        ``{"controller": "mimo-apc-adaptive", "supervision", "draws", "success_share"}``
        plus ``"horizon"``, ``"failures"`` (draw indices), ``"covariance_resets"`` (total
        over the draws) and ``"worst_error_median"`` (V).
    ``details``, if given, receives every :class:`DrawResult`.
    """
    cases = draw_cases(draws, seed)
    prior = nominal_prior()
    horizon = select_horizon(prior)[0]
    out = []
    for sup in samples:
        res = [run_case(c, supervision=bool(sup), prior=prior, horizon=horizon) for c in cases]
        if details is not None:
            details.extend(res)
        n_ok = sum(r.success for r in res)
        out.append(
            {
                "controller": CONTROLLER,
                "supervision": bool(sup),
                "draws": draws,
                "success_share": n_ok / draws if draws else float("nan"),
                "horizon": horizon,
                "failures": [r.case.index for r in res if not r.success],
                "covariance_resets": sum(max(r.resets, 0) for r in res),
                "worst_error_median": float(np.median([r.worst_error for r in res]))
                if res
                else float("nan"),
            }
        )
    return out

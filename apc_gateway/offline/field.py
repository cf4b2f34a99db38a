"""Field behaviour of the controller: the measurements behind ``docs/control.md``.

Each function runs the controller of a shipped loop file (``configs/quadtank-modbus.toml``,
built by :func:`~apc_gateway.runtime.controller_factory.build_controller`, every setting
not in the file at its default) against an in-process plant, faster than real time, and
returns plain numbers. The paper's tank (Table 3) at ``T = 1 s`` unless stated.

* :func:`drift_test`: hours of quiet operation under sensor noise, then a step.
* :func:`noise_ratio`: ``std(u) / std(noise)`` of a quiet run, controller and Johansson PI.
* :func:`noise_tradeoff`: the noise filter's knob against the paper's step ISE.
* :func:`saturation_case`: setpoints the pumps cannot meet together, and the return.
* :func:`constraint_aware_saturation`: saturation time removed by the constraint-aware
  driver on the drone flight and on the tank's large steps.
* :func:`double_step_gap`: MIMO-APC against the SISO-APC pair on simultaneous steps.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from apc_gateway.baselines import DecentralizedPid
from apc_gateway.config.loader import load_loop_config
from apc_gateway.config.models import LoopConfig
from apc_gateway.configs_data import QUADTANK_MODBUS, packaged_loop_file
from apc_gateway.control import MimoApc, at_limits, ise, overshoot
from apc_gateway.runtime.controller_factory import build_controller
from plant_emulators.models import QUADTANK_PARAMETER_SETS, DroneModel, QuadTankModel
from plant_emulators.models.quadtank import equilibrium

from . import comparison_drone as cd
from . import comparison_tank as ct
from .closed_loop import run_closed_loop, summarize

__all__ = [
    "TANK_CONFIG",
    "constraint_aware_saturation",
    "double_step_gap",
    "drift_test",
    "noise_ratio",
    "noise_tradeoff",
    "run_field",
    "saturation_case",
    "tank_config",
]

TANK_CONFIG = packaged_loop_file(QUADTANK_MODBUS)
"""The shipped tank loop file the measurements use (the package's copy of
``configs/quadtank-modbus.toml``, so a wheel install can run them)."""

_PAPER = QUADTANK_PARAMETER_SETS["paper"]
_U0 = np.asarray(_PAPER.v_nominal, dtype=float)


def tank_config(**controller: Any) -> LoopConfig:
    """The shipped tank loop file, with ``[controller]`` keys overridden."""
    cfg = load_loop_config(TANK_CONFIG)
    return cfg.model_copy(update={"controller": cfg.controller.model_copy(update=controller)})


def _tank(noise: float, seed: int) -> tuple[QuadTankModel, np.ndarray]:
    plant = QuadTankModel(_PAPER, noise_std=noise, seed=seed)
    return plant, plant.outputs()


def _true(plant: QuadTankModel) -> np.ndarray:
    return _PAPER.kc * plant.levels[:2]


def drift_test(
    noise: float, seconds: int = 6000, seed: int = 1, config: LoopConfig | None = None
) -> dict[str, float]:
    """Quiet operation at the operating point, then a +0.5 V step on y1 for 150 s.

    Returns
    -------
    dict
        ``b_drift_max`` (largest ``|B_ij(end) - B_ij(0)| / |B_ij(0)|`` over every entry),
        ``b11_start``/``b11_end``, ``updates`` (samples fitted while quiet),
        ``overshoot_pct`` and ``ise`` of the step on the true level, ``fresh_overshoot_pct``
        and ``fresh_ise`` of the same step by a fresh controller on the same noise.
    """
    cfg = config or load_loop_config(TANK_CONFIG)
    plant, y = _tank(noise, seed)
    y0 = y.copy()
    ctrl = build_controller(cfg, y, _U0)
    B0 = ctrl.model.B.copy()
    for _ in range(seconds):
        y = plant.step(ctrl.step(y, y0), 1.0)
    B1 = ctrl.model.B.copy()
    updates = ctrl.estimator.fits
    os_, ise_ = _step(ctrl, plant, y, y0)
    plant2, y2 = _tank(noise, seed + 1000)
    fresh = build_controller(cfg, y2, _U0)
    fos, fise = _step(fresh, plant2, y2, y0)
    return {
        "noise_V": noise,
        "seconds": float(seconds),
        "b_drift_max": float(np.max(np.abs(B1 - B0) / np.abs(B0))),
        "b11_start": float(B0[0, 0, 0]),
        "b11_end": float(B1[0, 0, 0]),
        "updates": float(updates),
        "overshoot_pct": os_,
        "ise": ise_,
        "fresh_overshoot_pct": fos,
        "fresh_ise": fise,
    }


def _step(
    ctrl: MimoApc, plant: QuadTankModel, y: np.ndarray, y0: np.ndarray
) -> tuple[float, float]:
    sp = y0 + np.array([0.5, 0.0])
    true = []
    for _ in range(150):
        true.append(_true(plant))
        y = plant.step(ctrl.step(y, sp), 1.0)
    t = np.array(true)[:, 0]
    return float(overshoot(t, float(y0[0]), float(sp[0]))), float(ise(t, float(sp[0]), 1.0))


def noise_ratio(
    noise: float, seconds: int = 1000, seed: int = 1, config: LoopConfig | None = None
) -> dict[str, list[float]]:
    """``std(u) / std(noise)`` per pump over a quiet run (samples 100 on), APC and PI.

    The PI is the comparison's Johansson PI (rate limit inside its anti-windup) on the same
    plant, noise and seed.
    """
    cfg = config or load_loop_config(TANK_CONFIG)
    out: dict[str, list[float]] = {}
    for name in ("apc", "pi"):
        plant, y = _tank(noise, seed)
        y0 = y.copy()
        if name == "apc":
            ctrl: Any = build_controller(cfg, y, _U0)
        else:
            ctrl = DecentralizedPid(
                ct._pi_gains(_PAPER), 1.0, ct.U_MIN, ct.U_MAX, _U0, y0=y0, rate_max=ct.RATE_MAX
            )
        us = []
        for _ in range(seconds):
            u = ctrl.step(y, y0)
            us.append(u)
            y = plant.step(u, 1.0)
        out[name] = (np.array(us)[100:].std(axis=0) / noise).tolist()
    return out


def _paper_steps_ise(**options: Any) -> tuple[float, float, float]:
    """Total ISE, valve recovery (0.05 V, s) and largest deviation of ``min-phase-paper``."""
    sc = next(s for s in ct.full_scenarios() if s.name == "min-phase-paper")
    prior = _prior(sc)
    res = ct.run_scenario(sc, "mimo-apc-adaptive", prior, 4, options)
    rec = res.recovery[0]
    return sum(r["ise"] for r in res.rows), rec["recovery_0p05V_s"], rec["max_deviation"]


_PRIORS: dict[str, Any] = {}


def _prior(sc: ct.Scenario) -> Any:
    if sc.name not in _PRIORS:
        _PRIORS[sc.name] = ct.fit_prior(sc.plant_params(), sc.prbs_duration)
    return _PRIORS[sc.name]


def noise_tradeoff(
    settings: tuple[tuple[float, int], ...] = (
        (0.0, 1),
        (1.5, 1),
        (3.0, 1),
        (1.0, 2),
        (2.0, 2),
        (4.0, 2),
        (1.0, 4),
        (1.5, 4),
        (2.0, 4),
        (3.0, 4),
    ),
    noise: float = 0.002,
) -> list[dict[str, float]]:
    """The noise filter's trade-off: ``(noise_filter_s, order)`` -> noise ratio and ISE.

    Per setting: ``std(u) / std(noise)`` of each pump (the shipped tank file with that
    filter, :func:`noise_ratio`), the total ISE of the noise-free ``min-phase-paper``
    comparison (the paper's steps, the valve change, the double step back), and the
    valve change's recovery to 0.05 V and largest deviation.
    """
    out = []
    for tau, order in settings:
        cfg = tank_config(noise_filter_s=tau, noise_filter_order=order)
        ratio = noise_ratio(noise, config=cfg)["apc"]
        total, rec, dev = _paper_steps_ise(noise_filter_s=tau, noise_filter_order=order)
        out.append(
            {
                "noise_filter_s": tau,
                "order": float(order),
                "ratio_v1": ratio[0],
                "ratio_v2": ratio[1],
                "paper_steps_ise": total,
                "valve_recovery_0p05V_s": rec,
                "valve_max_deviation_V": dev,
            }
        )
    return out


def saturation_case(config: LoopConfig | None = None, hold: int = 600) -> dict[str, float]:
    """Setpoints the pumps cannot meet together, held ``hold`` s, then back.

    (6.5, 1.0) V from the operating point: v2 would need about -0.4 V. Returns the final
    y1 and y2 errors, the pump voltages and the return's time to within 2 %.
    """
    cfg = config or load_loop_config(TANK_CONFIG)
    plant, y = _tank(0.0, 1)
    y0 = y.copy()
    ctrl = build_controller(cfg, y, _U0)
    sp = np.array([6.5, 1.0])
    u = _U0
    for _ in range(hold):
        u = ctrl.step(y, sp)
        y = plant.step(u, 1.0)
    err_y1, err_y2, u_end = float(y[0] - sp[0]), float(y[1] - sp[1]), u.copy()
    back = []
    for _ in range(300):
        back.append(y)
        y = plant.step(ctrl.step(y, y0), 1.0)
    e = np.abs(np.array(back) - y0)
    inside = np.all(e <= 0.02 * np.abs(y0), axis=1)
    outside = np.flatnonzero(~inside)
    return {
        "y1_error_V": err_y1,
        "y2_error_V": err_y2,
        "v1_V": float(u_end[0]),
        "v2_V": float(u_end[1]),
        "return_within_2pct_s": 0.0 if outside.size == 0 else float(outside[-1] + 1),
    }


def _saturation_time(u: np.ndarray, u0: np.ndarray, limits: Any, T: float) -> float:
    prev = np.vstack([u0, u[:-1]])
    hits = [bool(at_limits(u[k], prev[k], limits, T).any()) for k in range(u.shape[0])]
    return T * float(sum(hits))


def constraint_aware_saturation() -> list[dict[str, Any]]:
    """Saturation time and ISE with and without the constraint-aware driver (all outputs).

    Saturated: any input at a range bound or moved by a full rate step at that sample.

    Drone: the flight of :mod:`.comparison_drone`, fixed model and adaptive; tank: the
    shipped loop file on +2 V steps of y1 (10 s), then y2 (160 s), then both back (310 s),
    460 s, noise-free.
    """
    out = []
    for name in ("mimo-apc", "mimo-apc-adaptive"):
        for aware in (False, True):
            ctrl = cd._apc_controller(cd.OUR_TAU, name == "mimo-apc-adaptive")
            ctrl.constraint_aware = np.full(4, aware)
            res = run_closed_loop(ctrl, DroneModel(), cd.drone_setpoints())
            out.append(
                {
                    "case": f"drone {name}",
                    "constraint_aware": aware,
                    "saturation_s": _saturation_time(
                        res.u, np.zeros(4), ctrl.limits, res.sample_time
                    ),
                    "ise": float(sum(o.ise for o in summarize(res))),
                    "overshoot_pct": float(max(o.overshoot_pct for o in summarize(res))),
                    "u_abs_max": float(np.abs(res.u).max()),
                }
            )
    for aware in (False, True):
        plant, y = _tank(0.0, 1)
        y0 = y.copy()
        ctrl = build_controller(load_loop_config(TANK_CONFIG), y, _U0)
        ctrl.constraint_aware = np.full(2, aware)
        N = 460
        sp = np.tile(y0, (N, 1))
        sp[10:, 0] += 2.0
        sp[160:, 1] += 2.0
        sp[310:] = y0
        us, ys = [], []
        for k in range(N):
            ys.append(_true(plant))
            u = ctrl.step(y, sp[k])
            us.append(u)
            y = plant.step(u, 1.0)
        yy, uu = np.array(ys), np.array(us)
        ovs = [
            overshoot(yy[a:b, i], sp[a - 1, i], sp[a, i])
            for a, b in ((10, 160), (160, 310), (310, N))
            for i in range(2)
            if sp[a, i] != sp[a - 1, i]
        ]
        out.append(
            {
                "case": "tank +2 V steps",
                "constraint_aware": aware,
                "saturation_s": _saturation_time(uu, _U0, ctrl.limits, 1.0),
                "ise": float(np.sum((yy - sp) ** 2)),
                "overshoot_pct": float(max(ovs)),
                "u_abs_max": float(np.abs(uu).max()),
            }
        )
    return out


def double_step_gap() -> list[dict[str, Any]]:
    """MIMO-APC, the SISO-APC pair and the PI on simultaneous +-0.5 V steps (paper tank).

    Same direction (both up, then both back) and opposite directions (y1 up, y2 down,
    then back), 300 s each, noise-free, the comparison's prior and settings.
    """
    base = next(s for s in ct.full_scenarios() if s.name == "min-phase-paper")
    prior = _prior(base)
    p = base.plant_params()
    y0 = p.kc * equilibrium(p, p.v_nominal)[:2]
    out = []
    for label, d2 in (("same direction", 0.5), ("opposite directions", -0.5)):
        events = (
            ct.Event(12.0, "setpoint", (float(y0[0] + 0.5), float(y0[1] + d2))),
            ct.Event(150.0, "setpoint", (float(y0[0]), float(y0[1]))),
        )
        sc = dataclasses.replace(base, name=label, duration=300.0, events=events)
        row: dict[str, Any] = {"steps": label}
        for c in ("mimo-apc-adaptive", "siso-apc", "pi"):
            res = ct.run_scenario(sc, c, prior, 4)
            row[c] = float(sum(r["ise"] for r in res.rows))
        out.append(row)
    return out


def run_field() -> dict[str, Any]:
    """Every measurement of this module (about 40 s), JSON-friendly."""
    cfg = load_loop_config(TANK_CONFIG)
    paper_law = tank_config(noise_filter_s=0.0)
    ratios = {f"{n * 1000:g} mV": noise_ratio(n) for n in (0.002, 0.005)}
    today_ise = 2.9335  # docs/results.md before the noise filter (min-phase-paper, total)
    total, rec, dev = _paper_steps_ise()
    return {
        "drift": [drift_test(n, config=cfg) for n in (0.002, 0.005)],
        "noise_ratio": ratios,
        "noise_ratio_paper_law": {"2 mV": noise_ratio(0.002, config=paper_law)["apc"]},
        "paper_steps_ise": {"default": total, "before": today_ise},
        "valve_recovery": {"recovery_0p05V_s": rec, "max_deviation_V": dev},
        "tradeoff": noise_tradeoff(),
        "saturation": {
            "shipped": saturation_case(cfg),
            "equal_priorities": saturation_case(_equal_priorities(cfg)),
        },
        "constraint_aware": constraint_aware_saturation(),
        "double_steps": double_step_gap(),
    }


def _equal_priorities(cfg: LoopConfig) -> LoopConfig:
    outputs = [o.model_copy(update={"priority": 1.0}) for o in cfg.outputs]
    return cfg.model_copy(update={"outputs": outputs})

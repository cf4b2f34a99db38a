"""Control-quality benchmark: every registered scenario, every controller, one report.

:func:`run_quality` returns the JSON-friendly shape::

    {"rows": [{"scenario", "controller", "output", "ise", "iae", "itae",
               "overshoot_pct", "steady_state_error"}, ...],
     "robustness": [{"controller", "supervision", "draws", "success_share", ...}, ...]}

``"robustness"`` comes from :func:`~apc_gateway.offline.robustness.run_robustness` (100
seeded draws of plant mismatch, sensor noise and a data-sheet cold-start prior on the
paper's tank, with the paper's valve change; MIMO-APC with and without covariance-reset
supervision; then the same draws with a y1 transmitter fault, ``"sensor_fault": true``;
each with the default predictor and the paper's, ``"noise_filter_s": 0.0``). The
pseudo-scenario ``"field-behaviour"`` adds ``"field"``: the measurements of
:mod:`~apc_gateway.offline.field` (issue 11: drift, noise gain, the noise filter's
trade-off curve, saturation, the constraint-aware driver, simultaneous steps).

Scenarios live in :data:`SCENARIOS`, a registry of ``name -> runner``; a runner takes
``seed``, a ``traces`` dict (or ``None``) and a ``details`` dict (or ``None``) and returns
a list of :class:`~apc_gateway.offline.comparison_drone.Row`; given dicts, it fills
``traces`` with ``controller -> ClosedLoopResult`` for the plots and ``details`` with what
the markdown shows beyond the rows (tank: horizon choice, settling times, recovery after
the valve change). The drone flight (with the paper's
driver and with the driver tuned like the PD) and every quadruple-tank scenario of
:func:`~apc_gateway.offline.comparison_tank.full_scenarios` are registered; the slowest,
``nmp-johansson-plus``, takes about 160 s (mostly the oracle MPC at horizon 415).
:func:`render_results_md` turns a result into the markdown of ``docs/results.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from .closed_loop import ClosedLoopResult
from .comparison_drone import (
    DRONE_WAYPOINTS,
    MPC_HORIZON,
    TUNED_DRIVER_NOTE_MD,
    Row,
    markdown_table,
    run_drone_comparison,
    run_drone_tuned_driver,
)
from .comparison_drone import SCENARIO as DRONE_SCENARIO
from .comparison_drone import SCENARIO_TUNED as DRONE_TUNED_SCENARIO
from .comparison_tank import Scenario as TankScenario
from .comparison_tank import full_scenarios, oscillation_band, run_comparison
from .field_report import render_field_section
from .robustness import DESCRIPTION_MD as ROBUSTNESS_MD
from .robustness import run_robustness
from .tank_report import _fmt, _tank_section, _valve_text, _verdict

__all__ = [
    "PAPER_TABLE_1",
    "ROBUSTNESS_DRAWS",
    "SCENARIOS",
    "TANK_SCENARIOS",
    "ScenarioRunner",
    "register_scenario",
    "render_results_md",
    "run_quality",
    "scenario_events",
]

Traces = dict[str, ClosedLoopResult]
ScenarioRunner = Callable[[int, Traces | None, dict[str, Any] | None], list[Row]]

SCENARIOS: dict[str, ScenarioRunner] = {}
"""Registered scenarios, ``name -> runner(seed, traces, details) -> list[Row]``, in order."""


def register_scenario(name: str, runner: ScenarioRunner) -> None:
    """Add (or replace) a scenario of the benchmark."""
    SCENARIOS[name] = runner


register_scenario(
    DRONE_SCENARIO, lambda seed, traces, details: run_drone_comparison(seed, traces=traces)
)
register_scenario(
    DRONE_TUNED_SCENARIO,
    lambda seed, traces, details: run_drone_tuned_driver(seed, traces=traces),
)

ROBUSTNESS_DRAWS = 100

_ROW_KEYS = (
    "scenario",
    "controller",
    "output",
    "ise",
    "iae",
    "itae",
    "overshoot_pct",
    "steady_state_error",
)


def _tank_runner(sc: TankScenario) -> ScenarioRunner:
    def run(seed: int, traces: Traces | None, details: dict[str, Any] | None) -> list[Row]:
        del seed  # the tank runs are deterministic (noise-free)
        out = run_comparison([sc])
        if traces is not None:
            for (_, controller), res in out["results"].items():
                traces[controller] = res.to_closed_loop()
        if details is not None:
            details["horizon"] = out["horizons"][0]
            details["recovery"] = out["recovery"]
            details["settling"] = [
                {k: r[k] for k in ("controller", "output", "settling_time_s")} for r in out["rows"]
            ]
            details["oscillation"] = [
                {
                    "controller": c,
                    "band_V": oscillation_band(res, sc),
                    "final_error_V": _final_error(res),
                }
                for (_, c), res in out["results"].items()
            ]
        return [Row(**{k: r[k] for k in _ROW_KEYS}) for r in out["rows"]]

    return run


def _final_error(res: Any) -> float:
    """Largest mean ``|y - y_sp|`` of the two outputs over the last 10 % of the run (V)."""
    n = max(1, res.t.shape[0] // 10)
    return float(np.max(np.mean(np.abs(res.y[-n:] - res.ysp[-n:]), axis=0)))


TANK_SCENARIOS: dict[str, TankScenario] = {sc.name: sc for sc in full_scenarios()}
"""The registered quadruple-tank scenarios, ``name -> Scenario``."""

for _sc in TANK_SCENARIOS.values():
    register_scenario(_sc.name, _tank_runner(_sc))

FIELD_SCENARIO = "field-behaviour"
"""The field measurements of :mod:`.field` (no rows: a ``"field"`` object in the JSON)."""


def _field_runner(seed: int, traces: Traces | None, details: dict[str, Any] | None) -> list[Row]:
    from .field import run_field  # the lab's slowest imports only when asked for

    del seed, traces
    if details is not None:
        details.update(run_field())
    return []


register_scenario(FIELD_SCENARIO, _field_runner)

_FIELDS = (
    "scenario",
    "controller",
    "output",
    "ise",
    "iae",
    "itae",
    "overshoot_pct",
    "steady_state_error",
)

PAPER_TABLE_1: dict[tuple[str, str], tuple[float, float, float]] = {
    ("x", "PD"): (118.12, 159.99, 1862.70),
    ("x", "EPSAC"): (100.81, 134.20, 1279.60),
    ("x", "MIMO-APC"): (88.53, 119.33, 1138.00),
    ("y", "PD"): (87.28, 164.65, 2360.50),
    ("y", "EPSAC"): (68.89, 131.68, 1990.90),
    ("y", "MIMO-APC"): (59.60, 101.32, 1438.70),
}
"""The paper's Table 1 (ISE, IAE, ITAE) as read in DESIGN.md; raw sums, unknown flight."""


def scenario_events() -> dict[str, list[tuple[float, str]]]:
    """Plant changes of the registered scenarios, ``name -> [(t in s, label)]`` (plots)."""
    out: dict[str, list[tuple[float, str]]] = {}
    for name, sc in TANK_SCENARIOS.items():
        out[name] = [(e.t, _valve_text(e.value)) for e in sc.events if e.kind == "gamma"]
    return out


def run_quality(
    scenarios: Iterable[str] | None = None,
    seed: int = 0,
    *,
    robustness_draws: int | None = None,
    traces: dict[str, Traces] | None = None,
    details: dict[str, dict[str, Any]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark.

    Parameters
    ----------
    scenarios : iterable of str, optional
        Names from :data:`SCENARIOS`; all of them by default.
    seed : int
        Passed to every runner (the drone flight and the tank runs are deterministic) and
        to the robustness sweep.
    robustness_draws : int, optional
        Draws of the robustness sweep; ``0`` skips it (``"robustness": []``). Default:
        :data:`ROBUSTNESS_DRAWS` for the full benchmark (``scenarios`` not given), ``0``
        when a subset of scenarios is asked for (a quick partial run does not pay for the
        sweep).
    traces : dict, optional
        Filled with ``scenario -> controller -> ClosedLoopResult`` (for the plots of
        ``--report``).
    details : dict, optional
        Filled with ``scenario -> details`` (module documentation) for
        :func:`render_results_md`; not part of the JSON result.
    progress : callable, optional
        Called with one line of text when a scenario or a sweep starts and ends (the
        command line prints them on stderr).

    Returns
    -------
    dict
        ``{"rows": [...], "robustness": [...]}`` (module documentation), plus ``"field"``
        (:func:`~apc_gateway.offline.field.run_field`) when ``"field-behaviour"`` ran;
        floats are plain Python floats.

    Raises
    ------
    KeyError
        For an unknown scenario name.
    """
    names = list(SCENARIOS) if scenarios is None else list(scenarios)
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise KeyError(f"unknown quality scenario(s) {unknown}; known: {list(SCENARIOS)}")
    say = progress or (lambda line: None)
    rows: list[dict[str, Any]] = []
    field: dict[str, Any] = {}
    for i, name in enumerate(names, 1):
        runs: Traces | None = None if traces is None else traces.setdefault(name, {})
        info = None if details is None else details.setdefault(name, {})
        if name == FIELD_SCENARIO:
            info = field if info is None else info
        say(f"scenario {i}/{len(names)} {name} ...")
        start = time.monotonic()
        for row in SCENARIOS[name](seed, runs, info):
            d = row.as_dict()
            rows.append({k: (float(d[k]) if k not in _FIELDS[:3] else d[k]) for k in _FIELDS})
        say(f"scenario {i}/{len(names)} {name} done in {time.monotonic() - start:.0f} s")
    if robustness_draws is None:
        robustness_draws = ROBUSTNESS_DRAWS if scenarios is None else 0
    robustness: list[dict[str, Any]] = []
    if robustness_draws > 0:
        sweeps = [
            (opts, fault) for opts in (None, {"noise_filter_s": 0.0}) for fault in (False, True)
        ]  # the default and the paper's predictor, each without and with a sensor fault
        for j, (opts, fault) in enumerate(sweeps, 1):
            what = f"robustness sweep {j}/{len(sweeps)} ({robustness_draws} draws"
            what += ", sensor fault" if fault else ""
            what += ", paper's predictor)" if opts else ")"
            say(f"{what} ...")
            start = time.monotonic()
            if fault:
                robustness += run_robustness(
                    robustness_draws, seed, sensor_fault=True, apc_options=opts
                )
            else:
                robustness += run_robustness(robustness_draws, seed, apc_options=opts)
            say(f"{what} done in {time.monotonic() - start:.0f} s")
    out: dict[str, Any] = {"rows": rows, "robustness": robustness}
    if FIELD_SCENARIO in names:
        out["field"] = details[FIELD_SCENARIO] if details is not None else field
    return out


def _rows_of(result: Mapping[str, Sequence[Mapping[str, Any]]]) -> list[Row]:
    return [Row(**{k: r[k] for k in _FIELDS}) for r in result["rows"]]


def render_results_md(
    result: Mapping[str, Any],
    details: Mapping[str, Mapping[str, Any]] | None = None,
) -> str:
    """Render a :func:`run_quality` result as the markdown of ``docs/results.md``.

    ``details`` (from ``run_quality(details=...)``) adds the tank scenarios' horizon
    choice, settling times, recovery after the valve change and targets.
    """
    rows = _rows_of(result)
    lines = [
        "# Control quality: MIMO-APC against tuned baselines",
        "",
        "Generated by `apc-gateway bench quality --write-results docs/results.md` (it calls "
        "`apc_gateway.offline.quality.run_quality` and `render_results_md`). Do not edit "
        "the tables by hand.",
        "",
    ]
    scenarios = list(dict.fromkeys(r.scenario for r in rows))
    field = result.get("field") or (details or {}).get(FIELD_SCENARIO)
    if field:
        lines += render_field_section(field)  # type: ignore[arg-type]
    if DRONE_SCENARIO in scenarios:
        lines += _drone_section([r for r in rows if r.scenario == DRONE_SCENARIO])
    if DRONE_TUNED_SCENARIO in scenarios:
        lines += _drone_tuned_section(
            [r for r in rows if r.scenario == DRONE_TUNED_SCENARIO],
            [r for r in rows if r.scenario == DRONE_SCENARIO],
        )
    tank = [s for s in scenarios if s in TANK_SCENARIOS]
    if tank:
        lines += _tank_section(rows, tank, details or {}, TANK_SCENARIOS)
    for scen in scenarios:
        if scen not in (DRONE_SCENARIO, DRONE_TUNED_SCENARIO) and scen not in TANK_SCENARIOS:
            lines += [
                f"## Scenario `{scen}`",
                "",
                *_full_table(r for r in rows if r.scenario == scen),
            ]
    lines += _robustness_section(result.get("robustness", []))
    return "\n".join(lines).rstrip() + "\n"


def _full_table(rows: Iterable[Row]) -> list[str]:
    out = [
        "| controller | output | ISE | IAE | ITAE | overshoot % | steady-state error |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r.controller} | {r.output} | {_fmt(r.ise)} | {_fmt(r.iae)} | "
            f"{_fmt(r.itae, 3)} | {_fmt(r.overshoot_pct, 2)} | {r.steady_state_error:.2e} |"
        )
    return [*out, ""]


def _drone_section(rows: list[Row]) -> list[str]:
    wp = "\n".join(
        f"| {i + 1} | {12 * i}-{12 * (i + 1)} | " + " | ".join(f"{v:g}" for v in w) + " |"
        for i, w in enumerate(DRONE_WAYPOINTS)
    )
    paper = "\n".join(
        f"| {axis} | {ctrl} | {v[0]:.2f} | {v[1]:.2f} | {v[2]:.2f} |"
        for (axis, ctrl), v in PAPER_TABLE_1.items()
    )
    by = {(r.controller, r.output): r for r in rows}
    checks = _target_lines(by, "MIMO-APC (our driver tau = 0.3 s)")
    for axis in ("x", "y"):
        pd, mpc = by.get(("pd", axis)), by.get(("mpc-oracle", axis))
        if pd and mpc:
            checks.append(
                f"- {axis}: for scale, the MPC oracle (true model) has ITAE "
                f"{100 * (pd.itae - mpc.itae) / pd.itae:+.1f} % and ISE "
                f"{100 * (pd.ise - mpc.ise) / pd.ise:+.1f} % vs PD. The oracle minimises ISE "
                "with the true model under the box (its ISE is unchanged to 4 digits with "
                "horizons of 30 and 60 samples), so it is close to the least ISE any "
                "controller without preview can reach here: the tuned PD is already near "
                "it, and the paper's 39 % ITAE gain over PD is not available in this "
                "flight to any controller we ran."
            )
    return [
        f"## Scenario `{DRONE_SCENARIO}`: the quadrotor flight",
        "",
        "Plant: `DroneModel`, the paper's eqs. (39)-(42), four decoupled second-order axes, "
        "T = 66 ms, at rest at the origin at t = 0. Commands limited to [-1, 1] for every "
        "controller. Our flight (the paper does not give its waypoints): four waypoints "
        "(`DRONE_WAYPOINTS`) held 12 s each, 48 s, 728 samples.",
        "",
        "| waypoint | t (s) | x (m) | y (m) | z (m) | yaw (rad) |",
        "|---|---|---|---|---|---|",
        wp,
        "",
        "Indices per output, over the whole 48 s flight with t from 0: ISE = T sum e^2, "
        "IAE = T sum |e|, ITAE = T sum t |e|; overshoot is the largest over the setpoint "
        "steps in % of each step; steady-state error is the largest |e| at the last sample "
        "of each 12 s segment.",
        "",
        "### Table 1 shape (x and y)",
        "",
        "The vs-PD columns are (PD - controller) / PD in %: positive is better than the PD.",
        "",
        markdown_table(rows).rstrip(),
        "",
        "Targets:",
        "",
        *checks,
        "",
        "### All outputs",
        "",
        *_full_table(rows),
        "### Controllers and how each was tuned",
        "",
        "- `mimo-apc`: the paper's fixed model, eqs. (43)-(47), Np = 4, first-order driver "
        "with tau = 0.3 s per axis, no adaptation (`drone_scenario`). tau = 0.3 s is our "
        "setting: the paper does not give the drone's driver coefficients. It is not "
        f"retuned here; `{DRONE_TUNED_SCENARIO}` below tunes tau by the PD's own "
        "objective and method.",
        "- `mimo-apc-adaptive`: the same controller from a prior model about 30 % wrong "
        "(`wrong_prior`: every B_i x 1.3; per axis the near-unit pole kept and the fast "
        "pole's time constant x 1.3), adaptation on: forgetting 0.995, p0 = 100, dead zone "
        "1e-4, no error-triggered resets, trace bound 10 d p0 (default). Chosen on a grid "
        "(forgetting 1 / 0.995 / 0.98 x p0 0.1 / 1 / 100 x dead zone 0 / 1e-4) for total "
        "ISE, re-run with this version's noise-gated adaptation: within 0.01 % of the "
        "grid's best (forgetting 0.995, p0 = 100, no dead zone). Every grid point "
        "overshoots 3-4.3 %: the first manoeuvre comes before the noise level is known, so "
        "it is not fitted, and the 30 %-wrong prior flies it.",
        "- `pd`: decentralised PD (derivative on the measurement, filter N = 10), each "
        "axis tuned by `tune_pd_min_itae`: minimum ITAE of that axis' step sizes of the "
        "flight (each from rest, 12 s) subject to overshoot <= 5 %, on the same plant and "
        "box (grid 9 x 9 in log kp, log td, then Nelder-Mead). Recomputed on every run "
        "(about 6 s); gains x, y kp 9.107 td 0.2336; z kp 55.53 td 0.0835; yaw kp 4.274 "
        "td 0.0211. ITAE puts no price on input moves, and the tuned PD's commands ring "
        "after every step (sign-alternating, decaying over a few seconds on z; see the "
        "plot): the total variation of its commands over the flight, sum |u(k) - u(k-1)|, "
        "is 38 / 39 / 62 / 8 on x / y / z / yaw, against 9.5 / 9.9 / 7.1 / 4.1 for "
        "`mimo-apc` and 26 / 26 / 19 / 16 for the oracle MPC (measured while writing this "
        "section). A plant engineer would detune it; we kept the objective the issue "
        "names.",
        f"- `mpc-oracle`: `CondensedMpc` on the true plant coefficients "
        f"(`DRONE_TRANSFER_FUNCTIONS`, no model error), horizon {MPC_HORIZON}, box [-1, 1], "
        "Q = I, R = r I with r the minimum-total-ISE point of a log grid 1e-6 ... 1 "
        "(`tune_mpc_r`); constant reference, no preview of the next waypoint.",
        "",
        "### The paper's Table 1, for reference",
        "",
        "As read in DESIGN.md (the text's columns are garbled). These are raw sums over a "
        "flight whose waypoints the paper does not give, so they are not directly "
        "comparable with the numbers above; only the relative improvements are.",
        "",
        "| axis | controller | ISE | IAE | ITAE |",
        "|---|---|---|---|---|",
        paper,
        "",
        "Paper's improvement of MIMO-APC over PD: x 25 % / 25.4 % / 38.9 %, y 31.7 % / "
        "38.4 % / 39 % (ISE / IAE / ITAE).",
        "",
    ]


def _pct_vs(value: float, ref: float, better: str, worse: str) -> str:
    d = 100.0 * (value - ref) / ref
    return f"{abs(d):.1f} % {worse if d > 0 else better}"


def _target_lines(by: Mapping[tuple[str, str], Row], label: str) -> list[str]:
    """The drone targets (ITAE vs PD, ISE vs the oracle) on x and y for ``mimo-apc``."""
    out = []
    for axis in ("x", "y"):
        apc, pd, mpc = (by.get((c, axis)) for c in ("mimo-apc", "pd", "mpc-oracle"))
        if apc and pd:
            out.append(
                f"- {axis}: {label} ITAE {_pct_vs(apc.itae, pd.itae, 'below', 'above')} the "
                f"PD's (target: at least 39 % below, the paper's claim: "
                f"{_verdict(pd.itae - apc.itae >= 0.39 * pd.itae)})"
            )
        if apc and mpc:
            out.append(
                f"- {axis}: {label} ISE {_pct_vs(apc.ise, mpc.ise, 'below', 'above')} the "
                f"MPC oracle's (target: within 15 %: {_verdict(apc.ise <= 1.15 * mpc.ise)})"
            )
    return out


def _drone_tuned_section(tuned: list[Row], main: list[Row]) -> list[str]:
    if not main:
        return [
            f"## Scenario `{DRONE_TUNED_SCENARIO}`: MIMO-APC with its driver tuned like the PD",
            "",
            TUNED_DRIVER_NOTE_MD.strip(),
            "",
            f"The baselines were not run (run `{DRONE_SCENARIO}` too for the comparison).",
            "",
            *_full_table(tuned),
        ]
    base = [  # the baselines of the main flight, under this scenario's name for the table
        dataclasses.replace(r, scenario=DRONE_TUNED_SCENARIO)
        for r in main
        if r.controller in ("pd", "mpc-oracle")
    ]
    by = {(r.controller, r.output): r for r in [*tuned, *base]}
    return [
        f"## Scenario `{DRONE_TUNED_SCENARIO}`: MIMO-APC with its driver tuned like the PD",
        "",
        "The same flight, plant, model, horizon and box as `drone-waypoints`; only the "
        "driver's time constant differs. The PD and MPC rows below are those of "
        "`drone-waypoints` (repeated for the comparison).",
        "",
        TUNED_DRIVER_NOTE_MD.strip(),
        "",
        "The vs-PD columns are (PD - controller) / PD in %: positive is better than the PD.",
        "",
        markdown_table([*tuned, *base]).rstrip(),
        "",
        "Targets with the tuned driver:",
        "",
        *_target_lines(by, "tuned MIMO-APC"),
        "",
        *_full_table(tuned),
    ]


def _robustness_section(robustness: Sequence[Mapping[str, Any]]) -> list[str]:
    out = ["## Robustness", ""]
    if not robustness:
        return [*out, "Not measured yet (the `robustness` list of the JSON is empty).", ""]
    out += [
        ROBUSTNESS_MD.strip(),
        "",
        "Each sweep runs twice: with the default predictor (noise filter 1.5 T of order 4) "
        "and with the paper's (`noise_filter_s = 0`). The filter makes the loop slower to "
        "correct a badly wrong prior and overshoot an output step (the sensor fault's "
        "clearing); the paper's predictor chatters on noise (55 / 63 V/V on the pumps).",
        "",
        "| sweep | predictor | supervision | draws | success share | failed draws | "
        "covariance resets (draws with one) | median worst tail error (V) | step overshoot "
        "median / max % | draws over 5 % overshoot | fault-clearing overshoot median / max % "
        "of offset | median IAE (V s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in robustness:
        fails = r.get("failures", [])
        sweep = "with y1 sensor fault" if r.get("sensor_fault") else "mismatch, noise, cold prior"
        law = "paper's" if r.get("noise_filter_s") == 0.0 else "default"
        out.append(
            f"| {sweep} | {law} | {'on' if r.get('supervision') else 'off'} | {r['draws']} | "
            f"{100 * r['success_share']:.1f} % | "
            f"{', '.join(map(str, fails)) if fails else 'none'} | "
            f"{r.get('covariance_resets', '')} ({r.get('draws_with_reset', '')}) | "
            f"{_fmt(r.get('worst_error_median', math.nan), 4)} | "
            f"{_fmt(r.get('overshoot_median', math.nan), 2)} / "
            f"{_fmt(r.get('overshoot_max', math.nan), 2)} | "
            f"{100 * r.get('overshoot_over_5pct_share', math.nan):.0f} % | "
            + (
                f"{_fmt(r['fault_clear_overshoot_median'], 2)} / "
                f"{_fmt(r['fault_clear_overshoot_max'], 2)} | "
                if r.get("fault_clear_overshoot_median") is not None
                else "- | "
            )
            + f"{_fmt(r.get('iae_median', math.nan), 2)} |"
        )
    horizon = sorted({r["horizon"] for r in robustness if r.get("horizon") is not None})
    rejected = sorted({r["rejected_draws"] for r in robustness if "rejected_draws" in r})
    thr = next((r.get("reset_threshold") for r in robustness if r.get("reset_threshold")), None)
    out += [
        "",
        f"Horizon {', '.join(map(str, horizon))}; infeasible draws redrawn: "
        f"{', '.join(map(str, rejected))}" + (f"; reset threshold {thr} V." if thr else "."),
    ]
    reasons = [x for r in robustness for x in r.get("failure_reasons", [])]
    if reasons:
        out += ["", "Failures: " + "; ".join(reasons) + "."]
    return [*out, ""]

"""Markdown of the quadruple-tank comparison in ``docs/results.md`` (for :mod:`.quality`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from .comparison_drone import Row
from .comparison_tank import Scenario as TankScenario

__all__ = ["UNSTABLE_V"]


def _fmt(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}f}" if math.isfinite(v) else str(v)


def _tank_section(
    rows: list[Row],
    names: list[str],
    details: Mapping[str, Mapping[str, Any]],
    scenarios: Mapping[str, TankScenario],
) -> list[str]:
    out = [
        "## Quadruple tank",
        "",
        "Plant: the nonlinear `QuadTankModel` (Johansson 2000, the paper's eqs. (48)-(51)) "
        "at T = 1 s, noise-free unless the scenario says otherwise (then the controllers see "
        "the noisy levels and the indices are on the true ones), starting at rest at the "
        "equilibrium of the set's nominal "
        "pump voltages; pumps limited to [0, 10] V and 1 V/s for every controller. "
        "Scenarios and controllers as documented in `apc_gateway.offline.comparison_tank` "
        "(`full_scenarios`): setpoint steps on both levels, a valve change and a step "
        "back. Controllers: `mimo-apc-adaptive` (prior fitted to a PRBS test on the "
        "plant, Np = 4 unless its nominal loop is unstable, then the automatic horizon; "
        "every other setting at its default: noise filter 1.5 T of order 4, noise-gated "
        "adaptation, saturation-aware law), `mimo-apc-paper-law` (the same with the "
        "paper's predictor, `noise_filter_s = 0`), "
        "`siso-apc` (the same algorithm with r = s = 1 on the diagonal of the same prior: "
        "same horizon, driver tau = 3 s, limits, adaptation and defaults), `pi` (Johansson's "
        "P- PI, K = 3.0 / 2.7, Ti = 30 / 40 s, rescaled by the ratio of the diagonal static "
        "gains and time constants for the other sets; back-calculation anti-windup fed with "
        "the rate-limited, clipped output: the actuator's 1 V/s is inside the PI. Fed with "
        "the unlimited value, as before, its overshoot on `min-phase-paper` was 22.8 %; with "
        "the rate-limited value it is 19.1 %, and without any rate limit 21.2 %: the rest is "
        "the PI's own tuning, not windup), "
        "`mpc-oracle` (condensed MPC on the true linearisation at the start operating "
        "point, four levels measured, Q = 1 / V^2, R = 0.1 / V^2 on moves, horizon "
        "ceil(6 T1 / T) samples because shorter ones kept a steady offset on the "
        "non-minimum-phase tank, same box and move bound, offset-free by a state "
        "disturbance estimate; its model is not updated at the valve change).",
        "",
        "Indices per output over the whole run (ISE, IAE, ITAE with t from 0); overshoot "
        "the largest over that output's steps in % of the step; steady-state error the "
        "largest mean |e| over the last 10 % of every window between events; settling "
        "time the largest 2 %-of-step settling time over that output's steps.",
        "",
    ]
    for name in names:
        sc = scenarios[name]
        info = details.get(name, {})
        phase = "minimum phase" if sc.minimum_phase else "non-minimum phase"
        sc_rows = [r for r in rows if r.scenario == name]
        out += [
            f"### Scenario `{name}`",
            "",
            f"Set `{sc.params}`, start g = {sc.gamma}, {phase}, {sc.duration:g} s. Events: "
            + "; ".join(_event_text(e) for e in sc.events)
            + ".",
            "",
        ]
        hz = info.get("horizon")
        if hz:
            out += [
                (
                    f"Horizon: Np = 4 would leave the nominal loop unstable (spectral radius "
                    f"{hz['radius_np4']:.3f}); the automatic choice is Np = {hz['horizon']} "
                    f"(radius {hz['radius']:.3f})."
                    if hz["automatic"]
                    else f"Horizon: the paper's Np = 4 (nominal closed-loop spectral radius "
                    f"{hz['radius']:.3f})."
                ),
                "",
            ]
        settle = {
            (d["controller"], d["output"]): d["settling_time_s"] for d in info.get("settling", [])
        }
        final = {d["controller"]: d["final_error_V"] for d in info.get("oscillation", [])}
        if sc.noise_std > 0:
            out += [
                f"Level-sensor noise {1000 * sc.noise_std:g} mV (seed {sc.seed}); indices on "
                "the true levels.",
                "",
            ]
        out += _tank_table(sc_rows, settle, final)
        out += _tank_targets(sc, sc_rows, info)
    return out


def _valve_text(value: Sequence[float | None]) -> str:
    return ", ".join(f"g{i + 1} {v:g}" for i, v in enumerate(value) if v is not None)


def _event_text(e: Any) -> str:
    if e.kind == "gamma":
        return f"valve change to {_valve_text(e.value)} at {e.t:g} s"
    parts = [f"y{i + 1}sp = {v:.2f} V" for i, v in enumerate(e.value) if v is not None]
    return f"{', '.join(parts)} at {e.t:g} s"


UNSTABLE_V = 0.5
"""A controller whose mean |e| over the last 10 % of the run exceeds this (V) has lost
the levels: the table says "unstable" instead of scoring it."""


def _tracking(final: float | None) -> str:
    if final is None:
        return "-"
    if not math.isfinite(final) or final > UNSTABLE_V:
        return f"no: unstable (end error {_fmt(final, 2)} V)"
    return "yes" if final < 0.05 else f"slowly (end error {final:.3f} V)"


def _tank_table(
    rows: list[Row],
    settle: Mapping[tuple[str, str], float],
    final: Mapping[str, float] | None = None,
) -> list[str]:
    final = final or {}
    out = [
        "| controller | output | tracks at the end | ISE | IAE | ITAE | overshoot % | "
        "settling time s | steady-state error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        st = settle.get((r.controller, r.output))
        out.append(
            f"| {r.controller} | {r.output} | {_tracking(final.get(r.controller))} | "
            f"{_fmt(r.ise)} | {_fmt(r.iae)} | "
            f"{_fmt(r.itae, 3)} | {_fmt(r.overshoot_pct, 2)} | "
            f"{'-' if st is None else _fmt(st, 0)} | {r.steady_state_error:.2e} |"
        )
    return [*out, ""]


def _verdict(ok: bool) -> str:
    return "met" if ok else "missed"


def _tank_targets(sc: TankScenario, rows: list[Row], info: Mapping[str, Any]) -> list[str]:
    apc = [r for r in rows if r.controller == "mimo-apc-adaptive"]
    siso = [r for r in rows if r.controller == "siso-apc"]
    out = []
    osc = {d["controller"]: d for d in info.get("oscillation", [])}
    lost = [
        c
        for c in ("siso-apc", "pi", "mimo-apc-paper-law", "mimo-apc-adaptive")
        if c in osc and not (osc[c]["final_error_V"] <= UNSTABLE_V)
    ]
    if apc and siso:
        a, b = sum(r.ise for r in apc), sum(r.ise for r in siso)
        if "siso-apc" in lost:
            out.append(
                f"- Coupling: the decentralised SISO-APC pair is unstable here (it loses the "
                f"levels: error {_fmt(osc['siso-apc']['final_error_V'], 2)} V over the last "
                f"10 % of the run), so its ISE ({b:.4g}) is not a comparison: the MIMO-APC "
                f"({a:.4g}) "
                + ("is unstable too." if "mimo-apc-adaptive" in lost else "keeps the levels.")
            )
        else:
            out.append(
                f"- Coupling: MIMO-APC total ISE {a:.4f} against the decentralised SISO-APC's "
                f"{b:.4f} ({100 * (a - b) / b:+.1f} %; target: below: {_verdict(a < b)})."
            )
    if "pi" in lost:
        out.append(
            "- The PI (Johansson's, tuned for the minimum-phase P- set and rescaled) is "
            f"unstable here: error {_fmt(osc['pi']['final_error_V'], 2)} V over the last 10 % "
            "of the run."
        )
    if apc and sc.minimum_phase:
        ov = max(r.overshoot_pct for r in apc)
        sse = max(r.steady_state_error for r in apc)
        out.append(
            f"- Overshoot per tank {', '.join(f'{r.output} {r.overshoot_pct:.2f} %' for r in apc)}"
            f" (target <= 5 %: {_verdict(ov <= 5.0)}); steady-state error at most "
            f"{sse:.2e} V (target < 0.05 V, 0.5 % of the 10 V range: {_verdict(sse < 0.05)})."
        )
    if apc and not sc.minimum_phase and "mimo-apc-adaptive" in osc:
        d = osc["mimo-apc-adaptive"]
        sse = max(r.steady_state_error for r in apc)
        final = d["final_error_V"]
        out.append(
            f"- Non-minimum phase: MIMO-APC error over the last 10 % of the run "
            f"{final:.2e} V (target: stable tracking of both levels: "
            f"{_verdict(math.isfinite(final) and final < 0.05)}); at the end of every window "
            f"between events at most {sse:.2e} V, largest peak-to-peak of the error over the "
            f"last 30 % of a window {d['band_V']:.3f} V ("
            + (
                "settled in every window"
                if sse < 0.05 and d["band_V"] < 0.1
                else "not settled in every window: still converging when the next event "
                "comes, not a sustained oscillation if the run's end is on the setpoint"
            )
            + ")."
        )
    rec = [x for x in info.get("recovery", [])]
    if rec:
        out += [
            "",
            "Recovery after the valve change (both outputs back within 2 % of their setpoints "
            "for good; target for the minimum-phase runs: within 3 T1 of tank 1 at the new "
            "equilibrium):",
            "",
            "| controller | valve at s | back within 2 % after s | 3 T1 s | within 3 T1 | "
            "back within 0.05 V after s | largest deviation V |",
            "|---|---|---|---|---|---|---|",
        ]
        for x in rec:
            out.append(
                f"| {x['controller']} | {x['event_t_s']:g} | {_fmt(x['recovery_s'], 0)} | "
                f"{3 * x['T1_s']:.0f} | {'yes' if x['within_3T1'] else 'no'} | "
                f"{_fmt(x['recovery_0p05V_s'], 0)} | {x['max_deviation']:.3f} |"
            )
    return [*out, ""] if out else []

"""Markdown of the field measurements (:func:`~apc_gateway.offline.field.run_field`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

__all__ = ["render_field_section"]


def _f(v: float, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if isinstance(v, int | float) and math.isfinite(v) else str(v)


def render_field_section(field: Mapping[str, Any]) -> list[str]:
    """The ``## Field behaviour`` section of ``docs/results.md`` (list of lines)."""
    out = [
        "## Field behaviour (issue 11)",
        "",
        "Measured by `apc_gateway.offline.field.run_field` (`apc-gateway bench quality "
        "--scenario field-behaviour`, about 15 s): the controller of the shipped "
        "`configs/quadtank-modbus.toml` (every setting the file does not set at its "
        "default), built by the runtime's `build_controller`, against the in-process paper "
        "tank (Table 3, T = 1 s), faster than real time. Design and literature: "
        "`docs/control.md`.",
        "",
    ]
    drift = field.get("drift", [])
    if drift:
        out += [
            "### No drift on noise",
            "",
            "Quiet operation at the operating point (setpoints = initial levels) with white "
            "sensor noise, then a +0.5 V step on y1 for 150 s, judged on the true level. "
            "Before this issue the same run grew B_11 from 0.112 to 0.28 (2 mV) and 0.41 "
            "(5 mV), and the step after 5 mV overshot 33.6 %.",
            "",
            "| noise | quiet s | samples fitted | largest change of a B entry | B_11 start -> end "
            "| step overshoot % | step ISE | fresh controller overshoot % / ISE |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for d in drift:
            out.append(
                f"| {1000 * d['noise_V']:g} mV | {d['seconds']:g} | {d['updates']:g} | "
                f"{100 * d['b_drift_max']:.1f} % | {d['b11_start']:.4f} -> {d['b11_end']:.4f} | "
                f"{_f(d['overshoot_pct'], 2)} | {_f(d['ise'])} | "
                f"{_f(d['fresh_overshoot_pct'], 2)} / {_f(d['fresh_ise'])} |"
            )
        out.append("")
    ratio = field.get("noise_ratio", {})
    if ratio:
        out += [
            "### Quiet actuators",
            "",
            "std(u) / std(noise) of each pump over samples 100-1000 of a quiet run, same "
            "plant, noise and seed for both controllers (the PI is the comparison's Johansson "
            "PI with the rate limit inside its anti-windup):",
            "",
            "| noise | MIMO-APC v1 / v2 | Johansson PI v1 / v2 | ratio to the PI |",
            "|---|---|---|---|",
        ]
        for k, v in ratio.items():
            a, p = v["apc"], v["pi"]
            out.append(
                f"| {k} | {a[0]:.2f} / {a[1]:.2f} | {p[0]:.2f} / {p[1]:.2f} | "
                f"{a[0] / p[0]:.2f} / {a[1] / p[1]:.2f} |"
            )
        pl = field.get("noise_ratio_paper_law", {}).get("2 mV")
        ise = field.get("paper_steps_ise", {})
        out += [""]
        if pl:
            out.append(
                f"With the paper's predictor (`noise_filter_s = 0`) the same run gives "
                f"{pl[0]:.1f} / {pl[1]:.1f}."
            )
        if ise:
            out.append(
                f"The paper's steps (`min-phase-paper`, noise-free, total ISE): "
                f"{ise['default']:.4f} with the defaults against {ise['before']:.4f} before "
                f"({100 * (ise['default'] / ise['before'] - 1):+.1f} %)."
            )
        out.append("")
    trade = field.get("tradeoff", [])
    if trade:
        out += [
            "### The noise filter's trade-off curve",
            "",
            "`noise_filter_s` (time constant of the observer polynomial T = (1 - a q^-1)^order, "
            "a = exp(-T / noise_filter_s)) and `noise_filter_order`: std(u)/std(noise) at 2 mV "
            "against the total ISE of the paper's steps (noise-free `min-phase-paper`, which "
            "includes the valve change) and the valve change's recovery. The filter does not "
            "change the nominal setpoint response; what it slows is the reaction to what the "
            "model does not explain (the valve change, a wrong prior, an output step).",
            "",
            "| noise_filter_s | order | std(u)/std(noise) v1 / v2 | paper steps ISE | valve: "
            "back within 0.05 V after s | valve: largest deviation V |",
            "|---|---|---|---|---|---|",
        ]
        for t in trade:
            default = " (default)" if t["noise_filter_s"] == 1.5 and t["order"] == 4 else ""
            out.append(
                f"| {t['noise_filter_s']:g}{default} | {t['order']:g} | "
                f"{t['ratio_v1']:.2f} / {t['ratio_v2']:.2f} | {t['paper_steps_ise']:.4f} | "
                f"{_f(t['valve_recovery_0p05V_s'], 0)} | {t['valve_max_deviation_V']:.3f} |"
            )
        out.append("")
    sat = field.get("saturation", {})
    if sat:
        out += [
            "### Saturation-aware law",
            "",
            "Setpoints (6.5, 1.0) V from the operating point: v2 would need about -0.4 V. "
            "Held 600 s, then both setpoints back. Before this issue v2 was clipped to 0 while "
            "v1 kept the unclipped joint solution's value, and y1 settled 0.026 V off.",
            "",
            "| priorities | y1 error at the end V | y2 error V | v1 V | v2 V | back within 2 % "
            "after s (before: 18) |",
            "|---|---|---|---|---|---|",
        ]
        labels = {"shipped": "y1 10, y2 1 (shipped)", "equal_priorities": "equal"}
        for k, d in sat.items():
            out.append(
                f"| {labels.get(k, k)} | {d['y1_error_V']:+.4f} | {d['y2_error_V']:+.3f} | "
                f"{d['v1_V']:.3f} | {d['v2_V']:.3f} | {_f(d['return_within_2pct_s'], 0)} |"
            )
        out.append("")
    ca = field.get("constraint_aware", [])
    if ca:
        out += [
            "### Constraint-aware driver (the paper's future work)",
            "",
            "Saturation time: samples with any input at a range bound or moved by a full rate "
            "step, times T. Drone: our waypoint flight (48 s); tank: +2 V steps of y1 (10 s), "
            "y2 (160 s), both back (310 s), 460 s, noise-free, the shipped loop file. The "
            "driver keeps 2 % of each range and rate free (`constraint_margin`).",
            "",
            "| case | constraint-aware | saturation s | ISE | largest overshoot % | max abs u |",
            "|---|---|---|---|---|---|",
        ]
        for d in ca:
            out.append(
                f"| {d['case']} | {'yes' if d['constraint_aware'] else 'no'} | "
                f"{d['saturation_s']:.2f} | {d['ise']:.4f} | {_f(d['overshoot_pct'], 2)} | "
                f"{d['u_abs_max']:.3f} |"
            )
        out.append("")
    ds = field.get("double_steps", [])
    if ds:
        out += [
            "### MIMO-APC against the SISO-APC pair on the weakly coupled tank",
            "",
            "The 2-5 % ISE the MIMO-APC loses to the SISO-APC pair on `min-phase-paper` is all "
            "in the double step back (both setpoints down at once). Simultaneous +-0.5 V "
            "steps, 300 s, total ISE:",
            "",
            "| steps | MIMO-APC | SISO-APC pair | PI |",
            "|---|---|---|---|",
        ]
        for d in ds:
            out.append(
                f"| {d['steps']} | {d['mimo-apc-adaptive']:.4f} | {d['siso-apc']:.4f} | "
                f"{d['pi']:.4f} |"
            )
        out += [
            "",
            "The MIMO-APC decouples: each output follows its own reference trajectory whatever "
            "the other does. When both levels move the same way the coupling helps the SISO "
            "pair (each pump's move also pushes the other tank the way it is going), when they "
            "move in opposite directions it hurts it. The new law does not close the gap "
            "because it is not a defect: it is the price of decoupling in the one direction "
            "where the coupling is helpful.",
            "",
        ]
    return out

"""Text the console prints: a loop's state, a command's outcome, an event line."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

from apc_gateway.telemetry.records import printable

from .client import CommandResult
from .fabric import StateReply

__all__ = ["format_event", "format_result", "format_state", "format_state_checked"]


def _num(value: Any, spec: str = ".4g") -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "-"
    try:
        return format(value, spec) if math.isfinite(value) else "-"
    except (OverflowError, ValueError):  # an integer too large for a float
        return "-"


def _range(r: Any) -> str:
    if isinstance(r, list | tuple) and len(r) == 2:
        return f"[{_num(r[0], 'g')}, {_num(r[1], 'g')}]"
    return "-"


def format_state(reply: StateReply) -> str:
    """A loop's state as a few aligned lines (mode, CV/MV table, model health, faults).

    A state whose fields have the wrong types (a hostile or broken answer) prints as one
    line saying so; control characters are escaped.
    """
    text, _ = format_state_checked(reply)
    return text


def format_state_checked(reply: StateReply) -> tuple[str, bool]:
    """:func:`format_state` and whether the state was usable."""
    try:
        return "\n".join(printable(line) for line in _format_state(reply).split("\n")), True
    except (AttributeError, TypeError, ValueError, KeyError, OverflowError, IndexError) as exc:
        head = printable(f"{reply.site}/{reply.loop}")
        return f"{head}  UNUSABLE STATE: {type(exc).__name__}: {printable(str(exc))[:200]}", False


def _format_state(reply: StateReply) -> str:
    head = f"{reply.site}/{reply.loop}"
    if reply.state is None:
        return f"{head}  ERROR  {reply.error}"
    st = reply.state
    comm = "comm ok" if st.get("comm_ok") else "COMM LOST"
    good = "inputs good" if st.get("inputs_good") else "INPUTS BAD"
    speed = st.get("speed", 1.0)
    period = f"period {_num(st.get('period_s'), 'g')} s" + (
        f" (speed {_num(speed, 'g')})" if speed not in (None, 1, 1.0) else ""
    )
    lines = [
        f"{head}  {st.get('mode', '?')}  {comm}  {good}  {period}  cycles "
        f"{st.get('cycles', 0)} (good {st.get('good_cycles', 0)})  overruns "
        f"{st.get('overruns', 0)}  missed {st.get('missed', 0)}  latency "
        f"{_num(st.get('latency_ms'), '.2f')} ms"
    ]
    limits = st.get("signals") or {}
    outs: Mapping[str, Any] = limits.get("outputs") or {n: {} for n in st.get("y", {})}
    quality = st.get("quality") or {}
    latched = st.get("latched") or {}
    oplim = st.get("limits") if isinstance(st.get("limits"), dict) else {}
    lines.append(
        f"  {'output':10s} {'value':>9s} {'setpoint':>9s} {'unit':5s} {'range':14s} "
        f"{'sp range':14s} {'quality':8s} latched"
    )
    for name, lim in outs.items():
        lines.append(
            f"  {name:10s} {_num(st.get('y', {}).get(name)):>9s} "
            f"{_num(st.get('ysp', {}).get(name)):>9s} {lim.get('unit', '') or '':5s} "
            f"{_range(lim.get('range')):14s} {_range(lim.get('setpoint_range')):14s} "
            f"{quality.get(name, '-'):8s} {latched.get(name, '')}"
            + (f"  operator limits {_range(oplim[name])}" if name in oplim else "")
        )
    ins: Mapping[str, Any] = limits.get("inputs") or {n: {} for n in st.get("u", {})}
    lines.append(f"  {'input':10s} {'value':>9s} {'':9s} {'unit':5s} {'range':14s} rate max")
    for name, lim in ins.items():
        rate = lim.get("rate_max")
        lines.append(
            f"  {name:10s} {_num(st.get('u', {}).get(name)):>9s} {'':9s} "
            f"{lim.get('unit', '') or '':5s} {_range(lim.get('range')):14s} "
            f"{_num(rate, 'g') + '/s' if rate is not None else '-'}"
        )
    diag = st.get("diagnostics")
    if diag:
        errors = diag.get("prediction_error") or []
        names = list(outs)
        err = " ".join(f"{n} {_num(e, '+.2e')}" for n, e in zip(names, errors, strict=False)) or "-"
        lines.append(
            f"  model: prediction error {err}  trace(P) {_num(diag.get('trace_p'), '.4g')}  "
            f"resets {diag.get('resets', 0)}  law {diag.get('law_status', '?')}  "
            f"rcond(H) {_num(diag.get('h_rcond'), '.2e')}"
        )
    else:
        lines.append("  model: no controller yet (no good cycle)")
    faults = st.get("faults") or {}
    lines.append("  faults: " + ("; ".join(f"{v}" for v in faults.values()) or "none"))
    cmds = st.get("commands") or {}
    if cmds:
        allowed = ", ".join(cmds.get("allowed_modes") or [])
        lines.append(
            "  commands: " + (f"enabled (modes {allowed})" if cmds.get("enabled") else "disabled")
        )
    if st.get("last_error"):
        lines.append(f"  last error: {st['last_error']}")
    return "\n".join(lines)


def format_result(target: str, description: str, result: CommandResult) -> str:
    """One line: what was asked, the outcome and why."""
    words = {
        "applied": "applied",
        "not_applied": "REFUSED",
        "rejected": "REFUSED",
        "accepted": "accepted (not applied yet)",
        "not_delivered": "NOT DELIVERED",
        "no_answer": "NO ANSWER",
    }
    return f"{target}: {description}: {words[result.outcome]}: {result.reason} (id {result.id})"


def format_event(event: Mapping[str, Any]) -> str:
    """One line per event: time, site/loop, severity, kind, message (control chars escaped)."""
    t = event.get("time")
    try:
        stamp = (
            time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) + f".{int((t % 1) * 1000):03d}"
            if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t)
            else "-"
        )
    except (OverflowError, OSError, ValueError):
        stamp = "-"
    data = event.get("data")
    who = data.get("who") if isinstance(data, Mapping) else None
    tail = f"  [{who}]" if who else ""
    severity = str(event.get("severity", "?"))
    return printable(
        f"{stamp}  {event.get('site')}/{event.get('loop')}  #{event.get('seq')}  "
        f"{severity:7s} {event.get('kind')}: {event.get('message')}{tail}"
    )

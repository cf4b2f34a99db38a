"""What a loop publishes: the cycle part of a telemetry record and the state snapshot."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from apc_gateway.telemetry.base import CycleRecord

if TYPE_CHECKING:
    from .loop import ControlLoop

__all__ = ["snapshot", "telemetry_record"]


def _num(v: float | None) -> float | None:
    if v is None:
        return None
    x = float(v)
    return x if math.isfinite(x) else None


def telemetry_record(loop: ControlLoop, have_reading: bool) -> CycleRecord:
    """The cycle part of an ``apc-gateway/telemetry/1`` record (the sink stamps the rest).

    Built directly as plain JSON values (a :class:`CycleRecord`), so the sink encodes it
    without validating it again.

    Parameters
    ----------
    loop : ControlLoop
    have_reading : bool
        False when the cycle's read failed (every quality is then BAD).
    """
    st = loop.status
    ctrl = loop.controller
    outputs = loop.plan.outputs
    if ctrl is not None:  # not ctrl.diagnostics: that snapshot is too dear for every cycle
        error, trace_p, resets = ctrl.health()
        errors = {k: _num(v) for k, v in zip(outputs, error.tolist(), strict=True)}
    else:
        trace_p, resets, errors = None, 0, {}
    return CycleRecord(
        time=loop.clock.wall(),
        cycle=st.cycles,
        mode=st.mode.name,
        y={k: _num(v) for k, v in st.y.items()},
        ysp={k: _num(v) for k, v in st.ysp.items()},
        u={k: _num(v) for k, v in st.u.items()},
        quality=dict(st.quality) if have_reading else dict.fromkeys(outputs, "BAD"),
        prediction_error=errors,
        trace_p=_num(trace_p),
        resets=resets,
        latency_ms=max(0.0, float(st.latency_ms)),
        overruns=int(st.overruns),
        noise_std=(
            {k: _num(v) for k, v in zip(outputs, ctrl.noise_std.tolist(), strict=True)}
            if ctrl is not None
            else {}
        ),
    )


def _limits(loop: ControlLoop) -> dict[str, Any]:
    """Units and limits of the loop's signals (from its loop file)."""
    cfg = loop.config
    return {
        "outputs": {
            o.name: {
                "unit": o.unit,
                "range": list(o.range),
                "setpoint_range": list(o.setpoint_range or o.range),
                "max_rate": o.max_rate,
            }
            for o in cfg.outputs
        },
        "inputs": {
            i.name: {
                "unit": i.unit,
                "range": list(i.range),
                "rate_max": i.rate_max,
                "safe": i.safe,
            }
            for i in cfg.inputs
        },
    }


def snapshot(loop: ControlLoop) -> dict[str, Any]:
    """Current state and model of a loop (the answer of the state query)."""
    st = loop.status
    out: dict[str, Any] = {
        "loop": loop.name,
        "site": loop.config.site,
        "mode": st.mode.name,
        "cycles": st.cycles,
        "good_cycles": st.good_cycles,
        "comm_ok": st.comm_ok,
        "overruns": st.overruns,
        "missed": st.missed,
        "jitter_ms": st.jitter_ms,
        "latency_ms": st.latency_ms,
        "telemetry_dropped": loop.sink.dropped,
        "last_error": st.last_error,
        "faults": {k: v[0] for k, v in loop.faults.active.items()},
        "latched": dict(st.latched),
        "setpoints_requested": loop.setpoints.as_dict(),
        "limits": loop.limits.as_dict(),
        "clamped": dict(zip(loop.plan.outputs, loop.limits.clamped.tolist(), strict=True)),
        "prediction_band": dict(
            zip(loop.plan.outputs, loop.measurements.band.scale.tolist(), strict=True)
        ),
        "y": dict(st.y),
        "ysp": dict(st.ysp),
        "u": dict(st.u),
        "quality": dict(st.quality),
        "inputs_good": st.inputs_good,
        "period_s": loop.config.period_s,
        "speed": loop.speed,
        "commands": {
            "enabled": loop.commands is not None,
            "allowed_modes": list(loop.config.telemetry.commands.allowed_modes),
        },
        "signals": _limits(loop),
    }
    if loop.controller is not None:
        model = loop.controller.model
        out["diagnostics"] = loop.controller.diagnostics.as_dict()
        out["model"] = {
            "A": model.A.tolist(),
            "B": model.B.tolist(),
            "offset": loop.controller.offset,
        }
    return out

"""Risk analysis of valid loop files: what is legal but risky, as warnings.

``apc-gateway check`` prints the warnings to stderr and still exits 0; ``run`` logs them at
start, with the wall period of its ``--speed``. Each line names the file, the key and why::

    configs/tank.toml: warning: plant.timeout_s: 0.25 s is longer than the period ...

What cannot work at all is refused by the models themselves
(:mod:`apc_gateway.config.invariants`); what cannot work in its place (beside the files
it names, with the other loop files of a service) by :mod:`apc_gateway.config.placement`,
whose :func:`errors_for` and :func:`conflicts` this module re-exports.
"""

from __future__ import annotations

import math
import re
from pathlib import Path, PurePath

import numpy as np

from apc_gateway.control import ControlError, LawStatus

from .invariants import _an, exposed_endpoints, parameter_count, prior_analysis
from .models import LoopConfig, Register
from .placement import conflicts, errors_for

__all__ = ["conflicts", "errors_for", "notes_for", "warnings_for"]  # 2 from .placement

_MIN_STEPS = 100  # an integer register should resolve a range in at least this many steps
_INTEGER_TYPES = ("int16", "uint16", "int32", "uint32")


def _timing(cfg: LoopConfig, speed: float) -> list[str]:
    wall = cfg.period_s / speed
    at = f" at --speed {speed:g}" if speed != 1 else ""
    out: list[str] = []
    if wall < 0.01:
        out.append(
            f"period_s: {cfg.period_s:g} s{at} is a wall period of {wall * 1e3:.3g} ms: a "
            "fieldbus round trip and the controller step take about a millisecond; expect "
            "overruns (skipped cycles)"
        )
    p = cfg.plant
    if p.timeout_s > wall:
        out.append(
            f"plant.timeout_s: {p.timeout_s:g} s is longer than the period ({wall:.4g} s{at}): "
            "one late reply overruns the cycle and the next cycles are skipped"
        )
    if p.reconnect_initial_s < 0.01:
        out.append(
            f"plant.reconnect_initial_s: {p.reconnect_initial_s:g} s between connection "
            "attempts floods a PLC that is restarting"
        )
    if p.reconnect_max_s > 300:
        out.append(
            f"plant.reconnect_max_s: after an outage the gateway may wait up to "
            f"{p.reconnect_max_s:g} s before it tries to reconnect"
        )
    m = cfg.mode
    if m.bad_cycles_to_hold * cfg.period_s > 60:
        out.append(
            f"mode.bad_cycles_to_hold: {m.bad_cycles_to_hold} cycles of bad measurements "
            f"({m.bad_cycles_to_hold * cfg.period_s:g} s) pass before AUTO goes to HOLD; "
            "meanwhile the plant runs on the last output"
        )
    if m.bumpless_cycles * cfg.period_s > 600:
        out.append(
            f"mode.bumpless_cycles: the bumpless transfer lasts "
            f"{m.bumpless_cycles * cfg.period_s:g} s: AUTO acts fully only after that"
        )
    per = cfg.persistence
    if per.path is not None:
        every = per.every_cycles * cfg.period_s
        if every > 86400:
            out.append(
                f"persistence.every_cycles: a state every {every / 3600:.3g} h: a crash "
                "loses that much adaptation"
            )
        if per.every_cycles * wall < 0.1:
            out.append(
                f"persistence.every_cycles: {1.0 / (per.every_cycles * wall):.3g} saves "
                f"(write and fsync) a second{at} wear the disk and load the machine"
            )
    return out


def _resolution(reg: Register, lo: float, hi: float, where: str) -> str | None:
    if reg.type not in _INTEGER_TYPES:
        return None
    steps = (hi - lo) / abs(reg.scale)
    if steps >= _MIN_STEPS:
        return None
    return (
        f"{where}: {_an(reg.type)} with scale {reg.scale:g} resolves [{lo:g}, {hi:g}] in only "
        f"{steps:.3g} steps of {abs(reg.scale):g}"
    )


def _signals(cfg: LoopConfig) -> list[str]:
    out: list[str] = []
    modbus = cfg.plant.protocol == "modbus"
    for i, o in enumerate(cfg.outputs):
        lo, hi = o.range
        if modbus and o.modbus is not None:
            out.append(_resolution(o.modbus, lo, hi, f"outputs[{i}].modbus") or "")
        if modbus and o.setpoint_modbus is not None:
            slo, shi = o.setpoint_range or o.range
            out.append(_resolution(o.setpoint_modbus, slo, shi, f"outputs[{i}].setpoint_modbus"))
        out += _sensor_checks(cfg, i)
        if o.max_rate is not None and o.max_rate * cfg.period_s < 1e-3 * (hi - lo):
            step = o.max_rate * cfg.period_s
            out.append(
                f"outputs[{i}].max_rate: {o.name} may move only {step:.3g} per cycle "
                f"({100 * step / (hi - lo):.2g} % of its range): ordinary noise reads as a "
                "bad measurement"
            )
    for i, inp in enumerate(cfg.inputs):
        lo, hi = inp.range
        if modbus and inp.modbus is not None:
            out.append(
                (_resolution(inp.modbus, lo, hi, f"inputs[{i}].modbus") or "")
                + (": the command moves in jumps" if inp.modbus.type in _INTEGER_TYPES else "")
            )
        if inp.shutdown is not None:
            out.append(
                f"inputs[{i}].shutdown: every stop of the service (a restart, an update) "
                f"writes {inp.name} = {inp.shutdown:g} when the loop was in AUTO or HOLD; "
                "leave it out to hand the output back as it is"
            )
        if inp.rate_max is not None and (hi - lo) / inp.rate_max > 3600:
            out.append(
                f"inputs[{i}].rate_max: crossing the range [{lo:g}, {hi:g}] takes "
                f"{(hi - lo) / inp.rate_max:.3g} s: the loop can hardly move {inp.name}"
            )
    if modbus:
        from .models import _registers  # the registers of the file with their key paths

        for where, reg in _registers(cfg):
            if reg.word_order is not None and reg.width == 1:
                out.append(f"{where}.word_order: ignored for a 16-bit {reg.type}")
        if cfg.plant.device_id == 0:  # type: ignore[union-attr]
            out.append(
                "plant.device_id: 0 is the broadcast address behind a Modbus gateway: "
                "a serial device never answers it"
            )
    has_mode = (cfg.mode.modbus if modbus else cfg.mode.node) is not None
    hb = cfg.heartbeat
    if hb is None or (hb.modbus if modbus else hb.node) is None:
        out.append(
            "heartbeat: none: the PLC cannot tell that the gateway stopped and keeps its "
            "last command"
        )
    if not has_mode and not cfg.telemetry.commands.enabled:
        out.append(
            f"mode: no mode register and no commands: no operator can request AUTO; the "
            f"loop stays in {cfg.mode.initial}"
        )
    if cfg.mode.on_stop == "keep" and has_mode:
        out.append(
            "mode.on_stop: keep leaves the mode register at the last mode (AUTO) after a "
            "stop: the PLC's heartbeat watchdog is then its only guard"
        )
    if cfg.mode.initial == "HOLD":
        safe = ", ".join(f"{i.name} = {i.safe:g}" for i in cfg.inputs)
        out.append(
            f"mode.initial: HOLD writes the safe outputs ({safe}) at every start: there is "
            "no last output yet"
        )
    r, s = len(cfg.outputs), len(cfg.inputs)
    if r > s:
        out.append(
            f"outputs: {r} outputs and {s} inputs: not every setpoint can be reached; the "
            "law makes a least-squares compromise"
        )
    return [line for line in out if line and not line.startswith(":")]


def _sensor_checks(cfg: LoopConfig, i: int) -> list[str]:
    """The frozen and model checks of ``outputs[i]``: off, or set to trip on a healthy plant."""
    o, out = cfg.outputs[i], []
    span = o.range[1] - o.range[0]
    if o.frozen_after_s is not None and o.frozen_after_s < 60:
        out.append(
            f"outputs[{i}].frozen_after_s: {o.frozen_after_s:g} s: a steady, filtered or "
            "quantised sensor reads constant for longer; the loop would call it frozen"
        )
    if o.frozen_motion is not None and o.frozen_motion < 0.001:
        out.append(
            f"outputs[{i}].frozen_motion: {o.frozen_motion:g} of the range: a predicted move "
            "this small may not change a quantised reading at all; the loop would call it "
            "frozen"
        )
    if o.frozen_motion is None and o.frozen_after_s is None:
        out.append(
            f"outputs[{i}].frozen_motion: off and no frozen_after_s: a transmitter stuck at "
            "an in-range value is never caught"
        )
    if not o.model_check:
        out.append(
            f"outputs[{i}].model_check: off: a sensor that fails to a plausible value is "
            "only caught by its rate limit"
        )
    elif o.model_check_floor is not None and o.model_check_floor >= span:
        out.append(
            f"outputs[{i}].model_check_floor: {o.model_check_floor:g} is not below the range "
            "span: the model check never triggers"
        )
    return out


def _controller(cfg: LoopConfig) -> list[str]:
    c, a = cfg.controller, cfg.controller.adaptation
    out: list[str] = []
    if c.prior is None:
        out.append(
            "controller.prior: none yet: 'apc-gateway run' refuses the loop until "
            "'apc-gateway steptest' and 'apc-gateway identify --write' give it one "
            "(docs/commissioning.md)"
        )
    try:
        rho, _, status, rcond = prior_analysis(cfg)
    except (ControlError, np.linalg.LinAlgError):
        rho, status, rcond = 0.0, LawStatus.OK, 1.0  # refused by the models already
    if rho > 1.01:  # rounded coefficients put an integrator's pole near 1
        of = " of the increments" if c.offset == "delta" else ""
        out.append(
            f"controller.prior: the model{of} is unstable (largest pole |z| = {rho:.4g}): "
            "check the identification"
        )
    if status is LawStatus.SINGULAR and a.enabled:
        out.append(
            "controller.prior.B: the model has no gain within the horizon (H is singular): "
            "no control action until the adaptation has learnt one"
        )
    elif status is LawStatus.ILL_CONDITIONED:
        out.append(
            f"controller.prior: H is ill-conditioned (rcond {rcond:.3g} < rcond_min "
            f"{c.rcond_min:g}): the law damps its weakest direction"
        )
    drivers = c.driver if isinstance(c.driver, list) else [c.driver]
    for k, d in enumerate(drivers):
        key = f"controller.driver[{k}]" if isinstance(c.driver, list) else "controller.driver"
        if d.tau_s < cfg.period_s:
            out.append(
                f"{key}.tau_s: {d.tau_s:g} s is shorter than the period {cfg.period_s:g} s: "
                "the law asks for the setpoint at once, its most aggressive moves"
            )
        if d.kind == "second_order" and d.zeta < 0.5:
            overshoot = 100 * math.exp(-math.pi * d.zeta / math.sqrt(1 - d.zeta**2))
            out.append(f"{key}.zeta: {d.zeta:g}: the reference overshoots {overshoot:.3g} %")
        if d.kind == "first_order" and "zeta" in d.model_fields_set:
            out.append(f"{key}.zeta: ignored by a first_order driver")
    if c.rcond_min > 0.1:
        out.append(
            f"controller.rcond_min: {c.rcond_min:g}: the law damps any H that is not "
            "nearly perfectly conditioned"
        )
    if not a.enabled:
        if c.offset == "bias":
            out.append(
                "controller.offset: bias needs adaptation to estimate the offset; with "
                "adaptation off the loop settles with a steady-state error"
            )
        ignored = sorted(a.model_fields_set - {"enabled"})
        if ignored:
            out.append(f"controller.adaptation: enabled = false ignores {', '.join(ignored)}")
        return out
    d = parameter_count(cfg)
    if a.forgetting < 0.95 and 1.0 / (1.0 - a.forgetting) >= d:
        out.append(
            f"controller.adaptation.forgetting: {a.forgetting:g} remembers about "
            f"{1.0 / (1.0 - a.forgetting):.3g} samples: noise moves the model (0.98-0.995 "
            "is usual)"
        )
    r = len(cfg.outputs)
    spans = np.array([o.range[1] - o.range[0] for o in cfg.outputs])
    dead = np.broadcast_to(np.asarray(a.dead_zone, dtype=float), (r,))
    if a.reset_threshold is not None:
        thr = np.broadcast_to(np.asarray(a.reset_threshold, dtype=float), (r,))
        if (thr <= dead).any():
            out.append(
                f"controller.adaptation.reset_threshold: not above dead_zone {a.dead_zone:g}: "
                "every error the model could learn from resets the covariance instead, "
                f"once every {a.reset_holdoff + 1} samples"
            )
        elif (thr >= spans).all():
            out.append(
                "controller.adaptation.reset_threshold: not below the measurement ranges: "
                "it never triggers a covariance reset"
            )
    if (dead >= spans).all() and a.dead_zone > 0:
        out.append(
            f"controller.adaptation.dead_zone: {a.dead_zone:g} covers the whole measurement "
            "range: the model never adapts"
        )
    if a.trace_max is not None and a.trace_max < a.p0 * d:
        out.append(
            f"controller.adaptation.trace_max: {a.trace_max:g} is below trace(P0) = p0 x "
            f"{d} = {a.p0 * d:g}: the bound engages at every covariance reset"
        )
    return out


def _network(cfg: LoopConfig) -> list[str]:
    t, out = cfg.telemetry, []
    exposed = exposed_endpoints(cfg)
    if t.enabled and exposed and t.config_file is None:
        out.append(
            f"telemetry: {', '.join(exposed)} publishes the loop's values unencrypted and "
            "unauthenticated beyond this machine (give a telemetry.config_file with TLS)"
        )
    if t.commands.enabled and not t.enabled:
        out.append("telemetry.commands.enabled: telemetry is off, so no command can arrive")
    modes = set(t.commands.allowed_modes)
    if t.commands.enabled and modes & {"AUTO", "MANUAL"} and not modes & {"HOLD", "MONITOR"}:
        out.append(
            "telemetry.commands.allowed_modes: an operator may start AUTO or MANUAL by "
            "command but cannot stop it (allow HOLD or MONITOR)"
        )
    p = cfg.plant
    if p.protocol == "opcua" and p.security is None:  # type: ignore[union-attr]
        host = re.sub(r"^opc\.tcp://([^/:]+|\[[^\]]+\]).*$", r"\1", p.endpoint)  # type: ignore[union-attr]
        if host.strip("[]") not in ("127.0.0.1", "localhost", "::1"):
            out.append(
                f"plant.security: none: anyone on the path to {host} can read and write "
                "the plant's values (OPC UA without signing or encryption)"
            )
    return out


def _persistence(cfg: LoopConfig) -> list[str]:
    p = cfg.persistence.path
    if p is None:
        return []
    path = PurePath(p)
    if path.is_absolute() or ".." in path.parts:
        return [
            f"persistence.path: {p[:60]!r} is outside the loop file's directory; the "
            f"gateway replaces that file every {cfg.persistence.every_cycles} cycles "
            "(with --state-dir only its name is used)"
        ]
    return []


def _holding_reads(cfg: LoopConfig) -> list[tuple[str, Register]]:
    """The loop's reads in holding registers: (name, register)."""
    regs: list[tuple[str, Register | None]] = []
    for o in cfg.outputs:
        regs += [(o.name, o.modbus), (f"{o.name} setpoint", o.setpoint_modbus)]
    for i in cfg.inputs:
        regs += [(i.name, i.modbus), (f"{i.name} applied", i.applied_modbus)]
    regs.append(("mode", cfg.mode.modbus))
    if cfg.ack is not None:
        regs.append(("ack", cfg.ack.modbus))
    return [(n, r) for n, r in regs if r is not None and r.table == "holding"]


def _write_read(cfg: LoopConfig) -> tuple[list[str], list[str]]:
    """(warnings, notes) of ``plant.write_read``."""
    p = cfg.plant
    if p.protocol != "modbus" or p.write_read != "fc23":  # type: ignore[union-attr]
        return [], []
    holding = _holding_reads(cfg)
    if not holding:
        return [
            "plant.write_read: 'fc23' but the loop reads no holding register: there is "
            "nothing to read in the write's request (separate requests are sent)"
        ], []
    notes = [
        "plant.write_read: 'fc23': each cycle's holding-register write goes out as one "
        "Read/Write Multiple Registers request (function 23) that also reads the holding "
        "block; the next cycle takes that block from it instead of reading it again (one "
        "request less per cycle). Its values (setpoints, mode requests, acknowledgements) "
        "are then those right after the previous cycle's write: an HMI change is seen one "
        "period later. A PLC without function 23 answers ILLEGAL_FUNCTION and gets "
        "separate requests from then on (logged once)"
    ]
    measured = [
        n for n, r in holding if n in {o.name for o in cfg.outputs} or n.endswith(" applied")
    ]
    if measured:
        notes.append(
            f"plant.write_read: the measurements {', '.join(measured)} are holding registers "
            "read by function 23 right after the previous cycle's write: one request per "
            "cycle, but the controller sees values one period old (a period of dead time; "
            "see docs/performance.md)"
        )
    return [], notes


def notes_for(cfg: LoopConfig, *, path: str | Path | None = None) -> list[str]:
    """What some settings do, for ``apc-gateway check`` (not risks: no warning).

    Returns
    -------
    list of str
        ``"[path: ]note: key.path: what"`` lines.
    """
    prefix = f"{path}: " if path is not None else ""
    return [f"{prefix}note: {line}" for line in _write_read(cfg)[1]]


def warnings_for(
    cfg: LoopConfig, *, path: str | Path | None = None, speed: float = 1.0
) -> list[str]:
    """Legal but risky settings of a loop file.

    Parameters
    ----------
    cfg : LoopConfig
        A valid loop file.
    path : str or Path, optional
        Its file name, put at the front of each line.
    speed : float
        Plant seconds per wall second (``run --speed``): timing is judged on the wall
        period ``period_s / speed``.

    Returns
    -------
    list of str
        ``"[path: ]warning: key.path: why"`` lines.
    """
    lines = (
        _timing(cfg, speed) + _signals(cfg) + _controller(cfg) + _network(cfg) + _persistence(cfg)
    )
    lines += _write_read(cfg)[0]
    prefix = f"{path}: " if path is not None else ""
    return [f"{prefix}warning: {line}" for line in lines]

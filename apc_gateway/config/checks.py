"""Risk analysis of valid loop files: warnings, and errors that need more than one file.

Warnings are for what is legal but risky; the errors here need the loop file's location or
the other loop files of a service.

``apc-gateway check`` prints the warnings to stderr and still exits 0; ``run`` logs them at
start, with the wall period of its ``--speed``. Each line names the file, the key and why::

    configs/tank.toml: warning: plant.timeout_s: 0.25 s is longer than the period ...

What cannot work at all is refused by the models themselves
(:mod:`apc_gateway.config.invariants`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path, PurePath

import numpy as np

from apc_gateway.control import ControlError, LawStatus

from .invariants import _an, exposed_endpoints, parameter_count, prior_analysis
from .models import LoopConfig, Register

__all__ = ["conflicts", "errors_for", "warnings_for"]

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


def _controller(cfg: LoopConfig) -> list[str]:
    c, a = cfg.controller, cfg.controller.adaptation
    out: list[str] = []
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
    prefix = f"{path}: " if path is not None else ""
    return [f"{prefix}warning: {line}" for line in lines]


def _has_access_control(text: str) -> bool:
    """Whether a Zenoh JSON5 configuration turns on access control or mutual TLS."""
    body = re.sub(r"//[^\n]*|/\*.*?\*/", "", text, flags=re.DOTALL)
    if re.search(r"enable_mtls\s*:\s*true", body):
        return True
    m = re.search(r"access_control\s*:\s*\{", body)
    if m is None:
        return False
    depth, i = 1, m.end()
    while i < len(body) and depth:
        depth += {"{": 1, "}": -1}.get(body[i], 0)
        i += 1
    section = body[m.end() : i]
    return re.search(r"(?<![\w])enabled\s*:\s*true", section) is not None


def errors_for(cfg: LoopConfig, *, path: str | Path) -> list[str]:
    """Problems that need the loop file's location: files it names, its own path.

    Parameters
    ----------
    cfg : LoopConfig
    path : str or Path
        The loop file (relative files in it are resolved against its directory).

    Returns
    -------
    list of str
        ``"path: key.path: why"`` lines; any line means the file cannot run.
    """
    p = Path(path)
    out: list[str] = []
    state = cfg.persistence.path
    if state is not None:
        target = Path(state) if Path(state).is_absolute() else p.parent / state
        if target.resolve() == p.resolve():
            out.append(
                f"{p}: persistence.path: is the loop file itself: the first save would "
                "overwrite it with the controller state"
            )
    t = cfg.telemetry
    if t.enabled and t.commands.enabled and t.config_file is not None and exposed_endpoints(cfg):
        file = Path(t.config_file)
        file = file if file.is_absolute() else p.parent / file
        try:
            text = file.read_text(encoding="utf-8", errors="replace")[: 1 << 20]
        except OSError:
            text = None  # the session will not open: run reports it
        if text is not None and not _has_access_control(text):
            out.append(
                f"{p}: telemetry.config_file: {str(file)[:80]} turns on neither "
                "access_control nor enable_mtls, and commands are enabled on "
                f"{', '.join(exposed_endpoints(cfg))}: anyone who reaches them could "
                "command the loop"
            )
    return out


def _written(cfg: LoopConfig) -> list[tuple[str, tuple]]:
    """(key path, location) of everything a loop writes: registers or node ids."""
    out: list[tuple[str, tuple]] = []
    if cfg.plant.protocol == "modbus":
        p = cfg.plant
        plc = ("modbus", p.host, p.port, p.device_id)  # type: ignore[union-attr]
        regs = [(f"inputs[{i}].modbus", x.modbus) for i, x in enumerate(cfg.inputs)]
        regs += [
            (f"outputs[{i}].setpoint_modbus", o.setpoint_modbus) for i, o in enumerate(cfg.outputs)
        ]
        regs += [("mode.modbus", cfg.mode.modbus)]
        regs += [("heartbeat.modbus", cfg.heartbeat.modbus if cfg.heartbeat else None)]
        for where, reg in regs:
            if reg is not None:
                for a in range(reg.address, reg.address + reg.width):
                    out.append((where, (*plc, reg.table, a)))
        return out
    plc = ("opcua", cfg.plant.endpoint)  # type: ignore[union-attr]
    nodes = [(f"inputs[{i}].node", x.node) for i, x in enumerate(cfg.inputs)]
    nodes += [(f"outputs[{i}].setpoint_node", o.setpoint_node) for i, o in enumerate(cfg.outputs)]
    nodes += [
        ("mode.node", cfg.mode.node),
        ("heartbeat.node", cfg.heartbeat.node if cfg.heartbeat else None),
    ]
    return [(where, (*plc, node)) for where, node in nodes if node is not None]


def conflicts(loops: Sequence[tuple[LoopConfig, Path]]) -> list[str]:
    """Problems between the loop files of one service (``run A.toml B.toml``).

    Two loops must not write the same PLC register or node, keep their state in the same
    file, or listen on the same Zenoh endpoint with different session settings.

    Parameters
    ----------
    loops : sequence of (LoopConfig, Path)

    Returns
    -------
    list of str
        ``"path: key.path: why"`` lines.
    """
    out: list[str] = []
    writers: dict[tuple, tuple[str, str, Path]] = {}
    states: dict[str, tuple[str, Path]] = {}
    listeners: dict[str, tuple[tuple, str, Path]] = {}
    for cfg, path in loops:
        reported: set[str] = set()
        for where, loc in _written(cfg):
            other = writers.get(loc)
            if other is not None and other[0] != cfg.name and where not in reported:
                reported.add(where)
                out.append(
                    f"{path}: {where}: loop {other[0]!r} ({other[2]}) writes it too "
                    f"({other[1]}): two loops would fight over one output"
                )
            writers.setdefault(loc, (cfg.name, where, path))
        state = cfg.persistence.path
        name = PurePath(state).name if state is not None else f"{cfg.name}.json"
        if name in states and states[name][0] != cfg.name:
            out.append(
                f"{path}: persistence.path: loop {states[name][0]!r} ({states[name][1]}) keeps "
                f"its state in {name!r} too: each would load the other's and start cold"
            )
        states.setdefault(name, (cfg.name, path))
        t = cfg.telemetry
        if t.enabled:
            key = (
                cfg.site,
                t.mode,
                tuple(t.connect),
                tuple(t.listen),
                t.multicast_scouting,
                t.config_file,
            )
            for ep in t.listen:
                seen = listeners.get(ep)
                if seen is not None and seen[0] != key:
                    out.append(
                        f"{path}: telemetry.listen: {ep} is also the endpoint of loop "
                        f"{seen[1]!r} ({seen[2]}) with other session settings: the second "
                        "session cannot listen there"
                    )
                listeners.setdefault(ep, (key, cfg.name, path))
    return out

"""Errors that show only in a loop file's place: beside its files and the other loops.

:func:`errors_for` needs the loop file's location (its state file must not be itself; a
Zenoh file must turn on access control when commands reach beyond loopback);
:func:`conflicts` judges the loop files of one ``run`` together (no register, node, state
file or Zenoh listener shared in a way that cannot work).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path, PurePath

from .invariants import exposed_endpoints
from .models import LoopConfig

__all__ = ["conflicts", "errors_for"]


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
            (f"outputs[{i}].{key}", getattr(o, key))
            for i, o in enumerate(cfg.outputs)
            for key in ("setpoint_modbus", "low_limit_modbus", "high_limit_modbus")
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
    nodes += [
        (f"outputs[{i}].{key}", getattr(o, key))
        for i, o in enumerate(cfg.outputs)
        for key in ("setpoint_node", "low_limit_node", "high_limit_node")
    ]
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

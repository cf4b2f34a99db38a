"""The composition root of the gateway service: the one place that picks concrete classes.

It builds, for each loop file, a fieldbus adapter (Modbus TCP), a telemetry sink (Zenoh,
one session per distinct transport setting) and a :class:`~apc_gateway.runtime.ControlLoop`,
runs the loops concurrently, and shuts them all down on SIGTERM/SIGINT. A loop whose task
ends other than by a stop request (an exception of any class, or a return) is logged and
restarted with backoff, and says so in an event; it never stops the others.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from apc_gateway.config.models import LoopConfig, TelemetryConfig
from apc_gateway.fieldbus.base import FieldbusAdapter
from apc_gateway.runtime import ControlLoop, LoopStatus, SignalPlan
from apc_gateway.runtime.guard import ends_task
from apc_gateway.runtime.plan import (
    ACK,
    HEARTBEAT,
    MODE,
    PLANT_TIME,
    applied_signal,
    limit_signal,
    setpoint_signal,
)
from apc_gateway.telemetry.base import NullSink, TelemetrySink

__all__ = [
    "SOURCE_TREE_MARKERS",
    "LoopSpec",
    "build_adapter",
    "build_sinks",
    "default_state_dir",
    "run_service",
    "source_tree_of",
    "state_path_for",
]

_log = logging.getLogger(__name__)

_RESTART_DELAY_S = 1.0
"""First pause (wall s) before a failed loop is restarted; it doubles on each failure."""
_RESTART_MAX_S = 60.0
"""Longest pause between restarts (wall s)."""
_HEALTHY_S = 60.0
"""A loop that ran this long (wall s) before failing restarts after the first pause again."""


@dataclass(frozen=True)
class LoopSpec:
    """A validated loop file and where it came from."""

    config: LoopConfig
    path: Path


def _locations(cfg: LoopConfig, kind: str) -> dict[str, Any]:
    """Signal name -> where it lives: ``kind`` "modbus" (a Register) or "node" (a node id).

    The config's keys are ``modbus``/``setpoint_modbus``/``applied_modbus`` and
    ``node``/``setpoint_node``/``applied_node``; validation made sure the ones the
    protocol needs are present.
    """
    where: dict[str, Any] = {}
    for o in cfg.outputs:
        where[o.name] = getattr(o, kind)
        if getattr(o, f"setpoint_{kind}") is not None:
            where[setpoint_signal(o.name)] = getattr(o, f"setpoint_{kind}")
        for which, key in (("lo", f"low_limit_{kind}"), ("hi", f"high_limit_{kind}")):
            if getattr(o, key) is not None:
                where[limit_signal(o.name, which)] = getattr(o, key)
    for i in cfg.inputs:
        where[i.name] = getattr(i, kind)
        if getattr(i, f"applied_{kind}") is not None:
            where[applied_signal(i.name)] = getattr(i, f"applied_{kind}")
    if getattr(cfg.mode, kind) is not None:
        where[MODE] = getattr(cfg.mode, kind)
    if cfg.heartbeat is not None and getattr(cfg.heartbeat, kind) is not None:
        where[HEARTBEAT] = getattr(cfg.heartbeat, kind)
    if cfg.ack is not None and getattr(cfg.ack, kind) is not None:
        where[ACK] = getattr(cfg.ack, kind)
    plant_time = getattr(cfg.plant, f"time_{kind}", None)
    if plant_time is not None:
        where[PLANT_TIME] = plant_time
    return where


def build_adapter(
    cfg: LoopConfig,
    base_dir: Path = Path(),
    *,
    clock: Callable[[], float] = time.monotonic,
) -> FieldbusAdapter:
    """The fieldbus adapter of a loop file (reads and writes of its signal plan).

    ``base_dir`` resolves relative paths in the file (certificates, secret files): the
    loop file's directory. ``clock`` (monotonic, s) stamps the readings and times the
    reconnection backoff: give the loop's clock when the loop runs on an injected one.
    """
    plan = SignalPlan.from_config(cfg, plant_time=True)
    if cfg.plant.protocol == "modbus":
        from apc_gateway.fieldbus.modbus import ModbusAdapter, ModbusPoint, ModbusSettings

        where = _locations(cfg, "modbus")
        reads = [ModbusPoint(name, where[name]) for name in plan.reads]
        writes = [ModbusPoint(name, where[name]) for name in plan.writes]
        return ModbusAdapter(ModbusSettings.from_config(cfg.plant), reads, writes, clock=clock)
    if cfg.plant.protocol == "opcua":
        from apc_gateway.fieldbus.opcua import OpcUaAdapter, OpcUaPoint

        nodes = _locations(cfg, "node")
        return OpcUaAdapter(
            cfg.plant,
            [OpcUaPoint(name, nodes[name]) for name in plan.reads],
            [OpcUaPoint(name, nodes[name]) for name in plan.writes],
            base_dir=base_dir,
            clock=clock,
        )
    raise ValueError(f"{cfg.name}: unsupported protocol {cfg.plant.protocol!r}")


def _sink_key(site: str, t: TelemetryConfig, config_file: str | None) -> tuple[object, ...]:
    return (site, t.mode, tuple(t.connect), tuple(t.listen), t.multicast_scouting, config_file)


def _config_file(t: TelemetryConfig, base: Path) -> str | None:
    """The loop file's ``telemetry.config_file``, resolved against its directory."""
    if t.config_file is None:
        return None
    path = Path(t.config_file)
    return str(path if path.is_absolute() else base / path)


def build_sinks(
    configs: Sequence[LoopConfig], base_dirs: Sequence[Path] | None = None
) -> dict[str, TelemetrySink]:
    """One Zenoh session per distinct (site, transport) setting; loop name -> sink.

    ``base_dirs`` (one per config: the loop file's directory) resolves a relative
    ``telemetry.config_file``.

    Raises
    ------
    apc_gateway.telemetry.zenoh_sink.TelemetryError
        When a session cannot be opened (e.g. the listen port is taken).
    """
    sinks: dict[tuple[object, ...], TelemetrySink] = {}
    by_loop: dict[str, TelemetrySink] = {}
    dirs = list(base_dirs) if base_dirs is not None else [Path()] * len(configs)
    replay: dict[tuple[object, ...], tuple[int, int]] = {}  # the largest of the loops sharing it
    for cfg, base in zip(configs, dirs, strict=True):
        key = _sink_key(cfg.site, cfg.telemetry, _config_file(cfg.telemetry, base))
        t, e = replay.get(key, (0, 0))
        replay[key] = (max(t, cfg.telemetry.replay_telemetry), max(e, cfg.telemetry.replay_events))
    try:
        for cfg, base in zip(configs, dirs, strict=True):
            t = cfg.telemetry
            if not t.enabled:
                if t.commands.enabled:
                    _log.warning("%s: commands are enabled but telemetry is not", cfg.name)
                by_loop[cfg.name] = NullSink()
                continue
            config_file = _config_file(t, base)
            key = _sink_key(cfg.site, t, config_file)
            if key not in sinks:
                from apc_gateway.telemetry.zenoh_sink import ZenohSettings, ZenohSink

                # with a Zenoh config file its listeners stand unless the loop file sets some
                keep_file_listen = config_file is not None and "listen" not in t.model_fields_set
                settings = ZenohSettings(
                    mode=t.mode,
                    connect=tuple(t.connect),
                    listen=None if keep_file_listen else tuple(t.listen),
                    multicast_scouting=t.multicast_scouting,
                    site=cfg.site,
                    config_file=config_file,
                )
                sinks[key] = ZenohSink(
                    settings,
                    queue_size=t.queue_size,
                    replay_telemetry=replay[key][0],
                    replay_events=replay[key][1],
                )
            by_loop[cfg.name] = sinks[key]
    except BaseException:
        for sink in sinks.values():
            sink.close()
        raise
    return by_loop


SOURCE_TREE_MARKERS: tuple[str, ...] = (".git", "pyproject.toml")
"""A directory holding one of these is a source checkout (not a place for run-time state)."""


def default_state_dir() -> Path:
    """The default state directory, also the HMI's and the historian's.

    ``$STATE_DIRECTORY`` (systemd), else ``$XDG_STATE_HOME/apc-gateway``
    (``~/.local/state/apc-gateway``).
    """
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state)
    xdg = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(xdg) / "apc-gateway"


def source_tree_of(path: Path) -> Path | None:
    """The source checkout `path` lives in, or ``None``.

    A checkout is a parent directory holding one of :data:`SOURCE_TREE_MARKERS`.
    """
    for parent in Path(path).resolve().parents:
        if any((parent / marker).exists() for marker in SOURCE_TREE_MARKERS):
            return parent
    return None


def state_path_for(spec: LoopSpec, state_dir: Path | None) -> Path | None:
    """Where a loop's state lives.

    With `state_dir` (``--state-dir``): ``state_dir/<file name>`` (``<loop>.json`` without
    ``persistence.path``). Without it, an absolute ``persistence.path`` as written, and a
    relative one next to the loop file, unless the loop file lives in a source checkout
    (:func:`source_tree_of`): then under :func:`default_state_dir`, so that running
    ``apc-gateway run configs/quadtank-modbus.toml`` in a clone writes no state into it.
    No ``persistence.path`` and no `state_dir`: no persistence (``None``).
    """
    p = spec.config.persistence.path
    if p is None:
        return None if state_dir is None else state_dir / f"{spec.config.name}.json"
    path = Path(p)
    if state_dir is not None:
        return state_dir / path.name
    if path.is_absolute():
        return path
    tree = source_tree_of(spec.path)
    if tree is not None:
        outside = default_state_dir() / path.name
        _log.info(
            "%s: state in %s (the loop file is in the source tree %s; --state-dir to choose)",
            spec.config.name,
            outside,
            tree,
        )
        return outside
    return spec.path.parent / path


async def _supervise(
    loop_factory: Callable[[], ControlLoop],
    stop: asyncio.Event,
    *,
    first_delay_s: float = _RESTART_DELAY_S,
    max_delay_s: float = _RESTART_MAX_S,
) -> None:
    """Run a loop until ``stop``; restart it, with backoff, whenever it ends otherwise.

    A loop's task may end only on a stop request. An exception of any class (but
    interpreter exit and a genuine cancellation of this task) or a return without a stop
    request is logged, published as a ``loop_restart`` event by the next instance, and
    followed by a fresh loop after a pause that doubles from ``first_delay_s`` up to
    ``max_delay_s`` (and starts again from ``first_delay_s`` after a healthy minute).
    """
    delay = last_delay = first_delay_s
    note: str | None = None
    while not stop.is_set():
        loop = loop_factory()
        if note is not None:
            loop.event("loop_restart", "error", note, {"delay_s": last_delay})
        started = time.monotonic()
        try:
            await loop.run(stop)
        except BaseException as exc:
            if ends_task(exc):
                raise
            why = f"failed: {exc!r}"[:300]
            _log.error("%s: the loop %s", loop.name, why, exc_info=exc)
        else:
            if stop.is_set():
                return
            why = "ended without a stop request"
            _log.error("%s: the loop %s", loop.name, why)
        if time.monotonic() - started > _HEALTHY_S:
            delay = first_delay_s
        note, last_delay = f"the loop {why}; restarted after {delay:g} s", delay
        _log.warning("%s: restarting in %g s", loop.name, delay)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), delay)
        delay = min(2 * delay, max_delay_s)


async def run_service(
    specs: Sequence[LoopSpec],
    *,
    stop: asyncio.Event,
    speed: float = 1.0,
    state_dir: Path | None = None,
    telemetry: bool = True,
    on_cycle: Callable[[str, LoopStatus], None] | None = None,
    loops_out: list[ControlLoop] | None = None,
) -> None:
    """Run every loop until ``stop`` is set; each shuts down cleanly.

    Parameters
    ----------
    specs : sequence of LoopSpec
    stop : asyncio.Event
        Set it to stop (the CLI sets it on SIGTERM/SIGINT).
    speed : float
        Plant seconds per wall second (emulated plants at ``--speed``).
    state_dir : Path, optional
        Directory for the persisted states (e.g. systemd's StateDirectory).
    telemetry : bool
        ``False`` disables every sink.
    on_cycle : callable, optional
        ``on_cycle(loop_name, status)`` after every cycle of every loop.
    loops_out : list, optional
        Receives the :class:`ControlLoop` objects (tests, demo).
    """
    configs = [s.config for s in specs]
    sinks = (
        build_sinks(configs, [s.path.parent for s in specs])
        if telemetry
        else {c.name: NullSink() for c in configs}
    )
    try:
        tasks = []
        for index, spec in enumerate(specs):
            cfg = spec.config
            phase = index / len(specs)  # spread the loops' requests over the period

            def factory(
                spec: LoopSpec = spec, cfg: LoopConfig = cfg, phase: float = phase
            ) -> ControlLoop:
                callback = None if on_cycle is None else (lambda st, n=cfg.name: on_cycle(n, st))
                loop = ControlLoop(
                    cfg,
                    build_adapter(cfg, spec.path.parent),
                    sinks[cfg.name],
                    speed=speed,
                    state_path=state_path_for(spec, state_dir),
                    on_cycle=callback,
                    phase=phase,
                    check_speed=True,
                )
                if loops_out is not None:
                    loops_out.append(loop)
                return loop

            tasks.append(asyncio.create_task(_supervise(factory, stop), name=cfg.name))
        await asyncio.gather(*tasks)
    finally:
        for sink in {id(s): s for s in sinks.values()}.values():
            sink.close()


def install_stop_handlers(stop: asyncio.Event) -> None:
    """Set ``stop`` on SIGTERM and SIGINT (a second signal is ignored while stopping)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, _on_signal, sig, stop)


def _on_signal(sig: signal.Signals, stop: asyncio.Event) -> None:
    if not stop.is_set():
        _log.info("received %s: stopping", sig.name)
    stop.set()

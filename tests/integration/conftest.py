"""Real emulator + real gateway on 127.0.0.1 with free ports, at a raised speed.

Every server, session and task a test starts is stopped in a ``finally``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import tempfile
import threading
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from apc_gateway.app import LoopSpec, run_service
from apc_gateway.config import LoopConfig, load_loop_config
from apc_gateway.runtime import ControlLoop, LoopStatus
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.asynccontextmanager
async def emulator(
    plant: str = "quadtank",
    *,
    speed: float,
    port: int = 0,
    noise: float = 0.002,
    seed: int = 1,
    heartbeat_timeout: float = 2.0,
    runner: PlantRunner | None = None,
) -> AsyncIterator[PlantEmulator]:
    runner = runner or PlantRunner(
        make_plant(plant),
        speed=speed,
        noise_std=noise,
        seed=seed,
        heartbeat_timeout=heartbeat_timeout,
    )
    async with PlantEmulator(runner, modbus=("127.0.0.1", port)) as emu:
        yield emu


def loop_config(
    name: str, emu: PlantEmulator, *, zenoh_port: int | None = None, **updates: Any
) -> LoopConfig:
    """A shipped loop file pointed at ``emu``; ``updates`` replace top-level sections."""
    base = load_loop_config(CONFIGS / name)
    assert emu.modbus_address is not None
    host, port = emu.modbus_address
    plant = base.plant.model_copy(update={"host": host, "port": port, **updates.pop("plant", {})})
    telemetry = base.telemetry.model_copy(
        update={
            "enabled": zenoh_port is not None,
            "listen": [f"tcp/127.0.0.1:{zenoh_port or 1}"],
        }
    )
    return base.model_copy(update={"plant": plant, "telemetry": telemetry, **updates})


@dataclass
class Trace:
    """What the gateway did, cycle by cycle, with the plant time of each cycle."""

    t: list[float] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)
    status: list[dict[str, Any]] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)  # max |prediction error| per cycle

    def add(self, t: float, st: LoopStatus) -> None:
        self.t.append(t)
        self.wall.append(asyncio.get_running_loop().time())
        self.status.append(
            {
                "mode": st.mode.name,
                "y": dict(st.y),
                "ysp": dict(st.ysp),
                "u": dict(st.u),
                "comm_ok": st.comm_ok,
                "good": st.inputs_good,
                "quality": dict(st.quality),
                "cycles": st.cycles,
            }
        )


@dataclass
class Gateway:
    """A running gateway (``run_service``) for one loop."""

    task: asyncio.Task[None]
    stop: asyncio.Event
    loops: list[ControlLoop]
    trace: Trace

    @property
    def loop(self) -> ControlLoop:
        return self.loops[-1]


@contextlib.asynccontextmanager
async def gateway(
    cfg: LoopConfig,
    *,
    speed: float,
    clock_source: Callable[[], float],
    state_dir: Path | None = None,
    path: Path = CONFIGS / "test.toml",
) -> AsyncIterator[Gateway]:
    stop = asyncio.Event()
    loops: list[ControlLoop] = []
    trace = Trace()
    scratch = None
    if state_dir is None:  # never write state next to the shipped configs
        scratch = tempfile.TemporaryDirectory(prefix="apc-state-")
        state_dir = Path(scratch.name)

    def on_cycle(_: str, st: LoopStatus) -> None:
        trace.add(clock_source(), st)
        ctrl = loops[-1].controller if loops else None
        trace.errors.append(
            float(abs(ctrl.estimator.last_error).max()) if ctrl is not None else math.nan
        )

    task = asyncio.create_task(
        run_service(
            [LoopSpec(cfg, path)],
            stop=stop,
            speed=speed,
            state_dir=state_dir,
            telemetry=cfg.telemetry.enabled,
            on_cycle=on_cycle,
            loops_out=loops,
        )
    )
    gw = Gateway(task, stop, loops, trace)
    try:
        yield gw
    finally:
        stop.set()
        try:
            await asyncio.wait_for(task, timeout=10)
        finally:
            if scratch is not None:
                scratch.cleanup()


async def until(
    predicate: Callable[[], bool],
    timeout: float,
    what: str,
    show: Callable[[], object] | None = None,
) -> None:
    """Wait (real time: the plant is a real-time server) for a condition.

    ``show`` gives what the failure message should include (e.g. the active faults).
    """
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            extra = f": {show()!r}" if show is not None else ""
            raise AssertionError(f"timed out after {timeout} s waiting for {what}{extra}")
        await asyncio.sleep(0.005)


def plant_time(emu: PlantEmulator) -> float:
    return float(emu.runner.read("plant_time"))


class Subscriber:
    """A real zenoh client session subscribed to a key expression (JSON payloads)."""

    def __init__(self, port: int, key: str) -> None:
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        config.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(config)
        self.lock = threading.Lock()
        self.records: list[dict[str, Any]] = []
        self.keys: list[str] = []
        self.sub = self.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))
            self.records.append(json.loads(sample.payload.to_string()))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()
        self.session.close()


@pytest.fixture
def subscribers() -> Any:
    opened: list[Subscriber] = []

    def _open(port: int, key: str) -> Subscriber:
        s = Subscriber(port, key)
        opened.append(s)
        return s

    try:
        yield _open
    finally:
        for s in opened:
            s.close()


def finite(values: dict[str, float]) -> bool:
    return all(v is not None and math.isfinite(v) for v in values.values())

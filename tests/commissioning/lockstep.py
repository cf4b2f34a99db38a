"""A real emulator (runner + Modbus TCP or OPC UA server) and a control loop on one clock.

The loop's clock jumps to each deadline and, before the loop reads, the plant is advanced
to exactly that time (``PlantRunner.tick(now)``): sampling is exact whatever the load of
the host, and the run takes as long as the CPU needs, not the plant time. Everything else
is real: the Modbus server, the adapter, the loop. ``at(t, fn)`` runs ``fn`` when the
plant reaches ``t`` (an operator writing a register).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

from apc_gateway.config import LoopConfig
from apc_gateway.runtime import ManualClock
from plant_emulators.servers.modbus_server import ModbusPlantServer
from plant_emulators.servers.opcua_server import OpcUaPlantServer
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import Plant


class LockstepClock(ManualClock):
    """The loop's clock; each jump first advances the plant to the new time."""

    def __init__(self, runner: PlantRunner) -> None:
        super().__init__(start=0.0)
        self.runner = runner
        self.events: list[tuple[float, Callable[[], Any]]] = []

    def at(self, t: float, fn: Callable[[], Any]) -> None:
        self.events.append((t, fn))
        self.events.sort(key=lambda e: e[0])

    async def sleep_until(self, deadline: float, stop: asyncio.Event | None = None) -> None:
        if deadline > self.time:
            self.time = deadline
        self.runner.tick(self.time)
        while self.events and self.events[0][0] <= self.time + 1e-9:
            _, fn = self.events.pop(0)
            fn()
        await asyncio.sleep(0)


@dataclass
class Lockstep:
    runner: PlantRunner
    server: ModbusPlantServer | OpcUaPlantServer
    clock: LockstepClock
    writes: list[dict[str, Any]] = field(default_factory=list)

    def config(self, base: LoopConfig, **updates: Any) -> LoopConfig:
        # The plant waits for the loop (virtual time does not pass during a request): a
        # generous real-time timeout, so a loaded host never turns into a bad cycle.
        if isinstance(self.server, OpcUaPlantServer):
            where = {"endpoint": self.server.endpoint}
        else:
            host, port = self.server.address
            where = {"host": host, "port": port}
        plant = base.plant.model_copy(update={**where, "timeout_s": 10.0})
        telemetry = base.telemetry.model_copy(update={"enabled": False})
        return base.model_copy(update={"plant": plant, "telemetry": telemetry, **updates})

    @property
    def t(self) -> float:
        return self.clock.time


@contextlib.asynccontextmanager
async def lockstep(
    plant: Plant, *, noise: float = 0.002, seed: int = 1, protocol: str = "modbus"
) -> AsyncIterator[Lockstep]:
    holder: dict[str, LockstepClock] = {}
    runner = PlantRunner(
        plant,
        speed=1.0,
        noise_std=noise,
        seed=seed,
        heartbeat_timeout=5.0,
        clock=lambda: holder["clock"].time if "clock" in holder else 0.0,
        max_catchup_steps=10**9,
    )
    clock = LockstepClock(runner)
    holder["clock"] = clock
    runner.start(0.0)
    server: ModbusPlantServer | OpcUaPlantServer
    if protocol == "opcua":
        server = OpcUaPlantServer(runner, f"opc.tcp://127.0.0.1:0/{plant.name}")
    else:
        server = ModbusPlantServer(runner, "127.0.0.1", 0)
    ls = Lockstep(runner, server, clock)
    original = runner.write_many

    def spy(values: Any) -> Any:
        ls.writes.append({"t": clock.time, **dict(values)})
        return original(values)

    runner.write_many = spy  # type: ignore[method-assign]
    await server.start()
    try:
        yield ls
    finally:
        await server.stop()

"""A complete plant emulator: one runner, its protocol servers and the control socket.

Example (in-process, as the integration tests use it)::

    runner = PlantRunner(make_plant("quadtank"), speed=20)
    async with PlantEmulator(runner, modbus=("127.0.0.1", 0)) as emu:
        host, port = emu.modbus_address
        emu.inject("nan:y1")
        ...
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from types import TracebackType
from typing import TYPE_CHECKING, Any

from .faults import Fault
from .modbus_server import ModbusPlantServer
from .plant_runner import PlantRunner

if TYPE_CHECKING:
    from .control_socket import ControlServer
    from .opcua_server import OpcUaPlantServer, OpcUaSecurity

__all__ = ["PlantEmulator"]

_log = logging.getLogger(__name__)


class PlantEmulator:
    """Run a `PlantRunner` behind Modbus TCP and/or OPC UA and a control socket.

    Parameters
    ----------
    runner : PlantRunner
    modbus : (str, int), optional
        Modbus TCP ``(host, port)``; port 0 picks a free port.
    device_id : int, optional
        Modbus unit id, 1-247.
    holding_mirror : bool, optional
        Modbus: also serve the measurements and applied commands in holding registers
        (one request per cycle with function 23; see ``ModbusPlantServer``).
    opcua : str, optional
        OPC UA endpoint ``opc.tcp://HOST:PORT/PATH``; port 0 picks a free port.
    opcua_security : OpcUaSecurity, optional
        Secure OPC UA mode (Basic256Sha256 SignAndEncrypt, user + password).
    control : (str, int), optional
        Control socket ``(host, port)``.
    """

    def __init__(
        self,
        runner: PlantRunner,
        *,
        modbus: tuple[str, int] | None = None,
        device_id: int = 1,
        holding_mirror: bool = False,
        opcua: str | None = None,
        opcua_security: OpcUaSecurity | None = None,
        control: tuple[str, int] | None = None,
    ) -> None:
        self.runner = runner
        self.modbus: ModbusPlantServer | None = None
        self.opcua: OpcUaPlantServer | None = None
        self.control: ControlServer | None = None
        if modbus is not None:
            self.modbus = ModbusPlantServer(
                runner, modbus[0], modbus[1], device_id=device_id, holding_mirror=holding_mirror
            )
        if opcua is not None:
            from .opcua_server import OpcUaPlantServer  # asyncua is slow to import

            self.opcua = OpcUaPlantServer(runner, opcua, security=opcua_security)
        if control is not None:
            from .control_socket import ControlServer

            self.control = ControlServer(runner, control[0], control[1])
        self._task: asyncio.Task[None] | None = None

    # --------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Start the servers, then the plant clock. On failure everything is stopped.

        Raises
        ------
        OSError
            A server cannot bind its address.
        """
        try:
            for server in (self.modbus, self.opcua, self.control):
                if server is not None:
                    await server.start()
        except BaseException:
            await self.stop()
            raise
        self.runner.start()
        self._task = asyncio.create_task(self.runner.run(), name=f"{self.runner.plant.name} clock")
        self._task.add_done_callback(self._clock_done)

    def _clock_done(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            _log.error("plant clock stopped: %r", task.exception(), exc_info=task.exception())

    async def stop(self) -> None:
        """Stop the clock and every server (idempotent)."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        for server in (self.control, self.opcua, self.modbus):
            if server is not None:
                try:
                    await server.stop()
                except Exception:  # keep stopping the others
                    _log.exception("stopping %r failed", server)

    async def __aenter__(self) -> PlantEmulator:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()

    # -------------------------------------------------------------- addresses
    @property
    def modbus_address(self) -> tuple[str, int] | None:
        """Bound Modbus ``(host, port)``."""
        return self.modbus.address if self.modbus else None

    @property
    def opcua_endpoint(self) -> str | None:
        """OPC UA endpoint URL with the real port."""
        return self.opcua.endpoint if self.opcua else None

    @property
    def control_address(self) -> tuple[str, int] | None:
        """Bound control socket ``(host, port)``."""
        return self.control.address if self.control else None

    def ready_line(self) -> str:
        """``ready plant=... modbus=HOST:PORT opcua=URL control=HOST:PORT`` (given parts)."""
        parts = [f"ready plant={self.runner.plant.name}"]
        if self.modbus_address:
            parts.append("modbus={}:{}".format(*self.modbus_address))
        if self.opcua_endpoint:
            parts.append(f"opcua={self.opcua_endpoint}")
        if self.control_address:
            parts.append("control={}:{}".format(*self.control_address))
        return " ".join(parts)

    # ------------------------------------------------------------- run time API
    def inject(self, fault: str | Fault) -> Fault:
        """Inject a fault (see `PlantRunner.inject`)."""
        return self.runner.inject(fault)

    def clear(self, selector: str = "all") -> list[Fault]:
        """Clear faults (see `PlantRunner.clear`)."""
        return self.runner.clear(selector)

    def drop_connections(self) -> None:
        """Close every client connection of every server."""
        self.runner.drop_connections()

    def set_flow_ratios(self, g1: float | None = None, g2: float | None = None) -> None:
        """Move the tank's valves online."""
        self.runner.set_flow_ratios(g1, g2)

    def status(self) -> dict[str, Any]:
        """Runner status plus the bound addresses."""
        return {
            **self.runner.status(),
            "modbus": "{}:{}".format(*self.modbus_address) if self.modbus_address else None,
            "opcua": self.opcua_endpoint,
            "control": "{}:{}".format(*self.control_address) if self.control_address else None,
        }

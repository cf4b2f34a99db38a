"""The real plant emulator (Modbus TCP + OPC UA) on its own event loop in a thread.

A server in another thread keeps answering while the test's event loop is blocked, which
is how a reply and a timeout are made to land in the same event-loop iteration on
purpose (a loaded machine does it by accident).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any, TypeVar

from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

__all__ = ["ThreadedEmulator"]

T = TypeVar("T")


class ThreadedEmulator:
    """A :class:`PlantEmulator` served from a thread of its own (127.0.0.1, free ports).

    Use as a context manager; :meth:`call` runs a function on the emulator's loop.
    """

    def __init__(self, *, modbus: bool = True, opcua: bool = True, speed: float = 1.0) -> None:
        self._modbus = modbus
        self._opcua = opcua
        self._speed = speed
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.emu: PlantEmulator | None = None

    def __enter__(self) -> ThreadedEmulator:
        self._thread = threading.Thread(target=self._main, name="emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError("the emulator thread did not start within 30 s")
        if self._error is not None:
            raise RuntimeError("the emulator did not start") from self._error
        return self

    def __exit__(self, *_: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(30)

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # reported to the starting thread
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        runner = PlantRunner(make_plant("quadtank"), speed=self._speed, heartbeat_timeout=0)
        emu = PlantEmulator(
            runner,
            modbus=("127.0.0.1", 0) if self._modbus else None,
            opcua="opc.tcp://127.0.0.1:0/apc/quadtank" if self._opcua else None,
        )
        async with emu:
            self.emu = emu
            self._ready.set()
            await self._stop.wait()

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn(*args)`` on the emulator's loop and return its result."""
        assert self._loop is not None
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()

        def run() -> None:
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:
                fut.set_exception(exc)

        self._loop.call_soon_threadsafe(run)
        return fut.result(10)

    @property
    def modbus_address(self) -> tuple[str, int]:
        """Bound Modbus ``(host, port)``."""
        assert self.emu is not None and self.emu.modbus_address is not None
        return self.emu.modbus_address

    @property
    def opcua_endpoint(self) -> str:
        """OPC UA endpoint URL with the real port."""
        assert self.emu is not None and self.emu.opcua_endpoint is not None
        return self.emu.opcua_endpoint

"""Defect 1 (issue 10): a reply that races the adapter's timeout is a timeout, never a cancel.

asyncua 2.1 wraps every request in ``wait_for2.wait_for``; when our ``asyncio.timeout``
cancels the request in the same event-loop iteration in which the reply arrived, it raises
``CancelledWithResultError``, a *subclass* of ``CancelledError`` that Python 3.11's
``asyncio.timeout`` does not convert. The race is made certain here: the emulator runs in a
thread of its own and answers after 150 ms while the test's event loop is blocked from
100 ms to 400 ms (a stalled machine); when the loop wakes up, the reply is in the socket and
the 250 ms deadline has passed, both handled in one iteration.
"""

from __future__ import annotations

import asyncio
import time

import pytest
from threaded_emulator import ThreadedEmulator

from apc_gateway.config.models import OpcUaPlant, Register
from apc_gateway.fieldbus import FieldbusError, FieldbusTimeout, Quality
from apc_gateway.fieldbus.modbus import ModbusAdapter, ModbusPoint, ModbusSettings
from apc_gateway.fieldbus.opcua import OpcUaAdapter, OpcUaPoint

pytestmark = pytest.mark.timeout(90)

NSU = "urn:apc-gateway:plant-emulator:quadtank"
TIMEOUT_S = 0.25
REPLY_DELAY = "delay:150"  # the reply leaves the server 150 ms after the request
STALL = (0.10, 0.30)  # the client's loop is blocked from 100 ms for 300 ms


@pytest.fixture(scope="module")
def threaded() -> ThreadedEmulator:
    with ThreadedEmulator() as emu:
        yield emu


def _stall_soon() -> None:
    asyncio.get_running_loop().call_later(STALL[0], time.sleep, STALL[1])


async def test_opcua_reply_racing_the_timeout_is_a_fieldbus_timeout(threaded) -> None:
    plant = OpcUaPlant(
        protocol="opcua",
        endpoint=threaded.opcua_endpoint,
        namespace_uri=NSU,
        timeout_s=TIMEOUT_S,
        reconnect_initial_s=0.01,
        reconnect_max_s=0.02,
    )
    adapter = OpcUaAdapter(plant, [OpcUaPoint("y1", "s=quadtank.y1")], [])
    try:
        await adapter.connect()
        outcomes = []
        for _ in range(3):
            threaded.call(threaded.emu.clear, "all")
            await _read_good(adapter)  # a session again (a timeout gives it up)
            threaded.call(threaded.emu.inject, REPLY_DELAY)
            _stall_soon()
            try:
                await adapter.read()
                outcomes.append("read")
            except FieldbusTimeout:
                outcomes.append("timeout")
        # before the fix the first read raised CancelledWithResultError out of the adapter
        assert outcomes == ["timeout"] * 3
        assert adapter.stats.stray_cancellations == 3  # the race happened every time
        assert adapter.stats.timeouts == 3
    finally:
        threaded.call(threaded.emu.clear, "all")
        await adapter.close()


async def _read_good(adapter, attempts: int = 50) -> None:
    for _ in range(attempts):
        try:
            if (await adapter.read()).values["y1"].quality is Quality.GOOD:
                return
        except FieldbusError:
            await asyncio.sleep(0.02)
    raise AssertionError("no good reading after the fault was cleared")


async def test_opcua_genuine_cancellation_still_cancels(threaded) -> None:
    plant = OpcUaPlant(
        protocol="opcua",
        endpoint=threaded.opcua_endpoint,
        namespace_uri=NSU,
        timeout_s=TIMEOUT_S,
    )
    adapter = OpcUaAdapter(plant, [OpcUaPoint("y1", "s=quadtank.y1")], [])
    try:
        await adapter.connect()
        threaded.call(threaded.emu.inject, REPLY_DELAY)
        task = asyncio.create_task(adapter.read())
        await asyncio.sleep(0.05)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert adapter.stats.stray_cancellations == 0
        threaded.call(threaded.emu.clear, "all")
        await _read_good(adapter)
    finally:
        threaded.call(threaded.emu.clear, "all")
        await adapter.close()


async def test_modbus_reply_racing_the_timeout_is_a_reading_or_a_timeout(threaded) -> None:
    host, port = threaded.modbus_address
    settings = ModbusSettings(
        host, port, timeout_s=TIMEOUT_S, reconnect_initial_s=0.01, reconnect_max_s=0.02
    )
    y1 = ModbusPoint("y1", Register(table="input", address=4, type="float32"))
    adapter = ModbusAdapter(settings, [y1], [])
    try:
        await adapter.connect()
        threaded.call(threaded.emu.inject, REPLY_DELAY)
        outcomes = []
        for _ in range(3):
            _stall_soon()
            try:
                reading = await adapter.read()
                # pymodbus' wait_for (3.11's builtin) keeps a result that raced the cancel
                assert reading.values["y1"].quality is Quality.GOOD
                outcomes.append("read")
            except FieldbusTimeout:
                outcomes.append("timeout")
        # the reply was in hand when the deadline passed: pymodbus (3.11's wait_for)
        # returns it, asyncio.timeout lets it through, and the cycle has its data
        assert outcomes == ["read"] * 3
        assert adapter.stats.stray_cancellations == 0
        threaded.call(threaded.emu.clear, "all")
        await _read_good(adapter)
    finally:
        threaded.call(threaded.emu.clear, "all")
        await adapter.close()

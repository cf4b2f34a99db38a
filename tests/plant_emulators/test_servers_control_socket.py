"""The JSON control socket, observed through a real Modbus client."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import AsyncIterator

import pytest_asyncio
from pymodbus.client import AsyncModbusTcpClient

from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

F32 = AsyncModbusTcpClient.DATATYPE.FLOAT32


class Control:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    async def send_raw(self, line: bytes) -> dict:
        self.writer.write(line + b"\n")
        await self.writer.drain()
        return json.loads(await asyncio.wait_for(self.reader.readline(), 2.0))

    async def __call__(self, request: object) -> dict:
        return await self.send_raw(json.dumps(request).encode())


@pytest_asyncio.fixture
async def setup() -> AsyncIterator[tuple[PlantEmulator, Control, AsyncModbusTcpClient]]:
    runner = PlantRunner(make_plant("quadtank"), speed=20, heartbeat_timeout=0)
    emu = PlantEmulator(runner, modbus=("127.0.0.1", 0), control=("127.0.0.1", 0))
    await emu.start()
    ctl = Control(*await asyncio.open_connection(*emu.control_address))
    mb = AsyncModbusTcpClient(*emu.modbus_address[:1], port=emu.modbus_address[1], timeout=0.5)
    await mb.connect()
    yield emu, ctl, mb
    mb.close()
    ctl.writer.close()
    await emu.stop()


async def read_y1(mb: AsyncModbusTcpClient) -> float:
    rr = await mb.read_input_registers(4, count=2, device_id=1)
    return mb.convert_from_registers(rr.registers, F32, word_order="big")


async def test_fault_and_clear_through_the_socket(setup) -> None:
    _, ctl, mb = setup
    assert math.isfinite(await read_y1(mb))
    assert await ctl({"fault": "nan:y1"}) == {"ok": True, "faults": ["nan:y1"]}
    assert math.isnan(await read_y1(mb))
    answer = await ctl({"fault": ["delay:10", "noise:y2:0.01"]})
    assert answer["faults"] == ["nan:y1", "delay:10", "noise:y2:0.01"]
    answer = await ctl({"clear": "all"})
    assert answer["ok"] and answer["faults"] == [] and len(answer["cleared"]) == 3
    assert math.isfinite(await read_y1(mb))


async def test_status_write_flow_ratios_and_errors(setup) -> None:
    emu, ctl, mb = setup
    st = (await ctl({"status": True}))["status"]
    assert st["plant"] == "quadtank" and st["gamma"] == [0.7, 0.6]
    assert set(st["values"]) == set(emu.runner.signal_map.names)
    assert (await ctl({"set_flow_ratios": {"g1": 0.6}}))["ok"]
    assert emu.runner.plant.model.params.gamma == (0.6, 0.6)
    assert (await ctl({"write": {"v1": 3.0}}))["written"] == {"v1": 3.0}
    rr = await mb.read_holding_registers(102, count=2, device_id=1)
    assert mb.convert_from_registers(rr.registers, F32) == 3.0
    for bad, words in [
        ({"write": {"v1": 30}}, "outside"),
        ({"write": {"y1": 1}}, "read-only"),
        ({"fault": "nan:v1"}, "unknown signal"),
        ({"clear": "bogus"}, "unknown kind"),
        ({"set_flow_ratios": {"g1": 2}}, "gamma"),
        ({"launch": True}, "unknown command"),
        ({"status": True, "fault": "drop"}, "exactly one"),
        ([1, 2], "exactly one"),
    ]:
        answer = await ctl(bad)
        assert answer["ok"] is False and words in answer["error"], (bad, answer)
    answer = await ctl.send_raw(b"{not json")
    assert answer["ok"] is False and "invalid JSON" in answer["error"]
    assert (await ctl({"alarm_reset": True}))["ok"]  # the connection is still usable


async def test_drop_through_the_socket(setup) -> None:
    emu, ctl, _ = setup
    reader, writer = await asyncio.open_connection(*emu.modbus_address)
    try:
        assert (await ctl({"drop": True}))["ok"]
        assert await asyncio.wait_for(reader.read(), 1.0) == b""
    finally:
        writer.close()

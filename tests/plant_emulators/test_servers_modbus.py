"""A real pymodbus client against the emulator's Modbus TCP server on 127.0.0.1."""

from __future__ import annotations

import asyncio
import logging
import math
import random
import struct
import time
from collections.abc import AsyncIterator

import pytest
import pytest_asyncio
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.pdu import ExceptionResponse

from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant
from plant_emulators.servers.signal_map import Signal, StatusBit

F32 = AsyncModbusTcpClient.DATATYPE.FLOAT32
ILLEGAL_ADDRESS, ILLEGAL_VALUE, DEVICE_FAILURE, GATEWAY_NO_RESPONSE = 2, 3, 4, 11


async def start(plant: str, **runner_kw) -> tuple[PlantEmulator, AsyncModbusTcpClient]:
    runner = PlantRunner(make_plant(plant), **{"speed": 20, "heartbeat_timeout": 0, **runner_kw})
    emu = PlantEmulator(runner, modbus=("127.0.0.1", 0))
    await emu.start()
    host, port = emu.modbus_address
    client = AsyncModbusTcpClient(host, port=port, timeout=0.5, retries=0)
    assert await client.connect()
    return emu, client


@pytest_asyncio.fixture
async def tank() -> AsyncIterator[tuple[PlantEmulator, AsyncModbusTcpClient]]:
    emu, client = await start("quadtank")
    yield emu, client
    client.close()
    await emu.stop()


class Plc:
    """Read and write signals by name through a pymodbus client."""

    def __init__(self, emu: PlantEmulator, client: AsyncModbusTcpClient) -> None:
        self.sm = emu.runner.signal_map
        self.c = client

    async def read(self, name: str) -> float | int:
        sig = self.sm[name]
        if sig.table == "input_register":
            rr = await self.c.read_input_registers(sig.address, count=sig.registers, device_id=1)
        else:
            rr = await self.c.read_holding_registers(sig.address, count=sig.registers, device_id=1)
        assert not rr.isError(), rr
        return decode(sig, rr.registers)

    async def write(self, name: str, value: float) -> object:
        sig = self.sm[name]
        if sig.dtype == "float32":
            regs = self.c.convert_to_registers(float(value), F32, word_order="big")
            return await self.c.write_registers(sig.address, regs, device_id=1)
        return await self.c.write_register(sig.address, int(value), device_id=1)


def decode(sig: Signal, regs: list[int]) -> float | int:
    if sig.dtype == "float32":
        return AsyncModbusTcpClient.convert_from_registers(regs, F32, word_order="big")
    return regs[0]


def exc_code(resp: object) -> int | None:
    return resp.exception_code if isinstance(resp, ExceptionResponse) else None


# ---------------------------------------------------------------- read/write
async def test_read_measurements_and_time(tank) -> None:
    emu, client = tank
    rr = await client.read_input_registers(0, count=20, device_id=1)  # the whole table
    assert not rr.isError() and len(rr.registers) == 20
    plc = Plc(emu, client)
    y1 = await plc.read("y1")
    assert y1 == pytest.approx(emu.runner.read("y1"), rel=1e-6)  # float32 of the value
    assert y1 == pytest.approx(5.4819, abs=1e-3)  # paper operating point, 2.5 V
    assert await plc.read("v1") == 2.5 and await plc.read("mode_request") == 0
    assert await plc.read("y1_sp") == pytest.approx(y1, rel=1e-6)
    t0 = await plc.read("plant_time")
    await asyncio.sleep(0.05)
    assert await plc.read("plant_time") > t0


async def test_raise_v1_and_y1_rises(tank, wait_until) -> None:
    emu, client = tank
    plc = Plc(emu, client)
    y0 = await plc.read("y1")
    resp = await plc.write("v1", 8.0)
    assert not resp.isError()
    assert await plc.read("v1") == 8.0

    async def risen() -> bool:
        return await plc.read("y1") > y0 + 0.05

    await wait_until(risen)
    assert await plc.read("v1_applied") == 8.0


async def test_drone_u_x_moves_x(wait_until) -> None:
    emu, client = await start("drone")
    try:
        plc = Plc(emu, client)
        assert await plc.read("x") == 0.0
        assert not (await plc.write("u_x", 0.5)).isError()

        async def moved() -> bool:
            return await plc.read("x") > 0.01

        await wait_until(moved)
        assert await plc.read("y") == 0.0
    finally:
        client.close()
        await emu.stop()


async def test_refused_writes_use_modbus_exception_codes(tank) -> None:
    emu, client = tank
    plc = Plc(emu, client)
    # out of range, NaN, infinite: ILLEGAL_DATA_VALUE, the plant keeps its input
    for bad in (10.5, -1.0, math.nan, math.inf):
        assert exc_code(await plc.write("v1", bad)) == ILLEGAL_VALUE
    assert exc_code(await plc.write("mode_request", 5)) == ILLEGAL_VALUE
    assert await plc.read("v1") == 2.5
    await asyncio.sleep(0.02)
    assert await plc.read("v1_applied") == 2.5
    # a multi-register write is all or nothing
    regs = client.convert_to_registers(4.0, F32) + client.convert_to_registers(11.0, F32)
    assert exc_code(await client.write_registers(102, regs, device_id=1)) == ILLEGAL_VALUE
    assert await plc.read("v1") == 2.5
    # half of a float32: ILLEGAL_DATA_ADDRESS
    assert exc_code(await client.write_register(103, 0, device_id=1)) == ILLEGAL_ADDRESS
    # read-only signals: the status word / plant time live in input registers; the same
    # addresses are no holding registers
    assert exc_code(await client.write_register(0, 0, device_id=1)) == ILLEGAL_ADDRESS
    assert exc_code(await client.write_registers(2, [0, 0], device_id=1)) == ILLEGAL_ADDRESS
    # illegal addresses
    assert exc_code(await client.write_register(150, 1, device_id=1)) == ILLEGAL_ADDRESS
    assert exc_code(await client.read_holding_registers(100, count=12, device_id=1)) == 2
    assert exc_code(await client.read_input_registers(20, count=1, device_id=1)) == 2
    assert exc_code(await client.write_coil(1, True, device_id=1)) == ILLEGAL_ADDRESS
    # another unit id: answered like a gateway whose target does not respond
    resp = await client.read_input_registers(0, count=2, device_id=7)
    assert exc_code(resp) == GATEWAY_NO_RESPONSE
    # valid writes still work afterwards
    assert not (await plc.write("mode_request", 2)).isError()
    assert emu.runner.read("mode_request") == 2


async def test_status_word_discrete_inputs_and_alarm_reset_coil(tank) -> None:
    emu, client = tank
    emu.inject("nan:h3")
    try:
        word = (await client.read_input_registers(0, count=1, device_id=1)).registers[0]
        assert word & StatusBit.SENSOR_FAULT
        di = await client.read_discrete_inputs(0, count=16, device_id=1)
        assert di.bits[:16] == [bool(word >> i & 1) for i in range(16)]
    finally:
        emu.clear("all")
    resp = await client.write_coil(0, True, device_id=1)
    assert not resp.isError()
    assert (await client.read_coils(0, count=1, device_id=1)).bits[0] is True


async def test_heartbeat_fallback_engages_and_clears(wait_until) -> None:
    emu, client = await start("quadtank", heartbeat_timeout=0.3, safe_output={"v2": 1.0})
    try:
        plc = Plc(emu, client)
        await plc.write("v1", 6.0)
        await plc.write("heartbeat", 1)
        await plc.write("mode_request", 2)  # AUTO: the gateway's commands are taken

        async def status() -> int:
            return await plc.read("status")

        assert await status() & StatusBit.HEARTBEAT_ARMED
        assert not await status() & StatusBit.FALLBACK_ACTIVE

        async def fallback() -> bool:
            return bool(await status() & StatusBit.FALLBACK_ACTIVE)

        took = await wait_until(fallback, timeout=2.0)
        assert took > 0.2
        await asyncio.sleep(0.02)
        assert (await plc.read("v1_applied"), await plc.read("v2_applied")) == (0.0, 1.0)
        assert await plc.read("v1") == 6.0  # the client's command is kept
        await plc.write("heartbeat", 2)
        assert not await status() & StatusBit.FALLBACK_ACTIVE

        async def applied() -> bool:
            return await plc.read("v1_applied") == 6.0

        await wait_until(applied, timeout=1.0)
        assert await status() & StatusBit.ALARM_LATCHED
    finally:
        client.close()
        await emu.stop()


# --------------------------------------------------------------------- faults
async def test_fault_nan_and_freeze(tank, wait_until) -> None:
    emu, client = tank
    plc = Plc(emu, client)
    await plc.write("v1", 9.0)
    emu.inject("nan:y1")
    assert math.isnan(await plc.read("y1"))
    emu.inject("freeze:y2")
    frozen = await plc.read("y2")
    h2 = await plc.read("h2")

    async def h2_moved() -> bool:
        return await plc.read("h2") != h2

    await wait_until(h2_moved)
    assert await plc.read("y2") == frozen
    emu.clear("all")
    # y1 and h1 in one request: two requests may straddle a plant step (5 ms at speed 20)
    rr = await client.read_input_registers(4, count=10, device_id=1)
    y1, h1 = decode(plc.sm["y1"], rr.registers[0:2]), decode(plc.sm["h1"], rr.registers[8:10])
    assert y1 == pytest.approx(0.5 * h1, rel=1e-5)
    assert await plc.read("y2") != frozen


async def test_fault_exception_and_delay(tank) -> None:
    emu, client = tank
    emu.inject("exception:4")
    rr = await client.read_input_registers(0, count=4, device_id=1)
    assert exc_code(rr) == DEVICE_FAILURE
    assert exc_code(await client.write_register(100, 1, device_id=1)) == DEVICE_FAILURE
    emu.inject("exception:6")
    assert exc_code(await client.read_input_registers(0, count=4, device_id=1)) == 6
    emu.clear("exception")
    assert not (await client.read_input_registers(0, count=4, device_id=1)).isError()
    emu.inject("delay:150")
    t0 = time.monotonic()
    assert not (await client.read_input_registers(0, count=4, device_id=1)).isError()
    assert time.monotonic() - t0 >= 0.15
    emu.clear("all")
    t0 = time.monotonic()
    await client.read_input_registers(0, count=4, device_id=1)
    assert time.monotonic() - t0 < 0.1


async def test_fault_silence_keeps_tcp_open_and_recovers(tank) -> None:
    emu, _ = tank
    host, port = emu.modbus_address
    client = AsyncModbusTcpClient(host, port=port, timeout=0.2, retries=0)
    await client.connect()
    try:
        emu.inject("silence:0.6")
        t0 = time.monotonic()
        with pytest.raises(Exception, match="No response"):
            await client.read_input_registers(0, count=2, device_id=1)
        assert time.monotonic() - t0 >= 0.2
        assert client.connected  # no reply, but the connection stays up
        await asyncio.sleep(0.6)  # the silence runs out on its own
        rr = await client.read_input_registers(0, count=2, device_id=1)
        assert not rr.isError()
        emu.inject("silence")  # until cleared
        with pytest.raises(Exception, match="No response"):
            await client.read_input_registers(0, count=2, device_id=1)
        emu.clear("silence")
        assert not (await client.read_input_registers(0, count=2, device_id=1)).isError()
    finally:
        client.close()


async def test_fault_drop_closes_connections(tank, wait_until) -> None:
    emu, client = tank
    host, port = emu.modbus_address
    reader, writer = await asyncio.open_connection(host, port)
    try:
        await asyncio.sleep(0.02)
        emu.inject("drop")
        assert await asyncio.wait_for(reader.read(), 1.0) == b""  # EOF: closed by the server

        async def back() -> bool:  # the pymodbus client reconnects on its own
            try:
                rr = await client.read_input_registers(0, count=2, device_id=1)
            except Exception:
                return False
            return not rr.isError()

        await wait_until(back, timeout=3.0)
        assert emu.runner.faults() == []
    finally:
        writer.close()


async def test_configured_device_id() -> None:
    runner = PlantRunner(make_plant("drone"), heartbeat_timeout=0)
    async with PlantEmulator(runner, modbus=("127.0.0.1", 0), device_id=5) as emu:
        host, port = emu.modbus_address
        client = AsyncModbusTcpClient(host, port=port, timeout=0.5, retries=0)
        await client.connect()
        try:
            assert not (await client.read_input_registers(0, count=4, device_id=5)).isError()
            rr = await client.read_input_registers(0, count=4, device_id=1)
            assert exc_code(rr) == GATEWAY_NO_RESPONSE
        finally:
            client.close()
    with pytest.raises(ValueError, match=r"1\.\.247"):
        PlantEmulator(runner, modbus=("127.0.0.1", 0), device_id=0)


# ------------------------------------------------- functions the emulator does not implement
class RawClient:
    """Modbus TCP frames by hand (struct), to send what no library would."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer, self.tid = reader, writer, 0

    async def ask(self, pdu: bytes, unit: int = 1) -> bytes:
        """Send one request PDU; return the reply PDU (function code first)."""
        self.tid = (self.tid + 1) % 65536
        self.writer.write(struct.pack(">HHHB", self.tid, 0, len(pdu) + 1, unit) + pdu)
        await self.writer.drain()
        tid, pid, length, reply_unit = struct.unpack(
            ">HHHB", await asyncio.wait_for(self.reader.readexactly(7), 1.0)
        )
        assert (tid, pid, reply_unit) == (self.tid, 0, unit)
        return await asyncio.wait_for(self.reader.readexactly(length - 1), 1.0)


@pytest_asyncio.fixture
async def raw(tank) -> AsyncIterator[RawClient]:
    emu, _ = tank
    reader, writer = await asyncio.open_connection(*emu.modbus_address)
    try:
        yield RawClient(reader, writer)
    finally:
        writer.close()


NOT_IMPLEMENTED = [
    *(bytes([8]) + struct.pack(">HH", sub, 0) for sub in (1, 2, 3, 4, 5, 10, 20, 21, 99, 0xFFFF)),
    *(bytes([fc, 0, 0, 0, 1]) for fc in (7, 11, 12, 17, 20, 21, 24, 0x41, 0x5A, 0x7F)),
    bytes([0x2B, 0x0D, 0, 0]),  # MEI type 13 (CANopen)
]


@pytest.mark.parametrize("pdu", NOT_IMPLEMENTED, ids=lambda p: p[:3].hex())
async def test_what_is_not_implemented_is_illegal_function_without_traceback(
    tank, raw, pdu, caplog
) -> None:
    emu, _ = tank
    with caplog.at_level(logging.DEBUG):
        reply = await raw.ask(pdu)
    assert reply == bytes([pdu[0] | 0x80, 1])  # exception 01 with the request's code
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING or r.exc_info]
    assert emu.modbus.refused_functions == 1
    assert (await raw.ask(bytes([4, 0, 4, 0, 2])))[:2] == bytes([4, 4])  # still serving


async def test_diagnostics_echo_and_device_identification_are_answered(raw) -> None:
    echo = bytes([8]) + struct.pack(">H", 0) + b"\x12\x34"
    assert await raw.ask(echo) == echo
    reply = await raw.ask(bytes([0x2B, 0x0E, 0x01, 0x00]))
    assert reply[:3] == bytes([0x2B, 0x0E, 0x01]) and b"plant-emulator" in reply


@pytest.mark.parametrize(
    "pdu",
    [
        bytes([3, 0, 100, 0x03, 0xE8]),  # 1000 registers (at most 125)
        bytes([1, 0, 0, 0x0F, 0xA0]),  # 4000 coils (at most 2000)
        bytes([3, 0, 100]),  # quantity missing
        bytes([16, 0, 102, 0, 2, 3, 0, 0, 0]),  # byte count 3 for 2 registers
        bytes([8, 0]),  # sub-function cut short
    ],
    ids=["too-many-registers", "too-many-coils", "short", "byte-count", "diag-short"],
)
async def test_malformed_request_is_illegal_data_value_with_its_function_code(
    raw, pdu, caplog
) -> None:
    with caplog.at_level(logging.DEBUG):
        reply = await raw.ask(pdu)
    assert reply == bytes([pdu[0] | 0x80, 3])
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING or r.exc_info]


async def test_fuzzed_requests_never_make_a_traceback(tank, raw, caplog) -> None:
    """2000 random requests (seeded): a well-formed answer to each, no traceback, no ERROR.

    The issue saw 815 tracebacks in 60 s of this (KeyError in pymodbus' diagnostics).
    """
    emu, _ = tank
    rng = random.Random(10)
    data_codes = [1, 2, 3, 4, 5, 6, 15, 16, 22, 23]
    answers: dict[int, int] = {}
    with caplog.at_level(logging.INFO):
        for _ in range(2000):
            fc = rng.choice([rng.randrange(1, 0x80), 8, 8, 0x2B, rng.choice(data_codes)])
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 12)))
            reply = await raw.ask(bytes([fc]) + payload)
            assert reply[0] in (fc, fc | 0x80)
            if reply[0] & 0x80:
                assert len(reply) == 2
                answers[reply[1]] = answers.get(reply[1], 0) + 1
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    # what it did: mostly ILLEGAL_FUNCTION, ILLEGAL_DATA_VALUE for malformed data codes,
    # ILLEGAL_DATA_ADDRESS outside the map; never SLAVE_DEVICE_FAILURE (a failure inside)
    assert set(answers) <= {1, 2, 3}
    assert answers[1] > 1000 and answers[3] > 100
    assert emu.runner.faults() == []

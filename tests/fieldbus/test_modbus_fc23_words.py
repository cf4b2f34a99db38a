"""``write_read = "fc23"`` writes and reads exactly what separate requests do (pymodbus server).

The same adapter sequence (read, write, read, write, read) against a fresh PLC each, once
with separate requests and once with Read/Write Multiple Registers (function 23): the same
registers get the same words (every type, both word orders), every reading decodes the
same values, and the function-23 adapter sends one request less per write.
"""

from __future__ import annotations

from typing import Any

import pytest

from apc_gateway.config.models import Register
from apc_gateway.fieldbus import ModbusAdapter, ModbusPoint, ModbusSettings

pytestmark = pytest.mark.timeout(30)


def pt(name: str, table: str, address: int, type: str = "float32", **kw: object) -> ModbusPoint:
    return ModbusPoint(name, Register(table=table, address=address, type=type, **kw))


READS = [
    pt("y1", "input", 0),
    pt("y2", "input", 2, word_order="little"),
    pt("mode", "holding", 10, "uint16"),
    pt("hb", "holding", 11, "uint16"),
    pt("u1", "holding", 12),
    pt("u2", "holding", 14, "int32", word_order="little", scale=0.01),
    pt("sp", "holding", 16, "float32", word_order="little"),
    pt("n", "holding", 20, "int16", scale=0.5, offset=1.0),  # a gap (18-19) in the block
]
WRITES = [
    pt("mode", "holding", 10, "uint16"),
    pt("hb", "holding", 11, "uint16"),
    pt("u1", "holding", 12),
    pt("u2", "holding", 14, "int32", word_order="little", scale=0.01),
    pt("sp", "holding", 16, "float32", word_order="little"),
    pt("n", "holding", 20, "int16", scale=0.5, offset=1.0),
    pt("lamp", "coil", 3, "bool"),
]
CYCLES = [
    {"hb": 1.0, "u1": 2.5, "u2": -12.34, "lamp": 1.0},
    {"hb": 2.0, "u1": 3.75, "u2": 99.99, "mode": 2.0, "n": -7.0},
    {"hb": 3.0, "u1": -1.0e-3, "u2": 0.0, "sp": 4.5, "lamp": 0.0},
]


async def _sequence(plc: Any, write_read: str) -> tuple[list[dict[str, float]], ModbusAdapter]:
    plc.put("input", 0, "f", 5.25)
    plc.put("input", 2, "f", -3.5, "little")
    plc.put("holding", 16, "f", 6.0, "little")
    plc.put("holding", 20, "h", 9)
    adapter = ModbusAdapter(
        ModbusSettings("127.0.0.1", plc.port, timeout_s=1.0, write_read=write_read),  # type: ignore[arg-type]
        READS,
        WRITES,
    )
    readings = []
    try:
        for commands in [*CYCLES, None]:
            reading = await adapter.read()
            readings.append({k: v.value for k, v in reading.values.items()})
            if commands is not None:
                await adapter.write(commands)
    finally:
        await adapter.close()
    return readings, adapter


async def _fresh(make_plc: type, write_read: str):
    plc = make_plc()
    await plc.start(0)
    try:
        readings, adapter = await _sequence(plc, write_read)
        return readings, adapter, plc
    finally:
        await plc.stop()


async def test_fc23_writes_and_reads_what_separate_requests_do(stopped_plc) -> None:
    make_plc = type(stopped_plc)  # conftest.FakePLC: a fresh PLC for each path
    separate, a, plc_a = await _fresh(make_plc, "off")
    combined, b, plc_b = await _fresh(make_plc, "fc23")
    assert combined == separate  # the same values, decoded with the same codecs
    assert plc_b.regs == plc_a.regs and plc_b.bits == plc_a.bits  # the same words stored
    # the same registers written with the same words (function 16 / the write of 23; the
    # group that function 23 carries goes out last)
    assert sorted((addr, vals) for _, addr, vals in plc_b.writes) == sorted(
        (addr, vals) for _, addr, vals in plc_a.writes
    )
    assert [fc for fc, *_ in plc_b.writes].count(23) == 3  # one per write call
    assert b.stats.write_reads == 3 and b.stats.blocks_from_write_read == 3
    assert a.stats.requests - b.stats.requests == 3  # one holding read less per cycle
    assert b.write_read_block is not None and b.write_read_block.address == 10
    assert b.write_read_block.count == 11  # 10..20: the whole holding block, gap included


async def test_a_block_from_fc23_is_taken_once_and_only_from_the_same_connection(plc) -> None:
    plc.put("holding", 0, "f", 1.5)
    adapter = ModbusAdapter(
        ModbusSettings("127.0.0.1", plc.port, timeout_s=1.0, write_read="fc23"),
        [pt("x", "holding", 0), pt("y", "input", 0)],
        [pt("w", "holding", 2)],
    )
    try:
        await adapter.read()
        await adapter.write({"w": 4.0})
        before = len(plc.requests)
        assert (await adapter.read()).values["x"].value == 1.5
        assert [fc for fc, *_ in plc.requests[before:]] == [4]  # holding from the FC23 reply
        before = len(plc.requests)
        await adapter.read()  # consumed: asked again
        assert [fc for fc, *_ in plc.requests[before:]] == [3, 4]
        await adapter.write({"w": 5.0})
        plc.put("holding", 0, "f", 2.5)  # an HMI writes after the FC23 request...
        assert (await adapter.read()).values["x"].value == 1.5  # ...seen one cycle later
        assert (await adapter.read()).values["x"].value == 2.5
    finally:
        await adapter.close()


async def test_a_plc_without_fc23_gets_separate_requests_from_then_on(plc, caplog) -> None:
    adapter = ModbusAdapter(
        ModbusSettings("127.0.0.1", plc.port, timeout_s=1.0, write_read="fc23"),
        [pt("x", "holding", 0)],
        [pt("w", "holding", 2)],
    )
    plc.fail[(23, 2)] = 1  # ILLEGAL_FUNCTION
    try:
        await adapter.read()
        await adapter.write({"w": 4.0})  # refused as function 23, written as function 16
        assert plc.writes[-1] == (16, 2, plc.encode("f", 4.0))
        assert "does not support it" in caplog.text
        await adapter.write({"w": 5.0})
        assert [fc for fc, *_ in plc.requests].count(23) == 1  # never asked again
        assert adapter.write_read_block is not None
    finally:
        await adapter.close()

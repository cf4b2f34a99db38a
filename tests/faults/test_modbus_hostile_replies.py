"""The Modbus adapter against malformed replies: one translated error, no library noise.

Issue 10, defect 9: pymodbus logged full tracebacks (asyncio's "Fatal error:
protocol.data_received() call failed" around a ModbusIOException) and hex dumps of the
last frames for malformed replies. The adapter now checks every reply's framing before
pymodbus parses it: each case below is one FieldbusError naming what was wrong, one ERROR
line from the adapter, nothing at WARNING or above from pymodbus or asyncio, and the next
read works on a new connection.
"""

from __future__ import annotations

import logging

import pytest
from hostile_plc import Fault, HostilePLC, Kind

from apc_gateway.config.models import Register
from apc_gateway.fieldbus import FieldbusError, FieldbusTimeout, Quality
from apc_gateway.fieldbus.modbus import ModbusAdapter, ModbusPoint, ModbusSettings

pytestmark = pytest.mark.timeout(60)

CASES = [
    (Fault(Kind.WRONG_TID), r"reply with transaction id \d+, expected \d+ \(a stale or foreign"),
    (Fault(Kind.STALE), r"reply with transaction id \d+, expected \d+"),
    (Fault(Kind.WRONG_UNIT), r"reply from unit id 2, expected 1"),
    (Fault(Kind.WRONG_FC), r"reply with function code 3, expected 4"),
    (Fault(Kind.WRONG_BYTE_COUNT), r"reply byte count 18 but 16 data bytes follow"),
    (Fault(Kind.SHORT_REPLY), r"reply with 14 data bytes, expected 16 for 8 values"),
    (Fault(Kind.OVERSIZE_LENGTH), r"reply with MBAP length 4000 \(2\.\.254\)"),
    (Fault(Kind.RESET_MID_FRAME), r"connection lost during read_input_registers\(4\)"),
]
NOISY = ("pymodbus", "asyncio")


def _adapter(port: int) -> ModbusAdapter:
    settings = ModbusSettings(
        "127.0.0.1", port, timeout_s=0.25, reconnect_initial_s=0.01, reconnect_max_s=0.02
    )
    reads = [
        ModbusPoint("y1", Register(table="input", address=4, type="float32")),
        ModbusPoint("y2", Register(table="input", address=6, type="float32")),
        ModbusPoint("v1_applied", Register(table="input", address=8, type="float32")),
        ModbusPoint("v2_applied", Register(table="input", address=10, type="float32")),
    ]
    return ModbusAdapter(settings, reads, [])


@pytest.mark.parametrize(("fault", "message"), CASES, ids=[str(c[0]) for c in CASES])
async def test_malformed_reply_is_one_error_without_library_noise(
    fault: Fault, message: str, caplog: pytest.LogCaptureFixture
) -> None:
    plc = HostilePLC(lambda: 0.0)
    await plc.start()
    adapter = _adapter(plc.port)
    try:
        assert (await adapter.read()).values["y1"].quality is Quality.GOOD
        plc.set_fault(fault)
        caplog.clear()
        with caplog.at_level(logging.DEBUG), pytest.raises(FieldbusError, match=message) as info:
            await adapter.read()
        # at once: a protocol error, not a timeout
        assert not isinstance(info.value, FieldbusTimeout)
        assert adapter.stats.timeouts == 0
        loud = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert [r.name for r in loud] == ["apc_gateway.fieldbus.modbus"], [
            (r.name, r.getMessage()[:120]) for r in loud
        ]
        assert not any(r.exc_info for r in caplog.records if r.name.startswith(NOISY))
        assert not any(">>>>>" in r.getMessage() for r in caplog.records)  # no frame dumps
        plc.set_fault(None)
        assert (await adapter.read()).values["y1"].quality is Quality.GOOD
        assert plc.connections == 2
    finally:
        await adapter.close()
        await plc.stop()


async def test_truncated_reply_times_out_quietly(caplog: pytest.LogCaptureFixture) -> None:
    plc = HostilePLC(lambda: 0.0)
    await plc.start()
    adapter = _adapter(plc.port)
    try:
        await adapter.read()
        plc.set_fault(Fault(Kind.TRUNCATED))
        caplog.clear()
        with pytest.raises(FieldbusTimeout, match=r"no reply to read_input_registers\(4\)"):
            await adapter.read()
        loud = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert [r.name for r in loud] == ["apc_gateway.fieldbus.modbus"]
        plc.set_fault(None)
        assert (await adapter.read()).values["y1"].quality is Quality.GOOD
    finally:
        await adapter.close()
        await plc.stop()


@pytest.mark.parametrize("code", [1, 2, 3, 4, 5, 6, 8, 10, 11])
async def test_exception_codes_make_the_block_bad_and_keep_the_connection(code: int) -> None:
    plc = HostilePLC(lambda: 0.0)
    await plc.start()
    adapter = _adapter(plc.port)
    try:
        await adapter.read()
        plc.set_fault(Fault(Kind.EXCEPTION, code))
        reading = await adapter.read()
        assert {v.quality for v in reading.values.values()} == {Quality.BAD}
        assert reading.values["y1"].detail.startswith(f"exception {code} (")
        plc.set_fault(None)
        assert (await adapter.read()).values["y1"].quality is Quality.GOOD
        assert plc.connections == 1
    finally:
        await adapter.close()
        await plc.stop()

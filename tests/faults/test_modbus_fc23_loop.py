"""``write_read = "fc23"`` against the hostile PLC and the emulator: the same loop, fewer requests.

The real :class:`~apc_gateway.runtime.ControlLoop` on an injected clock runs the shipped
tank file in AUTO twice against a fresh hostile PLC (no pymodbus on the PLC side): with
separate requests and with Read/Write Multiple Registers (function 23). Every write
reaches the PLC with the same values at the same plant time, every cycle reads the same
values; the function-23 loop makes two requests per cycle instead of three. The
emulator (pymodbus' server behind the plant runner) gets the same words either way, and
every malformed reply to a function-23 request is one protocol error, as for a read.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import pytest
from fault_harness import TracingClock, _config
from hostile_plc import Fault, HostilePLC, Kind

from apc_gateway.app import build_adapter
from apc_gateway.fieldbus import FieldbusError, FieldbusTimeout
from apc_gateway.runtime import ControlLoop, LoopStatus
from apc_gateway.telemetry.base import NullSink
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

pytestmark = pytest.mark.timeout(120)

CYCLES = 25


async def _run(write_read: str, hmi: dict[int, tuple[str, float]] | None = None):
    clock = TracingClock()
    plc = HostilePLC(clock.now)
    await plc.start()
    cfg = _config("quadtank-modbus.toml", host="127.0.0.1", port=plc.port, write_read=write_read)
    cfg = cfg.model_copy(update={"mode": cfg.mode.model_copy(update={"initial": "AUTO"})})
    adapter = build_adapter(cfg, clock=clock.now)
    statuses: list[dict[str, Any]] = []
    stop = asyncio.Event()

    def on_cycle(st: LoopStatus) -> None:
        statuses.append(
            {
                "mode": st.mode.name,
                "y": dict(st.y),
                "ysp": dict(st.ysp),
                "u": dict(st.u),
                "quality": dict(st.quality),
            }
        )
        if hmi and st.cycles in hmi:
            plc.write_register(*hmi[st.cycles])
        if st.cycles >= CYCLES:
            stop.set()

    loop = ControlLoop(cfg, adapter, NullSink(), clock=clock, on_cycle=on_cycle)
    try:
        await asyncio.wait_for(loop.run(stop), 60)
    finally:
        await plc.stop()
    writes = [(w.plant_time, w.values, w.refused) for w in plc.writes]
    return statuses, writes, plc, adapter


async def test_fc23_loop_writes_and_reads_what_the_three_request_loop_does() -> None:
    s3, w3, plc3, _ = await _run("off")
    s23, w23, plc23, a23 = await _run("fc23")
    assert [s["mode"] for s in s3] == ["AUTO"] * CYCLES  # the loop really controlled
    assert s23 == s3  # the same readings, setpoints, commands and qualities every cycle
    # the same writes (values decoded by the PLC from the words it got) at the same times;
    # within a cycle the group function 23 carries goes last
    assert sorted(w23, key=repr) == sorted(w3, key=repr)
    assert not any(refused for *_, refused in w23)
    # 3 requests per cycle (input block, holding block, write) against 2 (input; write+read)
    per_cycle3 = plc3.requests / len(s3)
    per_cycle23 = plc23.requests / len(s23)
    assert per_cycle3 == pytest.approx(3, abs=0.2)
    assert per_cycle23 == pytest.approx(2, abs=0.2)
    assert a23.stats.write_reads >= CYCLES - 1
    assert a23.stats.blocks_from_write_read >= CYCLES - 2


async def test_fc23_sees_an_hmi_write_one_cycle_later() -> None:
    hmi = {5: ("y1_sp", 6.0)}  # written by the HMI after cycle 5
    s3, *_ = await _run("off", hmi)
    s23, *_ = await _run("fc23", hmi)
    changed3 = next(k for k, s in enumerate(s3, 1) if s["ysp"]["y1"] == 6.0)
    changed23 = next(k for k, s in enumerate(s23, 1) if s["ysp"]["y1"] == 6.0)
    assert changed3 == 6
    assert changed23 == 7  # the holding block of cycle 6 was read by cycle 5's function 23
    assert s23[: changed3 - 1] == s3[: changed3 - 1]


class _Recording(PlantRunner):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.records: list[dict[str, float]] = []

    def write_many(self, values):  # type: ignore[no-untyped-def]
        self.records.append({k: float(v) for k, v in values.items()})
        return super().write_many(values)


async def _emulator_sequence(write_read: str) -> tuple[list[dict[str, float]], list[dict]]:
    runner = _Recording(make_plant("quadtank"), speed=1.0, heartbeat_timeout=0.0, clock=lambda: 0.0)
    async with PlantEmulator(runner, modbus=("127.0.0.1", 0)) as emu:
        assert emu.modbus_address is not None
        cfg = _config(
            "quadtank-modbus.toml",
            host="127.0.0.1",
            port=emu.modbus_address[1],
            write_read=write_read,
        )
        adapter = build_adapter(cfg)
        readings = []
        try:
            for k in range(6):
                reading = await adapter.read()
                readings.append({n: v.value for n, v in reading.values.items()})
                await adapter.write(
                    {"v1": 2.0 + 0.25 * k, "v2": 3.0 - 0.125 * k, ":heartbeat": float(k + 1)}
                    | ({":mode": 2.0} if k == 2 else {})
                )
        finally:
            await adapter.close()
    return readings, runner.records


async def test_fc23_against_the_emulator_writes_and_reads_the_same() -> None:
    r3, w3 = await _emulator_sequence("off")
    r23, w23 = await _emulator_sequence("fc23")
    assert r23 == r3
    assert w23 == w3  # the same signals with the same values, in the same writes


CASES = [
    (Fault(Kind.WRONG_TID, target="write"), r"reply with transaction id \d+, expected \d+"),
    (Fault(Kind.STALE, target="write"), r"reply with transaction id \d+, expected \d+"),
    (Fault(Kind.WRONG_UNIT, target="write"), r"reply from unit id 2, expected 1"),
    (Fault(Kind.WRONG_FC, target="write"), r"reply with function code 3, expected 23"),
    (Fault(Kind.WRONG_BYTE_COUNT, target="write"), r"reply byte count 24 but 22 data bytes"),
    (Fault(Kind.SHORT_REPLY, target="write"), r"reply with 20 data bytes, expected 22"),
    (Fault(Kind.OVERSIZE_LENGTH, target="write"), r"reply with MBAP length 4000"),
    (Fault(Kind.RESET_MID_FRAME, target="write"), r"connection lost during readwrite_registers"),
]


@pytest.mark.parametrize(("fault", "message"), CASES, ids=[str(c[0]) for c in CASES])
async def test_a_malformed_reply_to_fc23_is_one_protocol_error(
    fault: Fault, message: str, caplog: pytest.LogCaptureFixture
) -> None:
    plc = HostilePLC(lambda: 0.0)
    await plc.start()
    cfg = _config("quadtank-modbus.toml", host="127.0.0.1", port=plc.port, write_read="fc23")
    adapter = build_adapter(cfg)
    commands = {"v1": 2.0, "v2": 2.0, ":heartbeat": 1.0}
    try:
        await adapter.read()
        await adapter.write(commands)
        plc.set_fault(fault)
        caplog.clear()
        with caplog.at_level(logging.DEBUG), pytest.raises(FieldbusError, match=message) as info:
            await adapter.write(commands | {":heartbeat": 2.0})
        assert not isinstance(info.value, FieldbusTimeout)
        loud = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert [r.name for r in loud] == ["apc_gateway.fieldbus.modbus"]
        plc.set_fault(None)
        reading = await adapter.read()  # a new connection, and no block taken from before
        assert reading.meta["requests"] == 2
        await adapter.write(commands | {":heartbeat": 3.0})
        assert plc.connections == 2
    finally:
        await adapter.close()
        await plc.stop()


async def test_the_one_request_layout_against_the_emulators_holding_mirror() -> None:
    from fault_harness import CONFIGS

    from apc_gateway.config import load_loop_config
    from apc_gateway.config.models import Register
    from apc_gateway.fieldbus import ModbusWriteRefusedError
    from apc_gateway.fieldbus.modbus import ModbusAdapter, ModbusPoint, ModbusSettings

    runner = PlantRunner(
        make_plant("quadtank"), speed=1.0, heartbeat_timeout=0.0, clock=lambda: 0.0
    )
    async with PlantEmulator(runner, modbus=("127.0.0.1", 0), holding_mirror=True) as emu:
        assert emu.modbus_address is not None
        port = emu.modbus_address[1]
        cfg = load_loop_config(CONFIGS / "quadtank-modbus-1req.toml")
        cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"port": port})})
        adapter = build_adapter(cfg)
        intruder = ModbusAdapter(
            ModbusSettings("127.0.0.1", port),
            [],
            [ModbusPoint("y1", Register(table="holding", address=112, type="float32"))],
        )
        try:
            assert [(b.table, b.address, b.count) for b in adapter.read_plan] == [
                ("holding", 100, 20)
            ]
            first = await adapter.read()
            assert first.meta["requests"] == 1
            for name, signal in (("y1", "y1"), ("y2", "y2"), ("v1:applied", "v1_applied")):
                assert first.values[name].value == pytest.approx(runner.read(signal), abs=1e-6)
            for k in range(3):
                await adapter.write({"v1": 2.0 + k, "v2": 2.5, ":heartbeat": float(k + 1)})
                reading = await adapter.read()
                assert reading.meta["requests"] == 0  # the block came with the write
                assert reading.values["v1"].value == 2.0 + k  # read back after the write
            assert adapter.stats.requests == 4  # 1 read + 3 function 23: one per cycle
            with pytest.raises(ModbusWriteRefusedError, match="exception 2"):
                await intruder.write({"y1": 1.0})  # the mirror is read-only
        finally:
            await adapter.close()
            await intruder.close()

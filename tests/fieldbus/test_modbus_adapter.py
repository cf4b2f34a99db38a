"""ModbusAdapter against a real pymodbus TCP server on 127.0.0.1 (see conftest.FakePLC)."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Sequence

import pytest
from pymodbus.exceptions import ModbusException
from pymodbus.pdu.register_message import ReadHoldingRegistersResponse

from apc_gateway.config.models import ModbusPlant, Register
from apc_gateway.fieldbus import (
    FieldbusAdapter,
    FieldbusError,
    FieldbusTimeout,
    InvalidCommandError,
    ModbusAdapter,
    ModbusPoint,
    ModbusSettings,
    ModbusWriteRefusedError,
    NotConnectedError,
    Quality,
    ReadBlock,
    WriteRefusedError,
)

pytestmark = pytest.mark.timeout(30)

LOGGER = "apc_gateway.fieldbus.modbus"


def pt(name: str, table: str, address: int, type: str = "float32", **kw: object) -> ModbusPoint:
    return ModbusPoint(name, Register(table=table, address=address, type=type, **kw))


def assert_ours(exc: BaseException) -> None:
    """Only the project's own exception types may come out of the adapter."""
    assert not isinstance(exc, ModbusException), repr(exc)
    assert type(exc).__module__.startswith("apc_gateway."), type(exc)


@pytest.fixture
async def make() -> AsyncIterator[Callable[..., ModbusAdapter]]:
    made: list[ModbusAdapter] = []

    def factory(
        port: int,
        reads: Sequence[ModbusPoint] = (),
        writes: Sequence[ModbusPoint] = (),
        *,
        clock: Callable[[], float] = time.monotonic,
        **settings: object,
    ) -> ModbusAdapter:
        opts: dict[str, object] = {
            "host": "127.0.0.1",
            "timeout_s": 1.0,
            "reconnect_initial_s": 0.2,
        }
        opts.update(settings)
        adapter = ModbusAdapter(
            ModbusSettings(port=port, **opts),  # type: ignore[arg-type]
            reads,
            writes,
            clock=clock,
        )
        made.append(adapter)
        return adapter

    yield factory
    for adapter in made:
        await adapter.close()


# ---------------------------------------------------------------------- decoding


async def test_reads_all_types_word_orders_scale_offset(plc, make) -> None:
    plc.put("holding", 0, "f", 12.5)  # big word order (plant default here)
    plc.put("holding", 2, "f", -3.25, "little")  # per-register override
    plc.put("holding", 4, "h", -1234)  # int16, scale 0.1, offset 5
    plc.put("holding", 5, "H", 60000)  # uint16, scale 0.01
    plc.put("holding", 6, "i", -100000)  # int32 big
    plc.put("holding", 8, "I", 3_000_000_000, "little")  # uint32 little
    plc.put("input", 0, "f", 0.1)
    plc.bits["coil"][0:4] = [True, False, True, True]
    plc.bits["discrete"][17] = True
    reads = [
        pt("f_big", "holding", 0),
        pt("f_little", "holding", 2, word_order="little"),
        pt("i16", "holding", 4, "int16", scale=0.1, offset=5.0),
        pt("u16", "holding", 5, "uint16", scale=0.01),
        pt("i32", "holding", 6, "int32"),
        pt("u32", "holding", 8, "uint32", word_order="little"),
        pt("ir", "input", 0, scale=2.0, offset=-1.0),
        pt("c0", "coil", 0, "bool"),
        pt("c1", "coil", 1, "bool"),
        pt("c3", "coil", 3, "bool"),
        pt("d17", "discrete", 17, "bool"),
    ]
    adapter = make(plc.port, reads)
    assert isinstance(adapter, FieldbusAdapter)
    await adapter.connect()
    assert adapter.connected
    reading = await adapter.read()

    got = {k: v.value for k, v in reading.values.items()}
    assert list(got) == [p.name for p in reads]  # every signal, in the given order
    assert all(v.quality is Quality.GOOD and v.detail == "" for v in reading.values.values())
    assert got["f_big"] == 12.5
    assert got["f_little"] == -3.25
    assert got["i16"] == pytest.approx(-1234 * 0.1 + 5.0)
    assert got["u16"] == pytest.approx(600.0)
    assert got["i32"] == -100000
    assert got["u32"] == 3_000_000_000
    assert got["ir"] == pytest.approx(plc.decode("f", plc.encode("f", 0.1)) * 2.0 - 1.0)
    assert (got["c0"], got["c1"], got["c3"], got["d17"]) == (1.0, 0.0, 1.0, 1.0)
    assert reading.started <= reading.finished
    assert adapter.stats.requests == 4  # coil, discrete, holding, input blocks
    assert adapter.stats.rtt_last_s > 0


async def test_plant_default_little_word_order(plc, make) -> None:
    plc.put("holding", 0, "f", 7.75, "little")
    plc.put("holding", 2, "f", 7.75, "big")
    reads = [pt("plant", "holding", 0), pt("override", "holding", 2, word_order="big")]
    adapter = make(plc.port, reads, word_order="little")
    await adapter.connect()
    reading = await adapter.read()
    assert reading.values["plant"].value == 7.75
    assert reading.values["override"].value == 7.75


async def test_non_finite_float_is_bad(plc, make) -> None:
    plc.put("holding", 0, "f", math.nan)
    plc.put("holding", 2, "f", math.inf)
    plc.put("holding", 4, "f", 1.0)
    reads = [pt("nan", "holding", 0), pt("inf", "holding", 2), pt("ok", "holding", 4)]
    adapter = make(plc.port, reads)
    await adapter.connect()
    values = (await adapter.read()).values
    for name in ("nan", "inf"):
        assert values[name].quality is Quality.BAD
        assert "not a finite number" in values[name].detail
        assert math.isnan(values[name].value)
    assert values["ok"].quality is Quality.GOOD


# ---------------------------------------------------------------------- blocks


async def test_block_grouping_one_request_per_block(plc, make) -> None:
    reads = [
        pt("h0", "holding", 0),
        pt("h2", "holding", 2),  # contiguous with h0
        pt("h10", "holding", 10),  # gap of 6 > max_gap 4: new block
        pt("i0", "input", 0, "uint16"),
        pt("i1", "input", 1, "uint16"),
        pt("i5", "input", 5, "uint16"),  # gap of 3 <= 4: same block
        pt("c0", "coil", 0, "bool"),
        pt("c40", "coil", 40, "bool"),  # 39 bits gap <= 64 bits
    ]
    adapter = make(plc.port, reads, max_gap=4)
    assert adapter.read_plan == (
        ReadBlock("coil", 0, 41, ("c0", "c40")),
        ReadBlock("holding", 0, 4, ("h0", "h2")),
        ReadBlock("holding", 10, 2, ("h10",)),
        ReadBlock("input", 0, 6, ("i0", "i1", "i5")),
    )
    await adapter.connect()
    for _ in range(3):
        await adapter.read()
    expected = [(1, 0, 41), (3, 0, 4), (3, 10, 2), (4, 0, 6)]
    assert plc.requests == expected * 3
    assert adapter.stats.requests == 12


async def test_max_block_limits_request_size(plc, make) -> None:
    reads = [pt(f"f{i}", "holding", 2 * i) for i in range(5)]  # 10 contiguous registers
    adapter = make(plc.port, reads, max_block=4)
    assert [(b.address, b.count) for b in adapter.read_plan] == [(0, 4), (4, 4), (8, 2)]
    contiguous = make(plc.port, reads, max_gap=0)
    assert [(b.address, b.count) for b in contiguous.read_plan] == [(0, 10)]
    gapped = make(plc.port, [pt("a", "holding", 0), pt("b", "holding", 3)], max_gap=0)
    assert [(b.address, b.count) for b in gapped.read_plan] == [(0, 2), (3, 2)]


async def test_block_over_a_hole_is_split_for_good(
    plc, make, caplog: pytest.LogCaptureFixture
) -> None:
    plc.holes = {("holding", 2), ("holding", 3)}  # the device has no registers there
    plc.put("holding", 0, "f", 1.5)
    plc.put("holding", 4, "f", 2.5)
    adapter = make(plc.port, [pt("a", "holding", 0), pt("b", "holding", 4)])
    await adapter.connect()
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        first = await adapter.read()
        second = await adapter.read()
    for reading in (first, second):
        assert reading.values["a"].value == 1.5 and reading.values["b"].value == 2.5
        assert all(v.quality is Quality.GOOD for v in reading.values.values())
    assert plc.requests == [(3, 0, 6), (3, 0, 2), (3, 4, 2), (3, 0, 2), (3, 4, 2)]
    assert [(b.address, b.count) for b in adapter.read_plan] == [(0, 2), (4, 2)]
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 1


# ---------------------------------------------------------------------- exceptions


async def test_read_exception_response_makes_block_bad(
    plc, make, caplog: pytest.LogCaptureFixture
) -> None:
    plc.put("input", 0, "f", 4.0)
    reads = [pt("h0", "holding", 0), pt("h2", "holding", 2), pt("i0", "input", 0)]
    adapter = make(plc.port, reads)
    await adapter.connect()
    plc.fail[(3, 0)] = 4
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        for _ in range(3):
            reading = await adapter.read()  # the cycle still returns a Reading
            for name in ("h0", "h2"):
                v = reading.values[name]
                assert v.quality is Quality.BAD
                assert v.detail == "exception 4 (SLAVE_DEVICE_FAILURE)"
                assert math.isnan(v.value)
            assert reading.values["i0"].quality is Quality.GOOD
            assert reading.values["i0"].value == 4.0
        del plc.fail[(3, 0)]
        reading = await adapter.read()
    assert all(v.quality is Quality.GOOD for v in reading.values.values())
    assert adapter.stats.exception_responses == 3
    assert adapter.connected  # an exception response is an answer: the link stays
    levels = [r.levelno for r in caplog.records]
    assert levels.count(logging.WARNING) == 1  # on the edge, not once per cycle
    assert levels.count(logging.INFO) == 1  # "answers again"


async def test_write_exception_response_raises_write_refused(plc, make) -> None:
    writes = [pt("u1", "holding", 20), pt("u2", "holding", 22), pt("k", "coil", 5, "bool")]
    adapter = make(plc.port, writes=writes)
    await adapter.connect()
    plc.fail[(16, 20)] = 3
    with pytest.raises(WriteRefusedError) as info:
        await adapter.write({"u1": 1.0, "u2": 2.0, "k": 1.0})
    assert_ours(info.value)
    assert isinstance(info.value, ModbusWriteRefusedError)
    assert info.value.refusals == {"u1": 3, "u2": 3}
    assert "u1" in str(info.value) and "exception 3 (ILLEGAL_DATA_VALUE)" in str(info.value)
    assert plc.writes == [(5, 5, [True])]  # the coil was still written
    assert adapter.connected


# ---------------------------------------------------------------------- writes


async def test_writes_arrive_encoded(plc, make) -> None:
    writes = [
        pt("f_big", "holding", 20),
        pt("f_little", "holding", 22, word_order="little"),
        pt("i16", "holding", 24, "int16", scale=0.01),
        pt("u16", "holding", 25, "uint16", offset=-10.0),
        pt("i32", "holding", 26, "int32"),
        pt("u32", "holding", 30, "uint32", word_order="little"),  # not adjacent
        pt("k10", "coil", 10, "bool"),
        pt("k11", "coil", 11, "bool"),
        pt("k20", "coil", 20, "bool"),
    ]
    adapter = make(plc.port, writes=writes)
    await adapter.connect()
    await adapter.write(
        {
            "k20": True,
            "f_big": 1.5,
            "f_little": -2.75,
            "i16": -1.235,  # raw -123.5 -> -124 (half away from zero)
            "u16": 90.0,  # raw 100
            "i32": -2.5,  # -3
            "u32": 4_000_000_000.0,
            "k10": 1.0,
            "k11": 0.0,
        }
    )
    assert [(fc, address, len(v)) for fc, address, v in plc.writes] == [
        (15, 10, 2),
        (5, 20, 1),
        (16, 20, 8),  # 20..27 in one request
        (16, 30, 2),
    ]
    coils, coil, regs, regs30 = (v for _, _, v in plc.writes)
    assert coils == [True, False] and coil == [True]
    assert plc.decode("f", regs[0:2]) == 1.5
    assert plc.decode("f", regs[2:4], "little") == -2.75
    assert plc.decode("h", regs[4:5]) == -124
    assert plc.decode("H", regs[5:6]) == 100
    assert plc.decode("i", regs[6:8]) == -3
    assert plc.decode("I", regs30, "little") == 4_000_000_000
    assert plc.bits["coil"][10:12] == [True, False] and plc.bits["coil"][20]


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("i16", 32768.0, "does not fit int16"),
        ("i16", -32769.0, "does not fit int16"),
        ("u16", -1.0, "does not fit uint16"),
        ("u16", 65535.6, "does not fit uint16"),
        ("u32", 2.0**32, "does not fit uint32"),
        ("f", math.nan, "not a finite number"),
        ("f", math.inf, "not a finite number"),
        ("i16", -math.inf, "not a finite number"),
        ("f", 1e39, "does not fit a float32"),
        ("k", 0.5, "neither 0 nor 1"),
        ("nope", 1.0, "not a write signal"),
    ],
)
async def test_invalid_command_refused_before_sending(
    plc, make, name: str, value: float, match: str
) -> None:
    writes = [
        pt("f", "holding", 0),
        pt("i16", "holding", 2, "int16"),
        pt("u16", "holding", 3, "uint16"),
        pt("u32", "holding", 4, "uint32"),
        pt("k", "coil", 0, "bool"),
    ]
    adapter = make(plc.port, writes=writes)
    await adapter.connect()
    with pytest.raises(InvalidCommandError, match=match) as info:
        await adapter.write({"f": 1.0, name: value})  # one bad value: nothing at all is sent
    assert isinstance(info.value, ValueError)
    assert info.value.signal == name and str(info.value).startswith(f"{name}: ")
    assert plc.requests == [] and plc.writes == []


# ---------------------------------------------------------------------- connection


async def test_first_connect_fails_then_adapter_connects_by_itself(
    stopped_plc, make, fake_clock, caplog: pytest.LogCaptureFixture
) -> None:
    plc = stopped_plc
    plc.put("holding", 0, "f", 42.0)
    adapter = make(plc.port, [pt("x", "holding", 0)], clock=fake_clock, reconnect_initial_s=0.5)
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        with pytest.raises(NotConnectedError) as info:
            await adapter.connect()  # one attempt, fails
        assert_ours(info.value)
        assert adapter.stats.connect_failures == 1 and not adapter.connected
        with pytest.raises(NotConnectedError, match=r"next attempt in 0\.5 s"):
            await adapter.read()  # inside the backoff: immediate, no attempt
        assert adapter.stats.connect_failures == 1

        await plc.start()
        fake_clock.advance(0.3)
        t0 = time.monotonic()
        with pytest.raises(NotConnectedError):
            await adapter.read()  # still inside the backoff
        assert time.monotonic() - t0 < 0.05  # never blocks the loop for the backoff
        assert adapter.stats.connect_failures == 1
        fake_clock.advance(0.2)
        reading = await adapter.read()  # backoff elapsed: connects by itself
    assert reading.values["x"].value == 42.0
    assert adapter.connected
    assert adapter.stats.reconnects == 0  # the first connection ever
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert len(errors) == 1
    assert any("restored after 0.500 s" in m for m in infos)


async def test_backoff_doubles_up_to_the_cap(
    stopped_plc, make, fake_clock, caplog: pytest.LogCaptureFixture
) -> None:
    adapter = make(
        stopped_plc.port,
        [pt("x", "holding", 0)],
        clock=fake_clock,
        reconnect_initial_s=0.125,  # binary fractions: exact clock arithmetic
        reconnect_max_s=0.5,
    )
    intervals = []
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        with pytest.raises(NotConnectedError):
            await adapter.connect()
        for _ in range(5):
            waited = 0.0
            while True:
                failures = adapter.stats.connect_failures
                with pytest.raises(NotConnectedError):
                    await adapter.read()
                if adapter.stats.connect_failures > failures:
                    break  # this read made an attempt
                fake_clock.advance(0.03125)
                waited += 0.03125
            intervals.append(waited)
    assert intervals == [0.125, 0.25, 0.5, 0.5, 0.5]
    levels = [r.levelno for r in caplog.records]
    assert levels.count(logging.ERROR) == 1  # once, when the fault starts
    assert levels.count(logging.DEBUG) == 5  # one per further failed attempt, not per cycle


async def test_server_stopped_mid_run_then_restarted(
    plc, make, fake_clock, caplog: pytest.LogCaptureFixture
) -> None:
    plc.put("holding", 0, "f", 1.0)
    adapter = make(plc.port, [pt("x", "holding", 0)], clock=fake_clock, timeout_s=2.0)
    await adapter.connect()
    assert (await adapter.read()).values["x"].value == 1.0
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        await plc.stop()
        t0 = time.monotonic()
        with pytest.raises(FieldbusError) as info:
            await adapter.read()
        assert time.monotonic() - t0 < 1.0  # noticed at once, not after the 2 s timeout
        assert_ours(info.value)
        assert not adapter.connected
        with pytest.raises(NotConnectedError):
            await adapter.read()  # inside the backoff
        plc.put("holding", 0, "f", 2.0)
        await plc.start()  # same port
        fake_clock.advance(0.2)
        assert (await adapter.read()).values["x"].value == 2.0
    assert adapter.stats.reconnects == 1
    assert plc.connections == 2  # before the stop, and after the restart
    levels = [r.levelno for r in caplog.records]
    assert levels.count(logging.ERROR) == 1
    assert levels.count(logging.INFO) == 1


async def test_connection_lost_during_request_fails_fast(plc, make) -> None:
    adapter = make(plc.port, [pt("x", "holding", 0)], timeout_s=3.0)
    await adapter.connect()
    plc.delays.append(5.0)
    task = asyncio.create_task(adapter.read())
    while not plc.requests:
        await asyncio.sleep(0.001)
    t0 = time.monotonic()
    await plc.stop()
    with pytest.raises(FieldbusError) as info:
        await task
    assert time.monotonic() - t0 < 1.0
    assert not isinstance(info.value, FieldbusTimeout)
    assert "connection lost" in str(info.value)
    assert_ours(info.value)


async def test_late_reply_never_answers_the_next_request(plc, make) -> None:
    # pymodbus' server stamps a reply it delayed with the transaction id of the *latest*
    # request on that connection: without a reconnect after the timeout, the late reply
    # (sequence 1) would be accepted as the answer of the next request.
    plc.counter = 0
    reads = [pt("seq", "holding", 0, "uint16"), pt("f", "holding", 2)]
    plc.put("holding", 2, "f", 9.5)
    adapter = make(plc.port, reads, timeout_s=0.3)
    await adapter.connect()
    # t = 0: request 1, answered at 0.4 (0.1 s late); t = 0.3: timeout, request 2 answered
    # at 0.5: the late reply comes in the middle of request 2.
    plc.delays.extend([0.4, 0.2])
    with pytest.raises(FieldbusTimeout) as info:
        await adapter.read()
    assert isinstance(info.value, TimeoutError)
    assert_ours(info.value)
    reading = await adapter.read()  # reconnects at once (first fault after healthy)
    assert reading.values["seq"].value == 2  # its own reply, not the late one (1)
    assert reading.values["f"].value == 9.5
    assert adapter.stats.timeouts == 1 and adapter.stats.reconnects == 1
    assert plc.connections == 2
    assert (await adapter.read()).values["seq"].value == 3


async def test_mute_device_does_not_cost_a_timeout_every_cycle(plc, make, fake_clock) -> None:
    adapter = make(plc.port, [pt("x", "holding", 0)], clock=fake_clock, timeout_s=0.1)
    await adapter.connect()
    plc.delay_all = 10.0  # accepts connections, never answers
    with pytest.raises(FieldbusTimeout):
        await adapter.read()
    with pytest.raises(FieldbusTimeout):
        await adapter.read()  # one immediate reconnect + request
    sent = len(plc.requests)
    t0 = time.monotonic()
    with pytest.raises(NotConnectedError):
        await adapter.read()  # then backoff: immediate refusal
    assert time.monotonic() - t0 < 0.05
    assert len(plc.requests) == sent == 2
    plc.delay_all = 0.0
    fake_clock.advance(0.2)
    await adapter.read()
    assert adapter.stats.timeouts == 2


async def test_malformed_reply_resets_the_connection(plc, make) -> None:
    plc.put("holding", 0, "f", 3.0)
    adapter = make(plc.port, [pt("x", "holding", 0)])
    await adapter.connect()
    plc.mangle_reply = lambda pdu: ReadHoldingRegistersResponse(
        registers=[1], dev_id=pdu.dev_id, transaction_id=pdu.transaction_id
    )
    # refused by the framing check before pymodbus parses it
    with pytest.raises(FieldbusError, match="reply with 2 data bytes, expected 4") as info:
        await adapter.read()
    assert_ours(info.value)
    assert adapter.stats.protocol_errors == 1
    assert (await adapter.read()).values["x"].value == 3.0  # on a new connection
    assert plc.connections == 2


async def test_one_request_in_flight(plc, make) -> None:
    reads = [pt("a", "holding", 0), pt("b", "input", 0)]
    adapter = make(plc.port, reads, [pt("w", "holding", 10)])
    await adapter.connect()
    plc.delay_all = 0.01
    await asyncio.gather(
        adapter.read(), adapter.write({"w": 1.0}), adapter.read(), adapter.write({"w": 2.0})
    )
    assert len(plc.requests) == 6
    assert plc.max_inflight == 1


async def test_close_is_idempotent_and_final_until_connect(plc, make) -> None:
    adapter = make(plc.port, [pt("x", "holding", 0)])
    await adapter.connect()
    await adapter.close()
    await adapter.close()
    assert not adapter.connected
    with pytest.raises(NotConnectedError, match="closed"):
        await adapter.read()
    await adapter.connect()
    await adapter.read()


async def test_close_aborts_a_request_in_flight(plc, make) -> None:
    adapter = make(plc.port, [pt("x", "holding", 0)], timeout_s=3.0)
    await adapter.connect()
    plc.delays.append(5.0)
    task = asyncio.create_task(adapter.read())
    while not plc.requests:
        await asyncio.sleep(0.001)
    await adapter.close()
    with pytest.raises(NotConnectedError):
        await asyncio.wait_for(task, 1.0)


async def test_no_library_exception_escapes(stopped_plc, make) -> None:
    adapter = make(stopped_plc.port, [pt("x", "holding", 0)], [pt("w", "holding", 0)])
    raised: list[BaseException] = []
    for op in (adapter.connect, adapter.read, lambda: adapter.write({"w": 1.0})):
        try:
            await op()
        except Exception as exc:
            raised.append(exc)
    unreachable = make(1, [pt("x", "holding", 0)], host="name.invalid")  # type: ignore[arg-type]
    try:
        await unreachable.connect()
    except Exception as exc:
        raised.append(exc)
    assert len(raised) == 4
    for exc in raised:
        assert isinstance(exc, NotConnectedError)
        assert_ours(exc)


# ---------------------------------------------------------------------- construction


def test_settings_from_config_and_validation() -> None:
    plant = ModbusPlant(
        protocol="modbus", host="plc", port=1502, device_id=7, timeout_s=0.3, word_order="little"
    )
    s = ModbusSettings.from_config(plant)
    assert (s.host, s.port, s.device_id, s.timeout_s, s.word_order) == (
        "plc",
        1502,
        7,
        0.3,
        "little",
    )
    assert (s.reconnect_initial_s, s.reconnect_max_s, s.max_block, s.max_gap) == (
        0.2,
        10.0,
        120,
        4,
    )
    for bad in ({"max_block": 126}, {"timeout_s": 0.0}, {"reconnect_max_s": 0.1}, {"port": 0}):
        with pytest.raises(ValueError):
            ModbusSettings(host="plc", **bad)  # type: ignore[arg-type]


def test_adapter_rejects_inconsistent_points() -> None:
    s = ModbusSettings(host="plc")
    with pytest.raises(ValueError, match="twice"):
        ModbusAdapter(s, [pt("a", "holding", 0), pt("a", "holding", 2)], [])
    with pytest.raises(ValueError, match="read-only"):
        ModbusAdapter(s, [], [pt("a", "input", 0)])
    with pytest.raises(ValueError, match="overlap"):
        ModbusAdapter(s, [], [pt("a", "holding", 0), pt("b", "holding", 1, "uint16")])

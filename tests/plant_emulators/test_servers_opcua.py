"""A real asyncua client against the emulator's OPC UA server (NoSecurity) on 127.0.0.1.

One server for the module (``Server.init()`` takes about 1.3 s); every test restores
what it changed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator

import pytest
import pytest_asyncio
from asyncua import Client, ua
from asyncua.ua import uaerrors

from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant
from plant_emulators.servers.signal_map import StatusBit

pytestmark = pytest.mark.asyncio(loop_scope="module")

NS_URI = "urn:apc-gateway:plant-emulator:drone"
D = ua.VariantType.Double


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def emu() -> AsyncIterator[PlantEmulator]:
    runner = PlantRunner(make_plant("drone"), speed=20, heartbeat_timeout=0)
    emulator = PlantEmulator(runner, opcua="opc.tcp://127.0.0.1:0/apc/drone")
    await emulator.start()
    yield emulator
    await emulator.stop()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def client(emu: PlantEmulator) -> AsyncIterator[Client]:
    c = Client(emu.opcua_endpoint, timeout=2)
    await c.connect()
    yield c
    await c.disconnect()


@pytest_asyncio.fixture(autouse=True, loop_scope="module")
async def restore(emu: PlantEmulator) -> AsyncIterator[None]:
    yield
    emu.clear("all")
    emu.runner.write_many({"u_x": 0.0, "u_y": 0.0, "u_z": 0.0, "u_yaw": 0.0})


def node(client: Client, name: str, ns: int = 2) -> object:
    return client.get_node(f"ns={ns};s=drone.{name}")


async def test_address_space_mirrors_the_signal_map(emu, client) -> None:
    ns = await client.get_namespace_index(NS_URI)
    assert ns == 2 == emu.opcua.namespace_index
    obj = client.get_node(f"ns={ns};s=drone")
    children = {(await c.read_browse_name()).Name: c for c in await obj.get_children()}
    sm = emu.runner.signal_map
    assert set(children) == set(sm.names)
    expect_type = {"float32": D, "uint16": ua.VariantType.UInt16, "bool": ua.VariantType.Boolean}
    for sig in sm:
        var = children[sig.name]
        assert var.nodeid == ua.NodeId(sig.node, ns)
        assert await var.read_data_type_as_variant_type() == expect_type[sig.dtype]
        access = await var.read_attribute(ua.AttributeIds.AccessLevel)
        writable = bool(access.Value.Value & ua.AccessLevel.CurrentWrite.mask)
        assert writable == sig.writable, sig.name


async def test_read_measurements_write_commands_drone_moves(emu, client, wait_until) -> None:
    x, u_x, t = node(client, "x"), node(client, "u_x"), node(client, "plant_time")
    t0 = await t.read_value()
    await u_x.write_value(ua.Variant(0.5, D))
    assert emu.runner.read("u_x") == 0.5
    assert await u_x.read_value() == 0.5

    async def moved() -> bool:
        return await x.read_value() > 0.01

    await wait_until(moved)
    assert await node(client, "u_x_applied").read_value() == 0.5
    assert await t.read_value() > t0
    # a batched cycle: read_values / write_values
    values = await client.read_values([x, node(client, "y"), node(client, "status")])
    assert values[1] == 0.0 and isinstance(values[2], int)
    await client.write_values(
        [node(client, "u_y"), node(client, "heartbeat")],
        [ua.Variant(0.25, D), ua.Variant(1, ua.VariantType.UInt16)],
    )
    assert emu.runner.read("u_y") == 0.25 and emu.runner.heartbeat_armed


async def test_refused_writes_give_bad_status(emu, client) -> None:
    with pytest.raises(uaerrors.BadNotWritable):
        await node(client, "x").write_value(ua.Variant(1.0, D))
    with pytest.raises(uaerrors.BadNotWritable):
        await node(client, "status").write_value(ua.Variant(0, ua.VariantType.UInt16))
    for bad in (1.5, -2.0, math.nan, math.inf):
        with pytest.raises(uaerrors.BadOutOfRange):
            await node(client, "u_x").write_value(ua.Variant(bad, D))
    with pytest.raises(uaerrors.BadOutOfRange):
        await node(client, "mode_request").write_value(ua.Variant(7, ua.VariantType.UInt16))
    with pytest.raises(uaerrors.BadTypeMismatch):
        await node(client, "u_x").write_value(ua.Variant(1, ua.VariantType.Int32))
    # the whole request is refused: nothing of it applied
    with pytest.raises(uaerrors.BadOutOfRange):
        await client.write_values(
            [node(client, "u_x"), node(client, "u_y")], [ua.Variant(0.3, D), ua.Variant(5.0, D)]
        )
    assert emu.runner.read("u_x") == 0.0
    with pytest.raises(uaerrors.BadNodeIdUnknown):
        await node(client, "nope").read_value()


async def test_fault_nan_freeze_exception(emu, client, wait_until) -> None:
    x, yaw = node(client, "x"), node(client, "yaw")
    emu.inject("nan:yaw")
    assert math.isnan(await yaw.read_value())
    assert await node(client, "status").read_value() & StatusBit.SENSOR_FAULT
    await node(client, "u_x").write_value(ua.Variant(1.0, D))
    emu.inject("freeze:x")
    frozen = await x.read_value()
    await asyncio.sleep(0.1)
    assert await x.read_value() == frozen and emu.runner.plant.values()["x"] != frozen
    emu.inject("exception:4")
    dv = await x.read_data_value(raise_on_bad_status=False)
    assert dv.StatusCode.value == ua.StatusCodes.BadDeviceFailure
    with pytest.raises(uaerrors.BadDeviceFailure):
        await node(client, "u_x").write_value(ua.Variant(0.0, D))
    emu.clear("all")
    assert await x.read_value() != frozen
    assert math.isfinite(await yaw.read_value())


async def test_fault_delay_and_silence(emu) -> None:
    async with Client(emu.opcua_endpoint, timeout=0.3) as c:
        x = node(c, "x")
        emu.inject("delay:150")
        t0 = time.monotonic()
        await x.read_value()
        assert time.monotonic() - t0 >= 0.15
        emu.clear("delay")
        emu.inject("silence:0.8")
        with pytest.raises(asyncio.TimeoutError):
            await x.read_value()
        await asyncio.sleep(0.8)
        assert math.isfinite(await x.read_value())  # service restored, same session


async def test_fault_drop(emu, wait_until) -> None:
    c = Client(emu.opcua_endpoint, timeout=0.5)
    await c.connect()
    try:
        assert math.isfinite(await node(c, "x").read_value())
        emu.inject("drop")
        with pytest.raises(Exception):  # noqa: B017 - the connection is gone
            await asyncio.sleep(0.05)
            await node(c, "x").read_value()
    finally:
        with contextlib.suppress(Exception):
            await c.disconnect()
    async with Client(emu.opcua_endpoint, timeout=1) as c2:  # a new connection works
        assert math.isfinite(await node(c2, "x").read_value())

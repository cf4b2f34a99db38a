"""OpcUaAdapter against the emulator's real asyncua server on 127.0.0.1 (free ports).

Servers are module-scoped (an asyncua ``Server.init`` takes about 1.3 s): one plain
(NoSecurity, anonymous) quadtank emulator, one secure one (Basic256Sha256
SignAndEncrypt, user + password, trust list holding the gateway certificate made by
:func:`apc_gateway.certs.create_client_certificate`). The reconnection test starts its
own server twice on a fixed port. Backoff is driven by an injected clock: nothing sleeps
for time to pass.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import shutil
import socket
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio
from asyncua import ua
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from apc_gateway.certs import create_client_certificate
from apc_gateway.config.models import OpcUaPlant, OpcUaSecurity, SecretRef
from apc_gateway.fieldbus import (
    FieldbusAdapter,
    FieldbusError,
    FieldbusTimeout,
    NotConnectedError,
    OpcUaAdapter,
    OpcUaCommandError,
    OpcUaNodeError,
    OpcUaPoint,
    OpcUaSecurityError,
    OpcUaWriteRefusedError,
    Quality,
    WriteRefusedError,
)
from plant_emulators.servers.certs import make_self_signed_certificate
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.opcua_server import OpcUaSecurity as ServerSecurity
from plant_emulators.servers.opcua_server import application_uri_for
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(60)]

LOGGER = "apc_gateway.fieldbus.opcua"
NSU = "urn:apc-gateway:plant-emulator:quadtank"
CLIENT_URI = "urn:apc-gateway:test:gateway"
PASSWORD = "s3cret-Pa55"
TEST_NS = "urn:apc-gateway:test:extra"

READS = ["y1", "y2", "v1_applied", "v2_applied", "y1_sp", "y2_sp", "mode_request", "status"]
WRITES = ["v1", "v2", "heartbeat", "mode_request", "alarm_reset"]


class FakeClock:
    """A settable monotonic clock (s) for ``OpcUaAdapter(clock=...)``."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def points(names: Sequence[str], fmt: str = "s=quadtank.{}") -> list[OpcUaPoint]:
    return [OpcUaPoint(n, fmt.format(n)) for n in names]


def plant(endpoint: str, **kw: Any) -> OpcUaPlant:
    opts: dict[str, Any] = {
        "protocol": "opcua",
        "endpoint": endpoint,
        "namespace_uri": NSU,
        "timeout_s": 1.0,
        "reconnect_initial_s": 0.2,
        "reconnect_max_s": 1.0,
    }
    opts.update(kw)
    return OpcUaPlant(**opts)


def assert_ours(exc: BaseException) -> None:
    """Only the project's own exception types may come out of the adapter."""
    assert not isinstance(exc, ua.UaError), repr(exc)
    assert type(exc).__module__.startswith("apc_gateway."), type(exc)


@dataclass
class Extra:
    """Variables added to the plain server for the types the emulator has not."""

    uncertain: Any
    int16: Any
    float_: Any
    text: Any


async def add_extra_nodes(emu: PlantEmulator) -> Extra:
    # The emulator serves only Double/UInt16/Boolean plant signals, always Good or Bad;
    # these plain asyncua variables in a namespace of their own cover the rest.
    server = emu.opcua._server  # test access to the emulator's asyncua Server
    assert server is not None
    ns = await server.register_namespace(TEST_NS)
    obj = await server.nodes.objects.add_object(ua.NodeId("test", ns), ua.QualifiedName("test", ns))

    async def var(name: str, value: Any, vt: ua.VariantType) -> Any:
        node = await obj.add_variable(
            ua.NodeId(f"test.{name}", ns), ua.QualifiedName(name, ns), ua.Variant(value, vt)
        )
        await node.set_writable()
        return node

    extra = Extra(
        uncertain=await var("uncertain", 1.5, ua.VariantType.Double),
        int16=await var("int16", 0, ua.VariantType.Int16),
        float_=await var("float", 0.0, ua.VariantType.Float),
        text=await var("text", "hello", ua.VariantType.String),
    )
    await extra.uncertain.write_value(
        ua.DataValue(
            ua.Variant(1.5, ua.VariantType.Double),
            StatusCode=ua.StatusCode(ua.StatusCodes.UncertainLastUsableValue),
        )
    )
    return extra


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def emu() -> AsyncIterator[PlantEmulator]:
    runner = PlantRunner(make_plant("quadtank"), speed=1, heartbeat_timeout=0)
    emulator = PlantEmulator(runner, opcua="opc.tcp://127.0.0.1:0/apc/quadtank")
    await emulator.start()
    try:
        yield emulator
    finally:
        await emulator.stop()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def extra(emu: PlantEmulator) -> Extra:
    return await add_extra_nodes(emu)


@dataclass(frozen=True)
class Pki:
    root: Path
    client_cert: Path
    client_key: Path
    server_cert: Path
    other_server_cert: Path
    rogue_cert: Path
    rogue_key: Path
    server_trust: Path  # trust_dir holding the server certificate
    wrong_trust: Path  # trust_dir holding another certificate


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    root = tmp_path_factory.mktemp("pki")
    client_cert, client_key = root / "client-cert.der", root / "client-key.pem"
    create_client_certificate(client_cert, client_key, application_uri=CLIENT_URI)
    rogue_cert, rogue_key = root / "rogue-cert.der", root / "rogue-key.pem"
    create_client_certificate(rogue_cert, rogue_key, application_uri=CLIENT_URI)
    server = make_self_signed_certificate(
        root / "server", "plant-emulator", application_uri=application_uri_for("quadtank")
    )
    other = make_self_signed_certificate(
        root / "other", "impostor", application_uri=application_uri_for("quadtank")
    )
    for d in ("trusted-clients", "server-trust", "wrong-trust"):
        (root / d).mkdir()
    shutil.copy(client_cert, root / "trusted-clients" / "gateway.der")
    shutil.copy(server.certificate, root / "server-trust" / "plant.pem")
    shutil.copy(other.certificate, root / "wrong-trust" / "impostor.pem")
    # the gateway's file of the server certificate, as an operator would copy it (DER)
    pem = x509.load_pem_x509_certificate(server.certificate.read_bytes())
    server_der = root / "server-cert.der"
    server_der.write_bytes(pem.public_bytes(serialization.Encoding.DER))
    return Pki(
        root,
        client_cert,
        client_key,
        server_der,
        other.certificate,
        rogue_cert,
        rogue_key,
        root / "server-trust",
        root / "wrong-trust",
    )


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def secure_emu(pki: Pki) -> AsyncIterator[PlantEmulator]:
    security = ServerSecurity(
        certificate=pki.root / "server" / "plant-emulator.pem",
        private_key=pki.root / "server" / "plant-emulator.key.pem",
        trusted_certificates=pki.root / "trusted-clients",
        users={"operator": PASSWORD},
    )
    runner = PlantRunner(make_plant("quadtank"), speed=1, heartbeat_timeout=0)
    emulator = PlantEmulator(
        runner, opcua="opc.tcp://127.0.0.1:0/apc/secure", opcua_security=security
    )
    await emulator.start()
    try:
        yield emulator
    finally:
        await emulator.stop()


@pytest_asyncio.fixture(loop_scope="module")
async def make() -> AsyncIterator[Callable[..., OpcUaAdapter]]:
    made: list[OpcUaAdapter] = []

    def factory(
        p: OpcUaPlant,
        reads: Sequence[OpcUaPoint] = (),
        writes: Sequence[OpcUaPoint] = (),
        **kw: Any,
    ) -> OpcUaAdapter:
        adapter = OpcUaAdapter(p, reads, writes, **kw)
        made.append(adapter)
        return adapter

    try:
        yield factory
    finally:
        for adapter in made:
            await adapter.close()


def secure(pki: Pki, **kw: Any) -> OpcUaSecurity:
    opts: dict[str, Any] = {
        "mode": "SignAndEncrypt",
        "certificate": "client-cert.der",
        "private_key": SecretRef(file="client-key.pem"),
        "server_certificate": "server-cert.der",
        "username": "operator",
        "password": SecretRef(env="APC_TEST_OPCUA_PASSWORD"),
        "application_uri": CLIENT_URI,
    }
    opts.update(kw)
    return OpcUaSecurity(**opts)


@pytest.fixture
def password_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("APC_TEST_OPCUA_PASSWORD", PASSWORD)


# --------------------------------------------------------------------- construction
async def test_it_is_a_fieldbus_adapter() -> None:
    adapter = OpcUaAdapter(plant("opc.tcp://127.0.0.1:4840"), points(READS), points(WRITES))
    assert isinstance(adapter, FieldbusAdapter)
    assert not adapter.connected


@pytest.mark.parametrize(
    "node",
    ["quadtank.y1", "ns=x;s=a", "ns=70000;s=a", "i=abc", "g=not-a-guid", "srv=1;s=a", ""],
)
async def test_bad_node_id_syntax_is_refused_when_built(node: str) -> None:
    with pytest.raises(ValueError, match="node id"):
        OpcUaAdapter(plant("opc.tcp://127.0.0.1:4840"), [OpcUaPoint("y1", node)], [])


async def test_duplicate_names_are_refused() -> None:
    with pytest.raises(ValueError, match="twice"):
        OpcUaAdapter(plant("opc.tcp://127.0.0.1:4840"), points(["y1", "y1"]), [])


# -------------------------------------------------------------------------- reading
async def test_one_batched_read_returns_every_value_good(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint), points(READS), points(WRITES))
    await adapter.connect()
    assert adapter.connected
    assert adapter.stats.namespace_index == emu.opcua.namespace_index
    before = adapter.stats.requests
    reading = await adapter.read()
    assert adapter.stats.requests == before + 1  # one Read service call per cycle
    assert reading.meta["requests"] == 1.0
    assert list(reading.values) == READS
    assert reading.started <= reading.finished
    for name, sv in reading.values.items():
        assert sv.quality is Quality.GOOD, (name, sv)
        assert sv.value == pytest.approx(float(emu.runner.read(name)), abs=1e-3), name


async def test_node_id_forms_resolve_to_the_same_nodes(emu, make) -> None:
    ns = emu.opcua.namespace_index
    reads = [
        OpcUaPoint("literal", f"ns={ns};s=quadtank.y1_sp"),
        OpcUaPoint("by_uri", f"nsu={NSU};s=quadtank.y1_sp"),
        OpcUaPoint("default_ns", "s=quadtank.y1_sp"),
        OpcUaPoint("ns0", "ns=0;i=2259"),  # Server_ServerStatus_State (Int32 enum)
    ]
    adapter = make(plant(emu.opcua_endpoint), reads, [])
    reading = await adapter.read()
    vals = {n: sv.value for n, sv in reading.values.items()}
    assert vals["literal"] == vals["by_uri"] == vals["default_ns"]
    assert reading.values["ns0"].quality is Quality.GOOD and vals["ns0"] == 0.0  # Running


async def test_bad_and_uncertain_statuses_map_to_quality(emu, extra, make) -> None:
    reads = [
        *points(["y1", "y2"]),
        OpcUaPoint("unc", f"nsu={TEST_NS};s=test.uncertain"),
        OpcUaPoint("text", f"nsu={TEST_NS};s=test.text"),
    ]
    adapter = make(plant(emu.opcua_endpoint), reads, [])
    reading = await adapter.read()
    assert reading.values["unc"].quality is Quality.UNCERTAIN
    assert reading.values["unc"].value == 1.5
    assert reading.values["unc"].detail == "UncertainLastUsableValue"
    assert reading.values["text"].quality is Quality.BAD
    assert "not a number (String)" in reading.values["text"].detail
    emu.inject("exception:4")
    try:
        reading = await adapter.read()  # the server answers, with Bad values: no exception
    finally:
        emu.clear("all")
    for name in ("y1", "y2"):
        sv = reading.values[name]
        assert sv.quality is Quality.BAD and math.isnan(sv.value)
        assert sv.detail == "BadDeviceFailure"
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD


async def test_unknown_node_fails_the_connect_with_a_clear_message(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint), [OpcUaPoint("y1", "s=quadtank.nope")], [])
    with pytest.raises(OpcUaNodeError, match=r"y1 \(s=quadtank.nope\): BadNodeIdUnknown"):
        await adapter.connect()
    assert not adapter.connected


async def test_namespace_missing_on_the_server_is_reported(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint, namespace_uri="urn:nobody"), points(["y1"]), [])
    with pytest.raises(OpcUaNodeError, match="namespace 'urn:nobody' is not on the server"):
        await adapter.connect()


# -------------------------------------------------------------------------- writing
async def test_typed_writes_arrive_in_one_request(emu, extra, make) -> None:
    more = [
        OpcUaPoint("i16", f"nsu={TEST_NS};s=test.int16"),
        OpcUaPoint("f32", f"nsu={TEST_NS};s=test.float"),
    ]
    adapter = make(plant(emu.opcua_endpoint), [], [*points(WRITES), *more])
    await adapter.connect()
    before = adapter.stats.requests
    await adapter.write(
        {
            "v1": 3.25,  # Double
            "v2": 1.5,
            "heartbeat": 65534.6,  # UInt16, rounded half away from zero
            "mode_request": 1.4,  # UInt16 -> 1
            "alarm_reset": 1.0,  # Boolean
            "i16": -2.5,  # Int16 -> -3
            "f32": 0.1,  # Float
        }
    )
    assert adapter.stats.requests == before + 1
    r = emu.runner
    assert r.read("v1") == 3.25 and r.read("v2") == 1.5
    assert r.read("heartbeat") == 65535 and r.read("mode_request") == 1
    assert r.read("alarm_reset") is True
    assert await extra.int16.read_value() == -3
    assert await extra.float_.read_value() == pytest.approx(0.1, rel=1e-6)
    await adapter.write({"mode_request": 0, "alarm_reset": 0})


async def test_out_of_range_write_is_refused_by_the_server(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint), [], points(["v1", "v2"]))
    await adapter.write({"v1": 2.0, "v2": 2.0})
    with pytest.raises(OpcUaWriteRefusedError) as info:
        await adapter.write({"v1": 11.0, "v2": 3.0})  # range 0..10 V
    err = info.value
    assert isinstance(err, WriteRefusedError) and isinstance(err, FieldbusError)
    assert err.refusals == {"v1": "BadOutOfRange", "v2": "BadOutOfRange"}
    assert err.whole_request
    assert "BadOutOfRange" in str(err) and "v1" in str(err)
    assert emu.runner.read("v2") == 2.0  # all or nothing
    assert adapter.connected and adapter.stats.write_refusals == 1
    await adapter.write({"v1": 2.5})  # the session is fine


async def test_not_finite_and_out_of_type_range_are_refused_before_sending(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint), [], points(["v1", "heartbeat", "alarm_reset"]))
    await adapter.connect()
    before = adapter.stats.requests
    for cmds, match in [
        ({"v1": math.nan}, "v1: nan is not a finite number"),
        ({"v1": math.inf, "heartbeat": 1}, "v1: inf is not a finite number"),
        ({"heartbeat": 65536.0}, r"heartbeat: .* does not fit UInt16 \[0, 65535\]"),
        ({"heartbeat": -0.6}, "does not fit UInt16"),
        ({"alarm_reset": 0.5}, "neither 0 nor 1"),
        ({"nope": 1.0}, "nope: not a write signal"),
    ]:
        with pytest.raises(OpcUaCommandError, match=match) as info:
            await adapter.write(cmds)
        assert isinstance(info.value, ValueError)
    assert adapter.stats.requests == before  # nothing went out
    assert info.value.signal == "nope"


async def test_writing_a_string_node_fails_the_connect(emu, extra, make) -> None:
    adapter = make(plant(emu.opcua_endpoint), [], [OpcUaPoint("t", f"nsu={TEST_NS};s=test.text")])
    with pytest.raises(OpcUaNodeError, match="cannot take a number"):
        await adapter.connect()


# ---------------------------------------------------------------- faults, reconnection
async def test_timeout_gives_fieldbus_timeout_and_a_new_session(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint, timeout_s=0.2), points(["y1"]), [])
    await adapter.read()
    emu.inject("silence")
    try:
        t0 = time.perf_counter()
        with pytest.raises(FieldbusTimeout, match=r"no answer to read within 0\.2 s") as info:
            await adapter.read()
        assert time.perf_counter() - t0 < 0.5
        assert_ours(info.value)
        assert adapter.stats.timeouts == 1 and not adapter.connected
    finally:
        emu.clear("all")
    # the first attempt after a healthy period is immediate: this read reconnects
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD
    assert adapter.stats.reconnects == 1


async def test_dropped_connection_is_reopened_at_once(emu, make) -> None:
    adapter = make(plant(emu.opcua_endpoint), points(["y1"]), [])
    await adapter.read()
    emu.drop_connections()
    await asyncio.sleep(0.05)  # let the transports close
    assert not adapter.connected
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD
    assert adapter.stats.reconnects == 1


async def test_failed_first_connect_backs_off_then_connects_and_survives_a_restart(
    make, caplog
) -> None:
    port = free_port()
    endpoint = f"opc.tcp://127.0.0.1:{port}/apc/quadtank"
    clock = FakeClock()
    adapter = make(
        plant(endpoint, reconnect_initial_s=0.5, reconnect_max_s=2.0),
        points(["y1"]),
        points(["v1"]),
        clock=clock,
    )
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    with pytest.raises(NotConnectedError, match="connection refused") as info:
        await adapter.connect()
    assert_ours(info.value)
    # inside the backoff interval: refused at once, without an attempt
    t0 = time.perf_counter()
    for call in (adapter.read(), adapter.write({"v1": 1.0})):
        with pytest.raises(NotConnectedError, match=r"next attempt in 0\.5 s"):
            await call
    assert time.perf_counter() - t0 < 0.05
    assert adapter.stats.connect_failures == 1
    clock.advance(0.5)
    with pytest.raises(NotConnectedError, match="connection refused"):
        await adapter.read()  # one attempt, refused: the interval doubles
    with pytest.raises(NotConnectedError, match=r"next attempt in 1 s"):
        await adapter.read()
    assert adapter.stats.connect_failures == 2
    errors = [r for r in caplog.records if r.name == LOGGER and r.levelno >= logging.ERROR]
    assert len(errors) == 1  # logged on the edge

    runner = PlantRunner(make_plant("quadtank"), speed=1, heartbeat_timeout=0)
    first = PlantEmulator(runner, opcua=endpoint)
    await first.start()
    try:
        clock.advance(1.0)
        caplog.clear()
        assert (await adapter.read()).values["y1"].quality is Quality.GOOD  # by itself
        assert any("communication restored" in r.message for r in caplog.records)
        await adapter.write({"v1": 1.0})
        assert runner.read("v1") == 1.0
    finally:
        await first.stop()
    # the server goes away mid-run
    with pytest.raises(FieldbusError) as info:
        await adapter.read()
    assert_ours(info.value)
    assert not adapter.connected
    second = PlantEmulator(
        PlantRunner(make_plant("quadtank"), speed=1, heartbeat_timeout=0), opcua=endpoint
    )
    await second.start()
    try:
        reading = None
        for _ in range(5):  # at most a few backoff intervals of the fake clock
            clock.advance(2.0)
            with contextlib.suppress(NotConnectedError):
                reading = await adapter.read()
                break
        assert reading is not None and reading.values["y1"].quality is Quality.GOOD
        assert adapter.connected and adapter.stats.reconnects == 1
    finally:
        await adapter.close()
        await second.stop()
    with pytest.raises(NotConnectedError, match="closed"):
        await adapter.read()


async def test_connect_attempt_that_outlasts_the_timeout_goes_on_in_the_background(
    emu, make
) -> None:
    adapter = make(plant(emu.opcua_endpoint, timeout_s=0.05), points(["y1"]), [])
    emu.inject("delay:150")  # holds plant reads: the node type read at connect too
    try:
        with pytest.raises(NotConnectedError, match="goes on in the background"):
            await adapter.read()  # returns after timeout_s, not after the connect
    finally:
        emu.clear("all")
    for _ in range(100):
        if adapter.connected:
            break
        await asyncio.sleep(0.01)
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD
    assert adapter.stats.connect_failures == 0
    # the finished background attempt is not taken again once that session is lost:
    # the next call reconnects (it used to say "adapter closed", issue 10)
    emu.drop_connections()
    await asyncio.sleep(0.05)
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD
    assert adapter.stats.reconnects == 1


# -------------------------------------------------------------------------- security
async def test_created_client_certificate_is_accepted_by_the_server(
    secure_emu, pki, make, password_env
) -> None:
    p = plant(secure_emu.opcua_endpoint, security=secure(pki), require_security=True)
    adapter = make(p, points(["y1"]), points(["v1"]), base_dir=pki.root)
    await adapter.connect()
    assert adapter.stats.security == "Basic256Sha256 SignAndEncrypt, user 'operator'"
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD
    await adapter.write({"v1": 1.25})
    assert secure_emu.runner.read("v1") == 1.25


async def test_server_certificate_in_the_trust_dir_is_accepted(
    secure_emu, pki, make, password_env
) -> None:
    sec = secure(pki, server_certificate=None, trust_dir=str(pki.server_trust))
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=sec), points(["y1"]), [], base_dir=pki.root
    )
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD


async def test_server_certificate_not_in_the_trust_dir_is_refused(
    secure_emu, pki, make, password_env
) -> None:
    sec = secure(pki, server_certificate=None, trust_dir=str(pki.wrong_trust))
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=sec), points(["y1"]), [], base_dir=pki.root
    )
    with pytest.raises(OpcUaSecurityError, match="server certificate not trusted: neither it"):
        await adapter.connect()


async def test_wrong_pinned_server_certificate_is_refused_before_any_secure_channel(
    secure_emu, pki, make, password_env
) -> None:
    sec = secure(pki, server_certificate=str(pki.other_server_cert))
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=sec), points(["y1"]), [], base_dir=pki.root
    )
    t0 = time.perf_counter()
    with pytest.raises(OpcUaSecurityError) as info:
        await adapter.connect()
    assert time.perf_counter() - t0 < 0.5  # refused by us, not by a server timeout
    msg = str(info.value)
    assert "server certificate not trusted: it is not the pinned certificate" in msg
    assert str(pki.other_server_cert) in msg and "SHA-256" in msg


async def test_wrong_password_is_refused_and_retried_only_after_the_backoff(
    secure_emu, pki, make, monkeypatch
) -> None:
    monkeypatch.setenv("APC_TEST_OPCUA_PASSWORD", "guess")
    clock = FakeClock()
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=secure(pki)),
        points(["y1"]),
        [],
        base_dir=pki.root,
        clock=clock,
    )
    with pytest.raises(OpcUaSecurityError) as info:
        await adapter.read()
    msg = str(info.value)
    assert "the server refused the user 'operator': BadUserAccessDenied" in msg
    assert "wrong user name or password" in msg
    assert isinstance(info.value, FieldbusError)
    with pytest.raises(NotConnectedError, match=r"BadUserAccessDenied.*next attempt in"):
        await adapter.read()
    assert adapter.stats.connect_failures == 1
    monkeypatch.setenv("APC_TEST_OPCUA_PASSWORD", PASSWORD)  # the operator fixes it
    clock.advance(0.2)
    assert (await adapter.read()).values["y1"].quality is Quality.GOOD


async def test_client_certificate_unknown_to_the_server_is_refused(
    secure_emu, pki, make, password_env
) -> None:
    sec = secure(pki, certificate="rogue-cert.der", private_key=SecretRef(file="rogue-key.pem"))
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=sec), points(["y1"]), [], base_dir=pki.root
    )
    with pytest.raises(
        OpcUaSecurityError, match="refused our client certificate: BadCertificateUntrusted"
    ):
        await adapter.connect()


async def test_no_security_endpoint_is_refused_when_security_is_required(
    emu, pki, make, password_env
) -> None:
    p = plant(emu.opcua_endpoint, security=secure(pki), require_security=True)
    adapter = make(p, points(["y1"]), [], base_dir=pki.root)
    with pytest.raises(OpcUaSecurityError) as info:
        await adapter.connect()
    assert (
        "security is required (require_security = true) but the server offers only "
        "NoSecurity" in str(info.value)
    )
    assert not adapter.connected


async def test_unsecured_client_is_refused_by_a_secure_only_server(secure_emu, make) -> None:
    adapter = make(plant(secure_emu.opcua_endpoint), points(["y1"]), [])
    with pytest.raises(
        OpcUaSecurityError, match=r"offers no NoSecurity endpoint .*Basic256Sha256 SignAndEncrypt"
    ):
        await adapter.connect()


async def test_badly_protected_key_and_missing_password_are_clear_refusals(
    secure_emu, pki, make, monkeypatch, tmp_path
) -> None:
    key = tmp_path / "key.pem"
    key.write_bytes(pki.client_key.read_bytes())
    key.chmod(0o644)
    sec = secure(pki, certificate=str(pki.client_cert), private_key=SecretRef(file=str(key)))
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=sec), points(["y1"]), [], base_dir=pki.root
    )
    with pytest.raises(OpcUaSecurityError) as info:
        await adapter.connect()
    assert f"{key}: readable by group or others (mode 0644); run: chmod 600 {key}" in str(
        info.value
    )
    monkeypatch.delenv("APC_TEST_OPCUA_PASSWORD", raising=False)
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=secure(pki)),
        points(["y1"]),
        [],
        base_dir=pki.root,
    )
    with pytest.raises(
        OpcUaSecurityError, match="environment variable APC_TEST_OPCUA_PASSWORD is not set"
    ):
        await adapter.connect()


async def test_a_refusal_is_logged_once_and_again_when_its_reason_changes(
    secure_emu, pki, make, monkeypatch, caplog
) -> None:
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    clock = FakeClock()
    adapter = make(
        plant(secure_emu.opcua_endpoint, security=secure(pki)),
        points(["y1"]),
        [],
        base_dir=pki.root,
        clock=clock,
    )
    monkeypatch.setenv("APC_TEST_OPCUA_PASSWORD", "guess")
    for _ in range(2):
        with pytest.raises(OpcUaSecurityError, match="BadUserAccessDenied"):
            await adapter.connect()
    monkeypatch.delenv("APC_TEST_OPCUA_PASSWORD")
    with pytest.raises(OpcUaSecurityError, match="is not set"):
        await adapter.connect()
    errors = [r.message for r in caplog.records if r.name == LOGGER and r.levelno == logging.ERROR]
    assert len(errors) == 2
    assert "BadUserAccessDenied" in errors[0] and "is not set" in errors[1]

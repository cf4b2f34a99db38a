"""The secure OPC UA mode: Basic256Sha256 SignAndEncrypt, trust list, user + password."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator

import pytest
import pytest_asyncio
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.ua import uaerrors

from plant_emulators.servers.certs import CertificatePair
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.opcua_server import OpcUaSecurity
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

pytestmark = pytest.mark.asyncio(loop_scope="module")

CLIENT_URI = "urn:apc-gateway:test-client"  # as in conftest's certificates


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def emu(opcua_certs) -> AsyncIterator[PlantEmulator]:
    security = OpcUaSecurity(
        certificate=opcua_certs.server.certificate,
        private_key=opcua_certs.server.private_key,
        trusted_certificates=opcua_certs.trust_dir,
        users={"operator": "s3cret"},
    )
    runner = PlantRunner(make_plant("drone"), speed=20, heartbeat_timeout=0)
    emulator = PlantEmulator(
        runner, opcua="opc.tcp://127.0.0.1:0/apc/drone", opcua_security=security
    )
    await emulator.start()
    yield emulator
    await emulator.stop()


async def connect(
    emu: PlantEmulator, cert: CertificatePair | None, user: str | None, password: str | None
) -> Client:
    client = Client(emu.opcua_endpoint, timeout=2)
    client.application_uri = CLIENT_URI
    if cert is not None:
        await client.set_security(
            SecurityPolicyBasic256Sha256,
            str(cert.certificate),
            str(cert.private_key),
            mode=ua.MessageSecurityMode.SignAndEncrypt,
        )
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    try:
        await client.connect()
    except BaseException:
        with contextlib.suppress(Exception):
            await client.disconnect()
        raise
    return client


async def test_trusted_certificate_and_right_password_connect(emu, opcua_certs) -> None:
    client = await connect(emu, opcua_certs.client, "operator", "s3cret")
    try:
        x = client.get_node("ns=2;s=drone.x")
        assert await x.read_value() == 0.0
        await client.get_node("ns=2;s=drone.u_z").write_value(
            ua.Variant(0.1, ua.VariantType.Double)
        )
        assert emu.runner.read("u_z") == pytest.approx(0.1)
    finally:
        await client.disconnect()


async def test_wrong_password_is_refused(emu, opcua_certs) -> None:
    with pytest.raises(uaerrors.BadUserAccessDenied):
        await connect(emu, opcua_certs.client, "operator", "wrong")
    with pytest.raises(uaerrors.BadUserAccessDenied):
        await connect(emu, opcua_certs.client, "intruder", "s3cret")


async def test_anonymous_is_refused_on_the_secure_channel(emu, opcua_certs) -> None:
    with pytest.raises(uaerrors.BadIdentityTokenRejected):
        await connect(emu, opcua_certs.client, None, None)


async def test_untrusted_client_certificate_is_refused(emu, opcua_certs) -> None:
    with pytest.raises(uaerrors.BadCertificateUntrusted):
        await connect(emu, opcua_certs.untrusted, "operator", "s3cret")


async def test_no_security_connection_is_refused(emu, monkeypatch) -> None:
    # the server offers no NoSecurity endpoint: a conforming client gives up ...
    endpoints = await Client(emu.opcua_endpoint, timeout=2).connect_and_get_server_endpoints()
    assert {(e.SecurityPolicyUri.rsplit("#")[-1], e.SecurityMode) for e in endpoints} == {
        ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt)
    }
    with pytest.raises(ua.UaError, match="No matching endpoints"):
        await connect(emu, None, "operator", "s3cret")
    # ... and a client that ignores the endpoint list is refused by the server when it
    # activates a session on the unsecured channel, even with the right password
    real = Client.find_endpoint

    def any_endpoint(eps, mode, uri):
        try:
            return real(eps, mode, uri)
        except ua.UaError:
            return eps[0]

    monkeypatch.setattr(Client, "find_endpoint", staticmethod(any_endpoint))
    with pytest.raises(uaerrors.BadUserAccessDenied):
        await connect(emu, None, "operator", "s3cret")

"""The OPC UA adapter against node-opcua, a server asyncua did not write (issue 10, defect 9).

node-opcua refuses the secure channel of an untrusted client certificate with a
ServiceFault (``BadSecurityChecksFailed``) as the answer to OpenSecureChannel; asyncua 2.1
decoded it as an OpenSecureChannelResponse, logged a traceback and failed the handshake
with a bare ``AssertionError``, so the gateway said ``the session handshake failed:
AssertionError()``. Now the refusal gives the documented hint about our certificate.

Runs when Node.js and node-opcua are installed (``cd tests/faults/node && npm install``);
skipped otherwise. The server takes a few seconds to start (it makes its certificate).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import pytest_asyncio

from apc_gateway.certs import create_client_certificate
from apc_gateway.config.models import OpcUaPlant, OpcUaSecurity, SecretRef
from apc_gateway.fieldbus import FieldbusError, FieldbusTimeout, Quality
from apc_gateway.fieldbus.opcua import OpcUaAdapter, OpcUaPoint, OpcUaSecurityError

NODE_DIR = Path(__file__).resolve().parent / "node"
PASSWORD = "s3cret-Pa55"
CLIENT_URI = "urn:apc-gateway:test:gateway"


def _node_opcua() -> str | None:
    node = shutil.which("node")
    if node is None or not (NODE_DIR / "node_modules" / "node-opcua").is_dir():
        return None
    return node


NODE = _node_opcua()
pytestmark = [
    pytest.mark.skipif(
        NODE is None, reason="needs node and node-opcua: cd tests/faults/node && npm install"
    ),
    pytest.mark.timeout(90),
    pytest.mark.asyncio(loop_scope="module"),
]


@dataclass
class NodeServer:
    endpoint: str
    certificate: Path


@contextlib.asynccontextmanager
async def node_server(pki: Path, trust: Path | None) -> AsyncIterator[NodeServer]:
    args = [NODE or "node", str(NODE_DIR / "server.js"), "--port", "0", "--pki", str(pki)]
    if trust is not None:
        args += ["--trust", str(trust)]
    proc = await asyncio.create_subprocess_exec(
        *args,
        cwd=NODE_DIR,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "APC_TEST_OPCUA_PASSWORD": PASSWORD},
    )
    try:
        assert proc.stdout is not None
        ready = await asyncio.wait_for(_ready_line(proc.stdout), 60)
        yield NodeServer(
            f"opc.tcp://127.0.0.1:{ready['port']}/apc/quadtank", Path(str(ready["certificate"]))
        )
    finally:
        if proc.returncode is None:
            proc.terminate()
            try:
                await asyncio.wait_for(proc.wait(), 10)
            except TimeoutError:
                proc.kill()
                await proc.wait()


async def _ready_line(stdout: asyncio.StreamReader) -> dict[str, object]:
    """The server's JSON line (node-opcua prints its own warnings on stdout too)."""
    while line := await stdout.readline():
        if line.startswith(b'{"port"'):
            return dict(json.loads(line))
    raise AssertionError("the node-opcua server exited before it listened")


def _adapter(
    server: NodeServer,
    certs: Path,
    name: str,
    monkeypatch: pytest.MonkeyPatch,
    timeout_s: float = 1.0,
) -> OpcUaAdapter:
    monkeypatch.setenv("APC_TEST_OPCUA_PASSWORD", PASSWORD)
    security = OpcUaSecurity(
        certificate=str(certs / f"{name}.der"),
        private_key=SecretRef(file=str(certs / f"{name}-key.pem")),
        server_certificate=str(server.certificate),
        username="operator",
        password=SecretRef(env="APC_TEST_OPCUA_PASSWORD"),
        application_uri=CLIENT_URI,
    )
    plant = OpcUaPlant(
        protocol="opcua",
        endpoint=server.endpoint,
        namespace_uri="urn:apc-gateway:plant-emulator:quadtank",
        timeout_s=timeout_s,
        reconnect_initial_s=0.01,
        reconnect_max_s=0.02,
        security=security,
        require_security=True,
    )
    return OpcUaAdapter(plant, [OpcUaPoint("y1", "s=quadtank.y1")], [])


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two client certificates: ``trusted`` (given to the server) and ``stranger``."""
    root = tmp_path_factory.mktemp("node-opcua")
    for name in ("trusted", "stranger"):
        create_client_certificate(
            root / f"{name}.der", root / f"{name}-key.pem", application_uri=CLIENT_URI
        )
    return root


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def server(certs: Path) -> AsyncIterator[NodeServer]:
    async with node_server(certs / "pki", trust=certs / "trusted.der") as srv:
        yield srv


async def test_untrusted_client_certificate_gets_the_certificate_hint(
    server: NodeServer, certs: Path, monkeypatch: pytest.MonkeyPatch, caplog
) -> None:
    adapter = _adapter(server, certs, "stranger", monkeypatch)
    try:
        with pytest.raises(OpcUaSecurityError) as info:
            await adapter.connect()
    finally:
        await adapter.close()
    text = str(info.value)
    assert "the server refused our client certificate: BadSecurityChecksFailed" in text
    assert f"add {certs / 'stranger.der'} to the server's trusted certificates" in text
    assert "AssertionError" not in text
    # no traceback from asyncua (it used to log NotEnoughData with one)
    assert not [r for r in caplog.records if r.exc_info and r.name.startswith("asyncua")]


async def test_trusted_client_certificate_connects_and_reads(
    server: NodeServer, certs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    adapter = _adapter(server, certs, "trusted", monkeypatch)
    try:
        await adapter.connect()
        reading = await adapter.read()
    finally:
        await adapter.close()
    assert reading.values["y1"].quality is Quality.GOOD
    assert reading.values["y1"].value == 5.48
    assert adapter.stats.security == "Basic256Sha256 SignAndEncrypt, user 'operator'"


async def test_reply_racing_the_timeout_is_a_timeout_with_node_opcua(
    server: NodeServer, certs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Defect 1 against a server asyncua did not write (it was seen once there too).

    The event loop is blocked for 0.35 s right after the request went out: node-opcua
    answers meanwhile, and the reply and the 0.25 s deadline are handled in one loop
    iteration, which makes asyncua raise CancelledWithResultError every time.
    """
    adapter = _adapter(server, certs, "trusted", monkeypatch, timeout_s=0.25)
    loop = asyncio.get_running_loop()
    outcomes = []
    try:
        for _ in range(3):
            for _ in range(20):  # a session (again: a timeout gives it up)
                try:
                    await adapter.read()
                    break
                except FieldbusError:
                    await asyncio.sleep(0.05)
            loop.call_soon(time.sleep, 0.35)
            try:
                await adapter.read()
                outcomes.append("read")
            except FieldbusTimeout:
                outcomes.append("timeout")
    finally:
        await adapter.close()
    assert outcomes == ["timeout"] * 3
    assert adapter.stats.stray_cancellations == 3

"""Fixtures of the plant-emulator server tests (helpers are fixtures: no conftest imports)."""

from __future__ import annotations

import asyncio
import shutil
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from plant_emulators.servers.certs import CertificatePair, make_self_signed_certificate
from plant_emulators.servers.opcua_server import application_uri_for

CLIENT_URI = "urn:apc-gateway:test-client"


class FakeClock:
    """A settable monotonic clock for `PlantRunner(clock=...)`."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> float:
        self.t += dt
        return self.t


@pytest.fixture
def fake_clock() -> FakeClock:
    return FakeClock()


async def _wait_until(
    predicate: Callable[[], Awaitable[bool]], timeout: float = 2.0, interval: float = 0.01
) -> float:
    """Poll an async predicate until it is true; return the seconds it took."""
    t0 = time.monotonic()
    while True:
        if await predicate():
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"condition not met within {timeout} s")
        await asyncio.sleep(interval)


@pytest.fixture(scope="session")
def wait_until() -> Callable[..., Awaitable[float]]:
    """``await wait_until(async_predicate, timeout=2.0)``: poll until true."""
    return _wait_until


@dataclass(frozen=True)
class Certs:
    """Certificates of the secure OPC UA tests."""

    server: CertificatePair
    client: CertificatePair
    untrusted: CertificatePair
    trust_dir: Path


@pytest.fixture(scope="session")
def opcua_certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    root = tmp_path_factory.mktemp("pki")
    server = make_self_signed_certificate(
        root / "server", "plant-emulator", application_uri=application_uri_for("drone")
    )
    client = make_self_signed_certificate(root / "client", "gateway", application_uri=CLIENT_URI)
    untrusted = make_self_signed_certificate(root / "rogue", "rogue", application_uri=CLIENT_URI)
    trust = root / "trusted"
    trust.mkdir()
    shutil.copy(client.certificate, trust / "gateway.pem")
    return Certs(server, client, untrusted, trust)

"""TLS, mTLS and access control of the shipped Zenoh configurations, with real sessions.

A CA, the gateway's certificate and two client certificates (CN=operator, CN=viewer) are
generated with ``cryptography`` in ``tmp_path``; ``deploy/zenoh/*.json5`` are copied with
their certificate paths and the gateway's address rewritten. The gateway is a real
:class:`ZenohSink` under a running control loop (fake PLC) opened with
``gateway-tls-acl.json5``. Every session and task is closed in a ``finally``.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import ipaddress
import json
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from apc_gateway.config import load_loop_config
from apc_gateway.config.models import CommandsConfig, PersistenceConfig
from apc_gateway.fieldbus.base import Reading, SignalValue
from apc_gateway.runtime import ControlLoop, Mode, SignalPlan
from apc_gateway.telemetry.records import command_key, events_key, telemetry_key
from apc_gateway.telemetry.zenoh_sink import (
    TelemetryError,
    ZenohListener,
    ZenohSettings,
    ZenohSink,
)

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy" / "zenoh"
CONFIG = ROOT / "configs" / "quadtank-modbus.toml"
SITE = "plant1"
SPEED = 50.0  # the loop file's 1 s period runs every 20 ms
TLS_DIR = "/etc/apc-gateway/tls/"  # where the shipped files expect the certificates
GATEWAY_ADDRESS = "tls/gateway.example:7447"  # what the shipped client files connect to


# --------------------------------------------------------------------------------------
# a small PKI
# --------------------------------------------------------------------------------------
def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write(directory: Path, stem: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey):
    (directory / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (directory / f"{stem}-key.pem").write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )


def _ca(cn: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(_name(cn))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def _leaf(
    cn: str, ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, *, server: bool
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
    )
    if server:
        builder = builder.add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
    return builder.sign(ca_key, hashes.SHA256()), key


@dataclass(frozen=True)
class Setup:
    """Rewritten copies of the shipped configs, next to a fresh PKI."""

    port: int
    gateway: Path
    operator: Path
    viewer: Path
    directory: Path

    def client_config(self, name: str, **tls: Any) -> zenoh.Config:
        """A client config like the shipped ones, with other TLS settings."""
        config = zenoh.Config.from_file(str(self.operator))
        for key in ("enable_mtls", "connect_certificate", "connect_private_key"):
            config.insert_json5(f"transport/link/tls/{key}", "null")
        for key, value in tls.items():
            config.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
        return config


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("pki")
    tls = directory / "tls"
    tls.mkdir()
    ca, ca_key = _ca("apc test CA")
    _write(tls, "ca", ca, ca_key)
    _write(tls, "gateway", *_leaf("gateway", ca, ca_key, server=True))
    _write(tls, "operator", *_leaf("operator", ca, ca_key, server=False))
    _write(tls, "viewer", *_leaf("viewer", ca, ca_key, server=False))
    _write(tls, "intruder", *_leaf("intruder", ca, ca_key, server=False))  # same CA, other CN
    rogue_ca, rogue_key = _ca("rogue CA")  # a CN=operator certificate from another CA
    _write(tls, "rogue", *_leaf("operator", rogue_ca, rogue_key, server=False))
    return directory


@pytest.fixture
def setup(pki: Path, tmp_path: Path, port: int) -> Setup:
    # The gateway's file gets *relative* certificate paths (the sink resolves them against
    # the file's directory); the clients' absolute ones (zenoh would take them relative to
    # the working directory) and the test's address.
    text = (DEPLOY / "gateway-tls-acl.json5").read_text()
    assert TLS_DIR in text
    gateway = pki / f"gateway-{port}.json5"
    gateway.write_text(text.replace(TLS_DIR, "tls/"))
    out = {}
    for name in ("operator", "viewer"):
        text = (DEPLOY / f"{name}.json5").read_text()
        assert TLS_DIR in text and GATEWAY_ADDRESS in text
        path = tmp_path / f"{name}.json5"
        path.write_text(
            text.replace(TLS_DIR, f"{pki}/tls/").replace(GATEWAY_ADDRESS, f"tls/127.0.0.1:{port}")
        )
        out[name] = path
    return Setup(port, gateway, out["operator"], out["viewer"], pki)


# --------------------------------------------------------------------------------------
# the gateway: a control loop on a fake PLC, published by a sink with the TLS/ACL config
# --------------------------------------------------------------------------------------
class FakePlc:
    """The registers of a quadruple-tank PLC; outputs jitter so they never look frozen."""

    def __init__(self, plan: SignalPlan) -> None:
        self.plan = plan
        self.values = {
            "y1": 5.48,
            "y2": 3.67,
            "y1:sp": 5.48,
            "y2:sp": 3.67,
            "v1": 2.5,
            "v2": 2.5,
            "v1:applied": 2.5,
            "v2:applied": 2.5,
            ":mode": 0.0,
            ":ack": 0.0,
        }
        self.reads = 0
        self.connected = False

    async def connect(self) -> None:
        self.connected = True

    async def read(self) -> Reading:
        self.reads += 1
        t = self.reads / SPEED
        jitter = 1e-3 if self.reads % 2 else -1e-3
        values = {
            n: SignalValue(self.values[n] + (jitter if n in self.plan.outputs else 0.0))
            for n in self.plan.reads
        }
        return Reading(values, t, t)

    async def write(self, commands: Mapping[str, float]) -> None:
        for name, value in commands.items():
            self.values[name] = value
            if name in self.plan.applied:
                self.values[self.plan.applied[name]] = value

    async def close(self) -> None:
        self.connected = False


@dataclass
class Seen:
    """What one client received (zenoh threads append, the test reads)."""

    telemetry: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, stream: str, payload: bytes) -> None:
        with self.lock:
            getattr(self, stream).append(json.loads(payload))

    def kinds(self) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events]


async def until(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll without blocking the asyncio loop (the control loop runs on it)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return bool(predicate())
        await asyncio.sleep(0.005)
    return True


@contextlib.asynccontextmanager
async def running_gateway(setup: Setup) -> AsyncIterator[ControlLoop]:
    base = load_loop_config(CONFIG)
    telemetry = base.telemetry.model_copy(
        update={
            "config_file": str(setup.gateway),
            "commands": CommandsConfig(enabled=True, allowed_modes=["MONITOR", "AUTO", "HOLD"]),
        }
    )
    cfg = base.model_copy(
        update={"site": SITE, "telemetry": telemetry, "persistence": PersistenceConfig()}
    )
    settings = ZenohSettings(
        mode="peer",
        listen=(f"tls/127.0.0.1:{setup.port}",),  # the loop file's listen replaces the file's
        site=SITE,
        config_file=str(setup.gateway),
    )
    sink = ZenohSink(settings)
    stop = asyncio.Event()
    task: asyncio.Task[None] | None = None
    try:
        loop = ControlLoop(cfg, FakePlc(SignalPlan.from_config(cfg)), sink, speed=SPEED)
        task = asyncio.create_task(loop.run(stop))
        yield loop
    finally:
        stop.set()
        if task is not None:
            await asyncio.wait_for(task, 5.0)
        sink.close()


@contextlib.contextmanager
def operator_session(setup: Setup) -> Any:
    """The operator's raw zenoh session, opened with the shipped operator.json5."""
    session = zenoh.open(zenoh.Config.from_file(str(setup.operator)))
    try:
        yield session
    finally:
        session.close()


def _watch(session: zenoh.Session, seen: Seen) -> list[Any]:
    return [
        session.declare_subscriber(
            telemetry_key(SITE, "quadtank"), lambda s: seen.add("telemetry", s.payload.to_bytes())
        ),
        session.declare_subscriber(
            events_key(SITE, "quadtank"), lambda s: seen.add("events", s.payload.to_bytes())
        ),
    ]


# --------------------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------------------
async def test_operator_commands_viewer_only_watches(setup: Setup) -> None:
    op_seen, viewer_seen = Seen(), Seen()
    alive: list[tuple[str, bool]] = []
    async with running_gateway(setup) as loop:
        # the viewer through apc-gateway's own client (what `tail` uses), config from file
        viewer_settings = ZenohSettings(mode="client", config_file=str(setup.viewer))
        with (
            operator_session(setup) as operator,
            ZenohListener(
                viewer_settings,
                lambda stream, site, lp, payload: viewer_seen.add(stream, payload),
                lambda site, lp, up: alive.append((lp, up)),
                site=SITE,
            ) as viewer,
            contextlib.closing(zenoh.open(zenoh.Config.from_file(str(setup.viewer)))) as rogue,
        ):
            subs = _watch(operator, op_seen)
            op_pub = operator.declare_publisher(command_key(SITE, "quadtank", "setpoint"))
            viewer_pub = rogue.declare_publisher(command_key(SITE, "quadtank", "setpoint"))
            try:
                # both receive telemetry, events and liveliness; both may query the state
                assert await until(lambda: len(op_seen.telemetry) >= 3)
                assert await until(lambda: len(viewer_seen.telemetry) >= 3)
                assert await until(lambda: ("quadtank", True) in alive)
                state = await asyncio.to_thread(viewer.get_state, SITE, "quadtank")
                assert state["loop"] == "quadtank" and state["mode"] == "MONITOR"

                # the gateway's command subscriber is announced to the operator only
                assert await until(lambda: op_pub.matching_status.matching)
                assert viewer_pub.matching_status.matching is False

                # the viewer's (valid) command is denied by the ACL: no callback, no event
                viewer_pub.put(json.dumps({"output": "y1", "value": 7.0}))
                rogue.put(command_key(SITE, "quadtank", "mode"), json.dumps({"mode": "HOLD"}))
                cycles = loop.status.cycles
                assert await until(lambda: loop.status.cycles >= cycles + 5)
                assert loop.commands is not None and loop.commands.accepted == 0
                assert loop.commands.rejected == 0
                assert not [k for k in op_seen.kinds() if k.startswith("command_")]

                # the operator's command is applied
                op_pub.put(json.dumps({"output": "y1", "value": 6.0}))
                operator.put(command_key(SITE, "quadtank", "mode"), json.dumps({"mode": "AUTO"}))
                assert await until(lambda: op_seen.kinds().count("command_applied") == 2)
                assert loop.status.mode is Mode.AUTO
                assert await until(lambda: op_seen.telemetry[-1]["ysp"]["y1"] == 6.0)
                assert await until(lambda: viewer_seen.telemetry[-1]["mode"] == "AUTO")
                assert "command_accepted" in viewer_seen.kinds()  # everyone sees the events
                assert loop.commands.accepted == 2 and loop.commands.rejected == 0
            finally:
                op_pub.undeclare()
                viewer_pub.undeclare()
                for sub in subs:
                    sub.undeclare()


async def test_a_certificate_with_another_common_name_is_allowed_nothing(setup: Setup) -> None:
    tls = setup.directory / "tls"
    intruder_config = setup.client_config(
        "intruder",
        root_ca_certificate=str(tls / "ca.pem"),
        enable_mtls=True,
        connect_certificate=str(tls / "intruder.pem"),
        connect_private_key=str(tls / "intruder-key.pem"),
    )
    op_seen, intruder_seen = Seen(), Seen()
    async with running_gateway(setup) as loop:
        with (
            operator_session(setup) as operator,
            contextlib.closing(zenoh.open(intruder_config)) as intruder,  # mTLS: accepted
        ):
            subs = _watch(operator, op_seen) + _watch(intruder, intruder_seen)
            try:
                assert await until(lambda: len(op_seen.telemetry) >= 5)
                intruder.put(command_key(SITE, "quadtank", "mode"), b'{"mode": "HOLD"}')
                replies = await asyncio.to_thread(
                    lambda: list(intruder.get(f"apc/{SITE}/quadtank/state", timeout=0.5))
                )
                cycles = loop.status.cycles
                assert await until(lambda: loop.status.cycles >= cycles + 5)
            finally:
                for sub in subs:
                    sub.undeclare()
        assert intruder_seen.telemetry == [] and intruder_seen.events == []
        assert [r for r in replies if r.ok is not None] == []
        assert loop.status.mode is Mode.MONITOR
        assert loop.commands is not None and loop.commands.accepted == loop.commands.rejected == 0


def test_operator_put_is_the_only_command_path(pki: Path, setup: Setup) -> None:
    # Without the gateway's loop: a bare sink whose callback records what arrives.
    got: list[str] = []
    settings = ZenohSettings(
        mode="peer",
        listen=(f"tls/127.0.0.1:{setup.port}",),
        site=SITE,
        config_file=str(setup.gateway),
    )
    with ZenohSink(settings) as sink:
        sink.register_loop("quadtank", dict, lambda name, payload, source: got.append(name))
        key = command_key(SITE, "quadtank", "reset_covariance")
        with (
            operator_session(setup) as operator,
            contextlib.closing(zenoh.open(zenoh.Config.from_file(str(setup.viewer)))) as viewer,
        ):
            op_pub = operator.declare_publisher(key)
            try:
                deadline = time.monotonic() + 3
                while not op_pub.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.005)
                for _ in range(20):
                    viewer.put(key, b"{}")
                    viewer.put(command_key(SITE, "quadtank", "mode"), b'{"mode":"AUTO"}')
                    viewer.delete(key)
                op_pub.put(b"{}")  # sent after the viewer's: if theirs passed, they'd be first
                deadline = time.monotonic() + 3
                while not got and time.monotonic() < deadline:
                    time.sleep(0.005)
                time.sleep(0.1)
            finally:
                op_pub.undeclare()
    assert got == ["reset_covariance"]


def test_a_client_without_a_valid_certificate_cannot_connect(setup: Setup) -> None:
    settings = ZenohSettings(
        mode="peer",
        listen=(f"tls/127.0.0.1:{setup.port}",),
        site=SITE,
        config_file=str(setup.gateway),
    )
    tls = setup.directory / "tls"
    with ZenohSink(settings):
        # the shipped viewer config connects (sanity check of the setup)
        zenoh.open(zenoh.Config.from_file(str(setup.viewer))).close()
        attempts = {
            "no client certificate": setup.client_config(
                "none", root_ca_certificate=str(tls / "ca.pem")
            ),
            "CN=operator from another CA": setup.client_config(
                "rogue",
                root_ca_certificate=str(tls / "ca.pem"),
                enable_mtls=True,
                connect_certificate=str(tls / "rogue.pem"),
                connect_private_key=str(tls / "rogue-key.pem"),
            ),
        }
        plain = zenoh.Config()
        plain.insert_json5("mode", '"client"')
        plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{setup.port}"]))
        plain.insert_json5("scouting/multicast/enabled", "false")
        plain.insert_json5("transport/unicast/open_timeout", "1000")
        attempts["plain tcp"] = plain
        for what, config in attempts.items():
            started = time.monotonic()
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                zenoh.open(config).close()
            assert time.monotonic() - started < 5, what


def test_the_gateway_config_accepts_tls_endpoints_only(setup: Setup) -> None:
    settings = ZenohSettings(
        mode="peer",
        listen=(f"tcp/127.0.0.1:{setup.port}",),
        site=SITE,
        config_file=str(setup.gateway),
    )
    with pytest.raises(TelemetryError, match="cannot open a zenoh session"):
        ZenohSink(settings)


def test_config_file_errors_are_telemetry_errors(tmp_path: Path, setup: Setup) -> None:
    missing = ZenohSettings(mode="peer", listen=(), config_file=str(tmp_path / "nope.json5"))
    with pytest.raises(TelemetryError, match="not found"):
        ZenohSink(missing)
    bad = tmp_path / "bad.json5"
    bad.write_text('{ access_control: { enabled: true, subjects: [{ id: "x", cn: ["a"] }] } }')
    with pytest.raises(TelemetryError, match=r"invalid zenoh config file .*unknown field `cn`"):
        ZenohSink(ZenohSettings(mode="peer", listen=(), config_file=str(bad)))
    assert "config=" in ZenohSettings(mode="client", config_file=str(setup.viewer)).describe()
    with pytest.raises(ValueError, match="config_file"):
        ZenohSettings(config_file="  ")

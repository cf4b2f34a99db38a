"""Operator commands over real zenoh loopback sessions (multicast off, 127.0.0.1).

A control loop (quadruple-tank loop file, fake PLC, 20 ms wall period) runs on the test's
asyncio loop and publishes through a real :class:`ZenohSink`; a raw zenoh client puts
commands and listens to the events. Every session and task is closed in a ``finally``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from apc_gateway.config import load_loop_config
from apc_gateway.config.models import CommandsConfig, LoopConfig, PersistenceConfig
from apc_gateway.fieldbus.base import Quality, Reading, SignalValue
from apc_gateway.runtime import ControlLoop, Mode, SignalPlan
from apc_gateway.telemetry.records import command_key, events_key, telemetry_key
from apc_gateway.telemetry.zenoh_sink import ZenohSettings, ZenohSink

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "quadtank-modbus.toml"
SITE = "test-site"
SPEED = 50.0  # the loop file's 1 s period runs every 20 ms


def loop_config(enabled: bool, allowed: list[str] | None = None) -> LoopConfig:
    base = load_loop_config(CONFIG)
    commands = CommandsConfig(
        enabled=enabled, allowed_modes=allowed or ["MONITOR", "MANUAL", "AUTO", "HOLD"]
    )
    telemetry = base.telemetry.model_copy(update={"commands": commands})
    return base.model_copy(
        update={"site": SITE, "telemetry": telemetry, "persistence": PersistenceConfig()}
    )


class FakePlc:
    """The registers of a quadruple-tank PLC; outputs jitter so they never look frozen."""

    def __init__(self, plan: SignalPlan) -> None:
        self.plan = plan
        self.values: dict[str, float] = {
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
        t = self.reads / SPEED  # wall seconds: the loop multiplies by its speed
        jitter = 1e-3 if self.reads % 2 else -1e-3
        values = {
            name: SignalValue(
                self.values[name] + (jitter if name in self.plan.outputs else 0.0), Quality.GOOD
            )
            for name in self.plan.reads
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
class Gateway:
    """A running loop, its sink, and a client session watching its events."""

    loop: ControlLoop
    sink: ZenohSink
    client: zenoh.Session
    events: list[dict[str, Any]] = field(default_factory=list)
    telemetry: list[dict[str, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def key(self, name: str) -> str:
        return command_key(SITE, self.loop.name, name)

    def put(self, name: str, payload: bytes | str | Mapping[str, Any]) -> None:
        if isinstance(payload, Mapping):
            payload = json.dumps(payload)
        self.client.put(self.key(name), payload)

    def kinds(self) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events]

    def of(self, kind: str) -> list[dict[str, Any]]:
        with self.lock:
            return [e for e in self.events if e["kind"] == kind]

    def command_events(self) -> list[dict[str, Any]]:
        with self.lock:
            return [e for e in self.events if e["kind"].startswith("command_")]


async def until(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll `predicate` without blocking the asyncio loop (the control loop runs on it)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return bool(predicate())
        await asyncio.sleep(0.005)
    return True


def _client(port: int) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


@contextlib.asynccontextmanager
async def gateway(
    port: int, *, enabled: bool = True, allowed: list[str] | None = None
) -> AsyncIterator[Gateway]:
    cfg = loop_config(enabled, allowed)
    sink = ZenohSink(ZenohSettings.loopback(port, site=SITE))
    client: zenoh.Session | None = None
    subs: list[Any] = []
    stop = asyncio.Event()
    task: asyncio.Task[None] | None = None
    try:
        client = _client(port)
        loop = ControlLoop(cfg, FakePlc(SignalPlan.from_config(cfg)), sink, speed=SPEED)
        gw = Gateway(loop, sink, client)

        def on_event(sample: zenoh.Sample) -> None:
            with gw.lock:
                gw.events.append(json.loads(sample.payload.to_bytes()))

        def on_telemetry(sample: zenoh.Sample) -> None:
            with gw.lock:
                gw.telemetry.append(json.loads(sample.payload.to_bytes()))

        subs.append(client.declare_subscriber(events_key(SITE, cfg.name), on_event))
        subs.append(client.declare_subscriber(telemetry_key(SITE, cfg.name), on_telemetry))
        task = asyncio.create_task(loop.run(stop))
        assert await until(lambda: len(gw.telemetry) >= 3), "no telemetry from the loop"
        yield gw
    finally:
        stop.set()
        if task is not None:
            await asyncio.wait_for(task, 5.0)
        for sub in subs:
            sub.undeclare()
        if client is not None:
            client.close()
        sink.close()


async def _cycle_passed(gw: Gateway, cycles: int = 3) -> None:
    """Wait until the loop has run `cycles` more cycles (and their telemetry arrived)."""
    target = gw.loop.status.cycles + cycles
    assert await until(lambda: gw.loop.status.cycles >= target)
    assert await until(lambda: bool(gw.telemetry) and gw.telemetry[-1]["cycle"] >= target)


# --------------------------------------------------------------------------------------
# enabled
# --------------------------------------------------------------------------------------
async def test_mode_command_is_accepted_applied_and_attributed(port: int) -> None:
    async with gateway(port) as gw:
        publisher = gw.client.declare_publisher(gw.key("mode"))
        try:
            assert await until(lambda: publisher.matching_status.matching)  # the loop subscribes
            publisher.put(
                json.dumps({"mode": "AUTO", "id": "hmi-1"}),
                source_info=zenoh.SourceInfo(publisher.id, 1),
            )
            assert await until(lambda: bool(gw.of("command_applied")))
        finally:
            publisher.undeclare()
        assert gw.loop.status.mode is Mode.AUTO
        (accepted,) = gw.of("command_accepted")
        assert accepted["severity"] == "info"
        zid = str(gw.client.zid())
        assert accepted["data"] == {
            "command": "mode",
            "mode": "AUTO",
            "id": "hmi-1",
            "by": None,
            "source": zid,
            "who": f"zenoh session {zid}",
        }
        assert gw.of("mode_change")[-1]["data"]["who"] == f"zenoh session {zid}"
        assert gw.kinds().index("command_accepted") < gw.kinds().index("mode_change")
        assert gw.of("mode_change")[-1]["data"]["to"] == "AUTO"
        assert gw.of("command_applied")[-1]["data"]["source"] == str(gw.client.zid())
        assert await until(lambda: gw.telemetry[-1]["mode"] == "AUTO")


async def test_setpoint_command_reaches_the_telemetry(port: int) -> None:
    async with gateway(port) as gw:
        gw.put("setpoint", {"output": "y1", "value": 6.0})
        assert await until(lambda: bool(gw.of("command_applied")))
        accepted = gw.of("command_accepted")[0]["data"]
        assert accepted["source"] is None  # the client declared no SourceInfo
        assert await until(lambda: gw.telemetry[-1]["ysp"]["y1"] == 6.0)
        await _cycle_passed(gw)
        assert gw.telemetry[-1]["ysp"]["y1"] == 6.0  # the PLC register (5.48) did not change
        gw.put("reset_covariance", b"{}")
        assert await until(lambda: len(gw.of("command_applied")) == 2)
        assert await until(lambda: bool(gw.of("covariance_reset")))


@pytest.mark.parametrize(
    ("name", "payload", "reason"),
    [
        ("mode", b'{"mode": "AUTO"', "malformed JSON"),
        ("mode", b"\x00\x01", "malformed JSON"),
        ("setpoint", b'{"output": "y1", "value": 42.0}', "outside the setpoint range [0.5, 9.5]"),
        ("setpoint", b'{"output": "y1", "value": 1e999}', "must be a finite number"),
        ("mode", b'{"mode": "MANUAL"}', "mode MANUAL is not allowed"),
        ("setpoint", b'{"output": "h1", "value": 5.0}', "unknown output 'h1'"),
        ("start", b"{}", "unknown command 'start'"),
        ("mode/now", b'{"mode": "HOLD"}', "unknown command 'mode/now'"),
    ],
)
async def test_invalid_commands_are_rejected_with_reasons(
    port: int, name: str, payload: bytes, reason: str
) -> None:
    async with gateway(port, allowed=["MONITOR", "AUTO", "HOLD"]) as gw:
        gw.client.put(f"apc/{SITE}/{gw.loop.name}/cmd/{name}", payload)
        assert await until(lambda: bool(gw.command_events()))
        await _cycle_passed(gw)
        (event,) = gw.command_events()  # rejected, and nothing applied after it
        assert event["kind"] == "command_rejected" and event["severity"] == "warning"
        assert reason in event["data"]["reason"], event
        assert reason in event["message"]
        assert event["data"]["source"] is None
        assert gw.loop.status.mode is Mode.MONITOR
        assert gw.telemetry[-1]["ysp"]["y1"] == pytest.approx(5.48)


async def test_a_wildcard_put_is_not_a_command_to_every_loop(port: int) -> None:
    async with gateway(port) as gw:
        gw.client.put(f"apc/*/{gw.loop.name}/cmd/mode", b'{"mode": "HOLD"}')
        assert await until(lambda: bool(gw.command_events()))
        await _cycle_passed(gw)
        (event,) = gw.command_events()
        assert event["kind"] == "command_rejected"
        assert "unknown command 'apc/*/quadtank/cmd/mode'" in event["data"]["reason"]
        assert gw.loop.status.mode is Mode.MONITOR


# --------------------------------------------------------------------------------------
# disabled (the default)
# --------------------------------------------------------------------------------------
async def test_disabled_commands_subscribe_nothing(port: int) -> None:
    assert CommandsConfig().enabled is False
    async with gateway(port, enabled=False) as gw:
        publisher = gw.client.declare_publisher(gw.key("mode"))
        try:
            await _cycle_passed(gw)  # telemetry flows, the session is fully up
            assert publisher.matching_status.matching is False  # nobody subscribes to cmd/**
            publisher.put(json.dumps({"mode": "HOLD"}))
            gw.put("setpoint", {"output": "y1", "value": 6.0})
            await _cycle_passed(gw, 5)
        finally:
            publisher.undeclare()
        assert gw.command_events() == []
        assert "mode_change" not in gw.kinds()
        assert gw.loop.status.mode is Mode.MONITOR
        assert gw.telemetry[-1]["ysp"]["y1"] == pytest.approx(5.48)


# --------------------------------------------------------------------------------------
# the sink's command path on its own
# --------------------------------------------------------------------------------------
@pytest.fixture
def client_of(port: int) -> Any:
    sessions: list[zenoh.Session] = []

    def _open() -> zenoh.Session:
        session = _client(port)
        sessions.append(session)
        return session

    try:
        yield _open
    finally:
        for session in sessions:
            session.close()


def _wait(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def test_without_an_asyncio_loop_commands_arrive_on_a_zenoh_thread(
    port: int, client_of: Any, caplog: pytest.LogCaptureFixture
) -> None:
    got: list[tuple[str, bytes, str, str]] = []

    def on_command(name: str, payload: bytes, source: str) -> None:
        got.append((name, payload, source, threading.current_thread().name))
        if name == "boom":
            raise RuntimeError("handler bug")

    with ZenohSink(ZenohSettings.loopback(port, site=SITE)) as sink:
        sink.register_loop("tanks", dict, on_command)
        client = client_of()
        key = command_key(SITE, "tanks", "mode")
        publisher = client.declare_publisher(key)
        try:
            assert _wait(lambda: publisher.matching_status.matching)
            publisher.put(b'{"mode": "AUTO"}')
            publisher.delete()  # not a command: ignored
            with caplog.at_level(logging.ERROR, logger="apc_gateway.telemetry.zenoh_sink"):
                client.put(command_key(SITE, "tanks", "boom"), b"{}")
                assert _wait(lambda: len(got) == 2)
                assert _wait(lambda: any("handler bug" in r.getMessage() for r in caplog.records))
            assert got[0][:3] == ("mode", b'{"mode": "AUTO"}', "")
            assert got[0][3] != threading.current_thread().name
            sink.unregister_loop("tanks")
            assert _wait(lambda: not publisher.matching_status.matching)
            publisher.put(b'{"mode": "HOLD"}')
            time.sleep(0.1)
        finally:
            publisher.undeclare()
        assert len(got) == 2


def test_register_loop_checks_on_command(port: int) -> None:
    with ZenohSink(ZenohSettings.loopback(port, site=SITE)) as sink:
        with pytest.raises(TypeError, match="on_command"):
            sink.register_loop("tanks", dict, "not callable")  # type: ignore[arg-type]
        sink.register_loop("tanks", dict)  # no commands: fine


async def test_a_blocked_asyncio_loop_buffers_a_bounded_number_of_commands(
    port: int, client_of: Any, caplog: pytest.LogCaptureFixture
) -> None:
    got: list[str] = []
    loop_thread = threading.current_thread()

    def on_command(name: str, payload: bytes, source: str) -> None:
        assert threading.current_thread() is loop_thread  # delivered on the asyncio loop
        got.append(payload.decode())

    with ZenohSink(ZenohSettings.loopback(port, site=SITE)) as sink:
        sink.register_loop("tanks", dict, on_command)
        client = client_of()
        key = command_key(SITE, "tanks", "reset_covariance")
        publisher = client.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            assert await until(lambda: publisher.matching_status.matching)
            with caplog.at_level(logging.WARNING, logger="apc_gateway.telemetry.zenoh_sink"):
                # this coroutine does not await: the asyncio loop is blocked meanwhile
                for i in range(200):
                    publisher.put(str(i))
                assert _wait(lambda: any("dropping" in r.getMessage() for r in caplog.records))
                time.sleep(0.2)
                assert got == []
                await until(lambda: len(got) >= 64)
                await asyncio.sleep(0.1)
        finally:
            publisher.undeclare()
        assert got == [str(i) for i in range(64)]  # the first 64, in order
        publisher2 = client.declare_publisher(key)
        try:
            publisher2.put("after")
            assert await until(lambda: got[-1] == "after")  # room again
        finally:
            publisher2.undeclare()

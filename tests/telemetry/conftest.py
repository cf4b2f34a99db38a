"""Fixtures of the telemetry tests: real zenoh sessions on 127.0.0.1, multicast off.

Every session a fixture opens is closed in a ``finally``; helpers are fixtures (no
conftest imports).
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from apc_gateway.telemetry.zenoh_sink import ZenohSettings, ZenohSink

SITE = "test-site"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def port() -> int:
    return _free_port()


@pytest.fixture
def settings(port: int) -> ZenohSettings:
    return ZenohSettings.loopback(port, site=SITE)


@pytest.fixture
def sink(settings: ZenohSettings) -> Iterator[ZenohSink]:
    s = ZenohSink(settings)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def open_client(port: int) -> Iterator[Callable[[], zenoh.Session]]:
    """Open raw zenoh client sessions connected to the sink's listener (all closed after)."""
    sessions: list[zenoh.Session] = []

    def _open() -> zenoh.Session:
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        config.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(config)
        sessions.append(session)
        return session

    try:
        yield _open
    finally:
        for session in sessions:
            session.close()


@pytest.fixture
def client(open_client: Callable[[], zenoh.Session]) -> zenoh.Session:
    return open_client()


@pytest.fixture
def wait_until() -> Callable[..., bool]:
    """Poll `predicate` (every 5 ms) until true or `timeout` s; return its last value."""

    def _wait(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            if predicate():
                return True
            if time.monotonic() > deadline:
                return bool(predicate())
            time.sleep(0.005)

    return _wait


@pytest.fixture
def thread_snapshot() -> Callable[[], set[threading.Thread]]:
    return lambda: set(threading.enumerate())


def cycle_fields(cycle: int = 0, **over: object) -> dict[str, object]:
    """The cycle part of a telemetry record, as the runtime would pass it."""
    fields: dict[str, object] = {
        "cycle": cycle,
        "mode": "AUTO",
        "y": {"h1": 6.1, "h2": 5.9},
        "ysp": {"h1": 6.5, "h2": 6.0},
        "u": {"v1": 3.1, "v2": 2.9},
        "quality": {"h1": "GOOD", "h2": "GOOD", "v1": "GOOD", "v2": "GOOD"},
        "prediction_error": {"h1": 0.01, "h2": -0.02},
        "trace_p": 12.5,
        "resets": 0,
        "latency_ms": 0.42,
        "overruns": 0,
        "noise_std": {"h1": 0.002, "h2": 0.002},
    }
    fields.update(over)
    return fields


@pytest.fixture
def make_cycle() -> Callable[..., dict[str, object]]:
    return cycle_fields

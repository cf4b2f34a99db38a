"""tail(): live lines from a real publisher; the line formats."""

from __future__ import annotations

import asyncio
import io
import json
from collections.abc import Callable
from typing import Any

import pytest
import zenoh

from apc_gateway.telemetry.tail import (
    HEADER,
    format_alive,
    format_event,
    format_telemetry,
    tail,
)
from apc_gateway.telemetry.zenoh_sink import TelemetryError, ZenohSettings, ZenohSink

SITE = "test-site"


async def _publish_until(
    done: asyncio.Task[int], publish: Callable[[int], None], period: float = 0.01
) -> None:
    k = 0
    while not done.done():
        publish(k)
        k += 1
        await asyncio.sleep(period)


async def test_tail_prints_records_from_a_real_publisher(
    sink: ZenohSink, port: int, make_cycle: Any
) -> None:
    sink.register_loop("tanks", dict)
    out = io.StringIO()
    task = asyncio.create_task(
        tail(ZenohSettings.loopback_client(port), SITE, None, out=out, max_records=6)
    )

    def publish(k: int) -> None:
        sink.publish_telemetry("tanks", make_cycle(k, y={"h1": 6.125, "h2": None}))
        if k % 3 == 2:
            sink.publish_event(
                "tanks", {"kind": "covariance_reset", "severity": "warning", "message": f"#{k}"}
            )

    await asyncio.wait_for(_publish_until(task, publish), 10.0)
    assert await task == 0  # an exit status
    lines = out.getvalue().splitlines()
    assert lines[0].startswith(f"# tail apc/{SITE}/*/telemetry apc/{SITE}/*/events")
    assert lines[1] == HEADER and "measured/setpoint" in HEADER and "read-back" in HEADER
    alive = [ln for ln in lines if " ALIVE " in ln]
    assert alive and f"(alive: {SITE}/tanks)" in alive[0]
    records = [ln for ln in lines[2:] if " ALIVE " not in ln]
    assert len(records) == 6
    telemetry = [ln for ln in records if " EVENT " not in ln]
    events = [ln for ln in records if " EVENT " in ln]
    assert telemetry and events
    for line in telemetry:
        assert f"{SITE}/tanks" in line and " AUTO " in line
        assert "y h1 6.125/6.5 h2 -/6" in line
        assert "u v1 3.1 v2 2.9" in line and "e h1 +1.0e-02 h2 -2.0e-02" in line
        assert line.endswith("0.42 ms")
    assert "*** warning covariance_reset: #" in events[0]


async def test_tail_filters_by_loop_and_shows_loops_going(
    sink: ZenohSink, port: int, make_cycle: Any
) -> None:
    sink.register_loop("tanks", dict)
    sink.register_loop("drone", dict)
    out = io.StringIO()
    task = asyncio.create_task(
        tail(ZenohSettings.loopback_client(port), None, "drone", out=out, duration=0.8)
    )
    await asyncio.sleep(0.2)
    for k in range(3):
        sink.publish_telemetry("tanks", make_cycle(k))
        sink.publish_telemetry("drone", make_cycle(k, mode="HOLD"))
        await asyncio.sleep(0.02)
    sink.unregister_loop("drone")
    assert await asyncio.wait_for(task, 5.0) == 0
    lines = out.getvalue().splitlines()[2:]
    assert not any("tanks" in ln for ln in lines)
    assert sum(" HOLD " in ln for ln in lines) == 3
    assert f"{SITE}/drone" in lines[0] and " ALIVE " in lines[0]
    assert " GONE " in lines[-1] and lines[-1].endswith("(alive: none)")


async def test_tail_stops_after_duration_and_reports_malformed_samples(
    sink: ZenohSink, port: int, client: zenoh.Session
) -> None:
    sink.register_loop("tanks", dict)
    out = io.StringIO()
    task = asyncio.create_task(
        tail(ZenohSettings.loopback_client(port), out=out, duration=0.6, colour=True)
    )
    await asyncio.sleep(0.3)
    client.put(f"apc/{SITE}/rogue/telemetry", b"{not json")
    client.put(f"apc/{SITE}/rogue/events", b"[1, 2]")
    sink.publish_event("tanks", {"kind": "fault", "severity": "error", "message": "boom"})
    assert await asyncio.wait_for(task, 5.0) == 0
    text = out.getvalue()
    assert sum(" EVENT " in ln for ln in text.splitlines()) == 1
    assert f"?? malformed telemetry sample from {SITE}/rogue" in text
    assert "?? malformed events sample" in text and "not a JSON object" in text
    assert "\x1b[31;1merror fault: boom\x1b[0m" in text


async def test_tail_refuses_bad_arguments_and_unreachable_gateways(port: int) -> None:
    client = ZenohSettings.loopback_client(port)
    with pytest.raises(ValueError, match="site name"):
        await tail(client, "a/b")
    with pytest.raises(ValueError, match="max_records"):
        await tail(client, max_records=0)
    with pytest.raises(ValueError, match="duration"):
        await tail(client, duration=0)
    with pytest.raises(TelemetryError, match=f"tcp/127.0.0.1:{port}"):
        await tail(client, duration=1)


# --------------------------------------------------------------------------------------
# line formats
# --------------------------------------------------------------------------------------
def test_format_telemetry_survives_missing_and_null_fields() -> None:
    line = format_telemetry({"site": "s", "loop": "l", "y": {"a": None}, "latency_ms": None})
    assert "s/l" in line and "y a -/-" in line and "u -" in line and line.endswith("- ms")
    assert format_telemetry({}).startswith("--:--:--.---")


def test_format_telemetry_flags_bad_quality_and_gaps() -> None:
    rec = {"time": 0, "quality": {"h1": "GOOD", "h2": "BAD", "v1": "UNCERTAIN"}}
    line = format_telemetry(rec, missed=4)
    assert "!quality h2,v1" in line and line.endswith("[4 missed]")


def test_format_event_plain_and_coloured() -> None:
    ev = {"site": "s", "loop": "l", "severity": "info", "kind": "recovery", "message": "ok"}
    assert format_event(ev).endswith("EVENT    *** info recovery: ok")
    assert format_event(ev, colour=True).endswith("\x1b[36minfo recovery: ok\x1b[0m")
    big = {**ev, "data": {"x": "y" * 500}}
    assert format_event(big).endswith("...")
    assert json.dumps({"x": 1}, separators=(",", ":")) in format_event({**ev, "data": {"x": 1}})


def test_format_alive_lists_the_loops_alive() -> None:
    line = format_alive("s", "b", False, 0.0, {"s/a", "s/c"})
    assert "s/b" in line and " GONE " in line and line.endswith("(alive: s/a, s/c)")
    assert format_alive("s", "b", False, 0.0, set()).endswith("(alive: none)")

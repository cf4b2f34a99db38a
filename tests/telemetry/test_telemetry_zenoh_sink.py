"""ZenohSink and ZenohListener against real zenoh sessions on 127.0.0.1 (multicast off)."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import statistics
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import pytest
import zenoh

from apc_gateway.telemetry import TELEMETRY_JSON_SCHEMA, TelemetrySink
from apc_gateway.telemetry.records import EVENT_JSON_SCHEMA
from apc_gateway.telemetry.zenoh_sink import (
    TelemetryError,
    ZenohListener,
    ZenohSettings,
    ZenohSink,
)

SITE = "test-site"
Wait = Callable[..., bool]


class Collector:
    """Samples a raw zenoh subscriber received (zenoh threads append, the test reads)."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, str, Any]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), str(sample.encoding), sample))

    def records(self) -> list[dict[str, Any]]:
        with self.lock:
            return [json.loads(s.payload.to_bytes()) for _, _, s in self.samples]

    def __len__(self) -> int:
        with self.lock:
            return len(self.samples)


def _validate(record: dict[str, Any], schema: dict[str, Any]) -> None:
    # the full schema check is in test_telemetry_records; here: the contract's shape
    assert set(record) == set(schema["required"])
    assert record["schema"] == schema["properties"]["schema"]["const"]


def _warm_up(sink: ZenohSink, loop: str, got: Collector, wait_until: Wait, fields: Any) -> None:
    """Publish until the subscriber's declaration has reached the sink, then forget it."""
    assert wait_until(lambda: (sink.publish_telemetry(loop, fields), len(got) > 0)[1], 5.0)
    time.sleep(0.05)
    with got.lock:
        got.samples.clear()


@pytest.fixture
def subscribe(client: zenoh.Session) -> Iterator[Callable[[str], Collector]]:
    subs: list[Any] = []

    def _sub(key: str) -> Collector:
        got = Collector()
        subs.append(client.declare_subscriber(key, got))
        return got

    try:
        yield _sub
    finally:
        for s in subs:
            s.undeclare()


# --------------------------------------------------------------------------------------
# settings
# --------------------------------------------------------------------------------------
def test_default_settings_are_loopback_only() -> None:
    s = ZenohSettings()
    assert s.mode == "peer"
    assert s.listen == ("tcp/127.0.0.1:7447",)
    assert s.connect == ()
    assert s.multicast_scouting is False
    client = ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"])
    assert client.listen == () and client.connect == ("tcp/127.0.0.1:7447",)
    assert ZenohSettings.loopback(9000, site="a").listen == ("tcp/127.0.0.1:9000",)
    assert ZenohSettings.loopback_client(9000).connect == ("tcp/127.0.0.1:9000",)
    assert "listen=tcp/127.0.0.1:7447" in s.describe()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "router"}, "mode"),
        ({"listen": ("127.0.0.1:7447",)}, "listen endpoint"),
        ({"connect": "tcp/127.0.0.1:7447"}, "not one string"),
        ({"connect": ("tcp/ 1",)}, "connect endpoint"),
        ({"site": "my site"}, "site"),
        ({"site": "a/*"}, "site"),
        ({"mode": "client"}, "connect"),
        ({"mode": "client", "connect": ("tcp/h:1",), "listen": ("tcp/h:2",)}, "does not listen"),
        ({"listen": ()}, "reach nobody"),
    ],
)
def test_settings_refuse_mistakes_clearly(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ZenohSettings(**kwargs)


@pytest.mark.parametrize("port", [0, 70000, True, "7447"])
def test_loopback_refuses_bad_ports(port: Any) -> None:
    with pytest.raises(ValueError, match="port"):
        ZenohSettings.loopback(port)


# --------------------------------------------------------------------------------------
# opening
# --------------------------------------------------------------------------------------
def test_open_failure_is_a_telemetry_error_naming_the_endpoint(
    port: int, wait_until: Wait, thread_snapshot: Callable[[], set[threading.Thread]]
) -> None:
    before = thread_snapshot()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        with pytest.raises(TelemetryError, match=f"tcp/127.0.0.1:{port}") as info:
            ZenohSink(ZenohSettings.loopback(port, site=SITE))
    assert isinstance(info.value, RuntimeError)
    assert ".rs:" not in str(info.value)  # no Rust source locations
    with pytest.raises(TelemetryError, match=f"connect=tcp/127.0.0.1:{port}"):
        ZenohListener(ZenohSettings.loopback_client(port), lambda *a: None)
    assert wait_until(lambda: thread_snapshot() <= before, 2.0)


def test_sink_satisfies_the_protocol(sink: ZenohSink) -> None:
    assert isinstance(sink, TelemetrySink)
    assert sink.settings.site == SITE
    assert "open" in repr(sink)


@pytest.mark.parametrize("size", [0, -1, 1.5, True])
def test_bad_queue_sizes_are_refused(settings: ZenohSettings, size: Any) -> None:
    with pytest.raises(ValueError, match="queue_size"):
        ZenohSink(settings, queue_size=size)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"close_timeout": -1}, "close_timeout"),
        ({"event_queue_size": 0}, "event_queue_size"),
    ],
)
def test_bad_timings_are_refused(
    settings: ZenohSettings, kwargs: dict[str, Any], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        ZenohSink(settings, **kwargs)


# --------------------------------------------------------------------------------------
# publish / subscribe
# --------------------------------------------------------------------------------------
def test_telemetry_and_events_arrive_on_their_keys_as_json(
    sink: ZenohSink, subscribe: Callable[[str], Collector], wait_until: Wait, make_cycle: Any
) -> None:
    telemetry = subscribe("apc/**/telemetry")
    events = subscribe("apc/**/events")
    _warm_up(sink, "tanks", telemetry, wait_until, make_cycle())
    first = sink.stats.published

    for k in range(5):
        sink.publish_telemetry("tanks", make_cycle(k, mode="MANUAL" if k else "AUTO"))
    sink.publish_event(
        "tanks", {"kind": "mode_change", "severity": "info", "message": "AUTO -> MANUAL"}
    )
    sink.publish_event(
        "tanks",
        {"kind": "fault", "severity": "error", "message": "read failed", "data": {"n": 3}},
    )
    assert wait_until(lambda: len(telemetry) >= 5 and len(events) >= 2)

    keys = {key for key, _, _ in telemetry.samples}
    assert keys == {f"apc/{SITE}/tanks/telemetry"}
    assert {enc for _, enc, _ in telemetry.samples} == {"application/json;apc-gateway/telemetry/1"}
    assert {key for key, _, _ in events.samples} == {f"apc/{SITE}/tanks/events"}
    assert {enc for _, enc, _ in events.samples} == {"application/json;apc-gateway/event/1"}

    recs = telemetry.records()
    for rec in recs:
        _validate(rec, TELEMETRY_JSON_SCHEMA)
        assert rec["site"] == SITE and rec["loop"] == "tanks"
        assert rec["y"] == {"h1": 6.1, "h2": 5.9} and rec["ysp"] == {"h1": 6.5, "h2": 6.0}
        assert abs(rec["time"] - time.time()) < 10
    assert [r["cycle"] for r in recs] == [0, 1, 2, 3, 4]
    assert [r["mode"] for r in recs] == ["AUTO"] + ["MANUAL"] * 4
    seqs = [r["seq"] for r in recs]
    assert seqs == list(range(seqs[0], seqs[0] + 5)) and seqs[0] >= first

    evs = events.records()
    for ev in evs:
        _validate(ev, EVENT_JSON_SCHEMA)
    assert [(e["seq"], e["kind"], e["severity"]) for e in evs] == [
        (0, "mode_change", "info"),
        (1, "fault", "error"),
    ]
    assert evs[0]["data"] == {} and evs[1]["data"] == {"n": 3}


def test_sink_stamps_its_fields_and_keeps_the_callers_time(
    sink: ZenohSink, subscribe: Callable[[str], Collector], wait_until: Wait, make_cycle: Any
) -> None:
    got = subscribe(f"apc/{SITE}/l2/telemetry")
    _warm_up(sink, "l2", got, wait_until, make_cycle())
    forged = make_cycle(7, time=1234.5, site="other", loop="x", seq=999, schema="nope", dropped=77)
    sink.publish_telemetry("l2", forged)
    assert wait_until(lambda: len(got) >= 1)
    rec = got.records()[0]
    assert rec["time"] == 1234.5
    assert rec["site"] == SITE and rec["loop"] == "l2" and rec["schema"].endswith("/1")
    assert rec["seq"] != 999 and rec["dropped"] == sink.dropped == 0


class Exploding(Mapping[str, Any]):
    """A record whose every access fails with an unexpected exception."""

    def __getitem__(self, key: str) -> Any:
        raise RuntimeError("boom")

    def __iter__(self) -> Iterator[str]:
        raise RuntimeError("boom")

    def __len__(self) -> int:
        return 1


def test_invalid_records_are_counted_logged_once_and_do_not_stop_publishing(
    sink: ZenohSink,
    subscribe: Callable[[str], Collector],
    wait_until: Wait,
    make_cycle: Any,
    caplog: pytest.LogCaptureFixture,
) -> None:
    got = subscribe(f"apc/{SITE}/tanks/telemetry")
    _warm_up(sink, "tanks", got, wait_until, make_cycle())
    with caplog.at_level(logging.DEBUG, logger="apc_gateway.telemetry.zenoh_sink"):
        sink.publish_telemetry("tanks", {"cycle": 1})  # missing fields
        sink.publish_telemetry("tanks", make_cycle(2, mode="RUNNING"))
        sink.publish_telemetry("tanks", "not a mapping")  # type: ignore[arg-type]
        sink.publish_telemetry("tanks", Exploding())
        sink.publish_event("tanks", {"kind": "Bad Kind", "severity": "info", "message": ""})
        sink.publish_telemetry("tanks", make_cycle(3))
        assert wait_until(lambda: len(got) >= 1)
        assert wait_until(lambda: sink.stats.invalid == 5)
    assert [r["cycle"] for r in got.records()] == [3]
    assert sink.dropped == 5
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 2  # one per stream, when the fault starts
    assert any("recovered" in r.getMessage() for r in caplog.records if r.levelno == logging.INFO)


# --------------------------------------------------------------------------------------
# liveliness and state
# --------------------------------------------------------------------------------------
def test_liveliness_token_appears_and_goes(
    sink: ZenohSink, client: zenoh.Session, wait_until: Wait
) -> None:
    seen: list[tuple[str, str]] = []  # (key, "PUT" | "DELETE"): SampleKind is not hashable

    def on_alive(s: zenoh.Sample) -> None:
        seen.append((str(s.key_expr), "PUT" if s.kind == zenoh.SampleKind.PUT else "DELETE"))

    sub = client.liveliness().declare_subscriber("apc/**/alive", on_alive, history=True)
    try:
        put, delete = "PUT", "DELETE"
        tanks = f"apc/{SITE}/tanks/alive"
        drone = f"apc/{SITE}/drone/alive"
        sink.register_loop("tanks", lambda: {})
        sink.register_loop("drone", lambda: {})
        assert wait_until(lambda: {(tanks, put), (drone, put)} <= set(seen))
        sink.unregister_loop("tanks")
        assert wait_until(lambda: (tanks, delete) in seen)
        sink.unregister_loop("tanks")  # idempotent
        sink.unregister_loop("never-registered")
        # a late subscriber (history) sees only what is alive now
        late: list[str] = []
        sub2 = client.liveliness().declare_subscriber(
            "apc/**/alive", lambda s: late.append(str(s.key_expr)), history=True
        )
        try:
            assert wait_until(lambda: late == [drone])
        finally:
            sub2.undeclare()
        sink.close()
        assert wait_until(lambda: (drone, delete) in seen)
    finally:
        sub.undeclare()


def test_state_queryable_answers_a_get(sink: ZenohSink, client: zenoh.Session) -> None:
    calls: list[int] = []
    sink.register_loop("tanks", lambda: {"theta": [[0.9, float("nan")]], "n": len(calls)})
    replies = list(client.get(f"apc/{SITE}/tanks/state", timeout=3.0))
    assert len(replies) == 1 and replies[0].ok is not None
    sample = replies[0].ok
    assert str(sample.key_expr) == f"apc/{SITE}/tanks/state"
    assert str(sample.encoding) == "application/json"
    assert json.loads(sample.payload.to_bytes()) == {"theta": [[0.9, None]], "n": 0}
    # wildcard queries reach it too
    assert len(list(client.get(f"apc/{SITE}/*/state", timeout=3.0))) == 1


async def test_state_provider_runs_on_the_registering_asyncio_loop(
    sink: ZenohSink, port: int
) -> None:
    loop_thread = threading.get_ident()
    where: list[int] = []

    def state() -> dict[str, Any]:
        where.append(threading.get_ident())
        return {"mode": "AUTO"}

    sink.register_loop("tanks", state)
    listener = ZenohListener(ZenohSettings.loopback_client(port), lambda *a: None)
    try:
        # a blocking get must not run on the loop that serves the query
        answer = await asyncio.to_thread(listener.get_state, SITE, "tanks", timeout=3.0)
    finally:
        listener.close()
    assert answer == {"mode": "AUTO"}
    assert where == [loop_thread]


def test_failing_state_provider_answers_with_an_error(
    sink: ZenohSink, port: int, caplog: pytest.LogCaptureFixture
) -> None:
    def broken() -> dict[str, Any]:
        raise KeyError("model")

    sink.register_loop("tanks", broken)
    sink.register_loop("weird", lambda: {"x": object()})
    with ZenohListener(ZenohSettings.loopback_client(port), lambda *a: None) as listener:
        with caplog.at_level(logging.ERROR):
            with pytest.raises(TelemetryError, match="state of loop 'tanks' unavailable"):
                listener.get_state(SITE, "tanks", timeout=3.0)
            with pytest.raises(TelemetryError, match="cannot encode"):
                listener.get_state(SITE, "weird", timeout=3.0)
        with pytest.raises(TelemetryError, match="no answer"):
            listener.get_state(SITE, "absent", timeout=0.2)
        sink.unregister_loop("tanks")
        with pytest.raises(TelemetryError, match="no answer"):
            listener.get_state(SITE, "tanks", timeout=0.2)
    assert sum("state of loop 'tanks' failing" in r.getMessage() for r in caplog.records) == 1


def test_registration_mistakes(sink: ZenohSink) -> None:
    sink.register_loop("tanks", dict)
    with pytest.raises(ValueError, match="already registered"):
        sink.register_loop("tanks", dict)
    with pytest.raises(ValueError, match="loop name"):
        sink.register_loop("tank s", dict)
    with pytest.raises(TypeError, match="callable"):
        sink.register_loop("drone", {"not": "callable"})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="loop name"):
        sink.publish_telemetry("a/b", {})
    with pytest.raises(ValueError, match="loop name"):
        sink.publish_event("*", {})


# --------------------------------------------------------------------------------------
# never blocking: bounded queues, counted drops
# --------------------------------------------------------------------------------------
class StalledSink(ZenohSink):
    """A real sink whose publisher thread hangs in the transport until released."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.gate = threading.Event()
        self.in_transport = threading.Event()
        super().__init__(*args, **kwargs)

    def _deliver(self, stream: str, loop: str, payload: bytes) -> None:
        self.in_transport.set()
        self.gate.wait(10.0)
        super()._deliver(stream, loop, payload)


def test_a_stalled_transport_never_blocks_publishing(
    settings: ZenohSettings, make_cycle: Any, record_property: Callable[[str, object], None]
) -> None:
    n, bound, event_bound = 100_000, 64, 8
    sink = StalledSink(settings, queue_size=bound, event_queue_size=event_bound)
    try:
        fields = make_cycle()
        sink.publish_telemetry("tanks", fields)
        assert sink.in_transport.wait(3.0)  # the thread holds one record, stuck
        costs = []
        clock = time.perf_counter_ns
        for _ in range(n - 1):
            t0 = clock()
            sink.publish_telemetry("tanks", fields)
            costs.append(clock() - t0)
        for k in range(100):
            sink.publish_event("tanks", {"kind": "fault", "severity": "error", "message": str(k)})
        stats = sink.stats
        assert stats.queued_telemetry == bound
        assert stats.queued_events == event_bound
        assert stats.queue_overflow == (n - 1 - bound) + (100 - event_bound)
        assert sink.dropped == stats.queue_overflow > 0
        assert stats.published == 0
        # measured, not asserted (machines differ): see docs/telemetry.md
        record_property("publish_median_ns", statistics.median(costs))
        sink.gate.set()
    finally:
        sink.close(timeout=2.0)
    final = sink.stats
    assert final.published == 1 + bound + event_bound
    assert final.queued_telemetry == final.queued_events == 0
    assert final.published + final.dropped == n + 100


def test_overflow_is_logged_once_when_it_starts_and_once_when_it_ends(
    settings: ZenohSettings, make_cycle: Any, caplog: pytest.LogCaptureFixture, wait_until: Wait
) -> None:
    sink = StalledSink(settings, queue_size=4)
    try:
        with caplog.at_level(logging.INFO, logger="apc_gateway.telemetry.zenoh_sink"):
            sink.publish_telemetry("tanks", make_cycle())
            assert sink.in_transport.wait(3.0)
            for _ in range(50):
                sink.publish_telemetry("tanks", make_cycle())
            sink.gate.set()
            assert wait_until(lambda: sink.stats.queued_telemetry == 0)
            assert wait_until(lambda: any("drained" in r.getMessage() for r in caplog.records))
    finally:
        sink.close()
    warnings = [r for r in caplog.records if "queue full" in r.getMessage()]
    assert len(warnings) == 1 and warnings[0].levelno == logging.WARNING


class FlakySink(ZenohSink):
    """A real sink whose transport refuses puts while `failing` is set."""

    failing = False

    def _deliver(self, stream: str, loop: str, payload: bytes) -> None:
        if self.failing:
            raise zenoh.ZError("link down")
        super()._deliver(stream, loop, payload)


def test_transport_errors_are_counted_and_logged_on_the_edges(
    settings: ZenohSettings, make_cycle: Any, caplog: pytest.LogCaptureFixture, wait_until: Wait
) -> None:
    sink = FlakySink(settings)
    try:
        with caplog.at_level(logging.DEBUG, logger="apc_gateway.telemetry.zenoh_sink"):
            sink.failing = True
            for _ in range(20):
                sink.publish_telemetry("tanks", make_cycle())
            assert wait_until(lambda: sink.stats.transport_errors == 20)
            sink.failing = False
            sink.publish_telemetry("tanks", make_cycle())
            assert wait_until(lambda: sink.stats.published == 1)
    finally:
        sink.close()
    assert sink.dropped == 20
    msgs = [(r.levelno, r.getMessage()) for r in caplog.records if "transport" in r.getMessage()]
    assert [lvl for lvl, _ in msgs if lvl >= logging.INFO] == [logging.ERROR, logging.INFO]
    assert "link down" in msgs[0][1] and "recovered after 20" in msgs[-1][1]


# --------------------------------------------------------------------------------------
# closing
# --------------------------------------------------------------------------------------
def test_close_flushes_what_is_queued(
    sink: ZenohSink, subscribe: Callable[[str], Collector], make_cycle: Any, wait_until: Wait
) -> None:
    got = subscribe(f"apc/{SITE}/tanks/telemetry")
    _warm_up(sink, "tanks", got, wait_until, make_cycle())
    for k in range(50):
        sink.publish_telemetry("tanks", make_cycle(k))
    sink.close()
    assert sink.stats.discarded == 0 and sink.stats.queued_telemetry == 0
    assert wait_until(lambda: len(got) == 50)
    assert [r["cycle"] for r in got.records()] == list(range(50))


def test_close_is_idempotent_and_leaves_no_threads(
    settings: ZenohSettings,
    make_cycle: Any,
    wait_until: Wait,
    thread_snapshot: Callable[[], set[threading.Thread]],
) -> None:
    before = thread_snapshot()
    sink = ZenohSink(settings)
    sink.register_loop("tanks", dict)
    sink.publish_telemetry("tanks", make_cycle())
    started = thread_snapshot() - before
    assert any(t.name == f"apc-telemetry-{SITE}" for t in started)
    assert any(not t.daemon for t in started)  # zenoh's callback thread (the queryable)
    sink.close()
    assert sink.closed
    sink.close()
    sink.close(timeout=0)
    # zenoh's callback thread may outlive session.close() by a fraction of a millisecond
    assert wait_until(lambda: thread_snapshot() <= before, 2.0)
    # after close: publishing is a counted no-op, registering is an error
    sink.publish_telemetry("tanks", make_cycle())
    sink.publish_event("tanks", {"kind": "fault", "severity": "error", "message": "x"})
    assert sink.stats.discarded == 2
    with pytest.raises(TelemetryError, match="closed"):
        sink.register_loop("drone", dict)
    sink.unregister_loop("tanks")


def test_close_with_no_time_discards_what_is_queued(
    settings: ZenohSettings, make_cycle: Any
) -> None:
    sink = StalledSink(settings, queue_size=10)
    sink.publish_telemetry("tanks", make_cycle())
    assert sink.in_transport.wait(3.0)
    for _ in range(5):
        sink.publish_telemetry("tanks", make_cycle())
    sink.gate.set()
    sink.close(timeout=0)
    stats = sink.stats
    assert stats.published + stats.discarded == 6 and stats.discarded >= 4


def test_context_manager_closes(settings: ZenohSettings) -> None:
    with ZenohSink(settings) as sink:
        sink.register_loop("tanks", dict)
    assert sink.closed


def test_an_unclosed_sink_does_not_hang_interpreter_exit(port: int) -> None:
    script = textwrap.dedent(
        f"""
        import logging
        from apc_gateway.telemetry.zenoh_sink import ZenohSettings, ZenohSink
        logging.basicConfig(level=logging.WARNING)
        sink = ZenohSink(ZenohSettings.loopback({port}, site="exit"))
        sink.register_loop("tanks", dict)  # a queryable: zenoh runs a non-daemon thread
        sink.publish_telemetry("tanks", {{}})
        print("done", flush=True)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=15
    )
    assert proc.returncode == 0, proc.stderr
    assert "done" in proc.stdout
    assert "was not closed; closing it at interpreter exit" in proc.stderr


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork()")
def test_a_forked_child_leaves_the_parents_session_alone(
    sink: ZenohSink, port: int, make_cycle: Any
) -> None:
    sink.register_loop("tanks", lambda: {"ok": True})
    pid = os.fork()
    if pid == 0:  # child: must neither hang nor touch the parent's session
        code = 1
        try:
            sink.publish_telemetry("tanks", make_cycle())
            sink.close()
            code = 0 if sink.closed else 2
        finally:
            os._exit(code)
    deadline = time.monotonic() + 10
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            pytest.fail("the forked child hung")
        time.sleep(0.01)
    assert os.waitstatus_to_exitcode(status) == 0
    # the parent's sink still serves its state
    with ZenohListener(ZenohSettings.loopback_client(port), lambda *a: None) as listener:
        assert listener.get_state(SITE, "tanks", timeout=3.0) == {"ok": True}

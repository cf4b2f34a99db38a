"""ServiceHealth with an injected clock, and the hand-written sd_notify client."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import uuid
from pathlib import Path

from apc_gateway.runtime import LoopStatus
from apc_gateway.runtime.modes import Mode
from apc_gateway.service_health import (
    SdNotifier,
    ServiceHealth,
    check_health_file,
    watchdog_interval,
)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Recorder:
    """Stands in for SdNotifier: records every datagram as a list of assignments."""

    enabled = True

    def __init__(self) -> None:
        self.sent: list[list[str]] = []

    def notify(self, *assignments: str) -> bool:
        self.sent.append(list(assignments))
        return True

    def close(self) -> None:
        pass

    def count(self, assignment: str) -> int:
        return sum(assignment in msg for msg in self.sent)

    def statuses(self) -> list[str]:
        return [a[7:] for msg in self.sent for a in msg if a.startswith("STATUS=")]


def good(mode: Mode = Mode.AUTO, on_time: bool = True) -> LoopStatus:
    return LoopStatus(mode=mode, comm_ok=True, inputs_good=True, last_cycle_on_time=on_time)


def comm_lost(mode: Mode = Mode.HOLD, on_time: bool = False) -> LoopStatus:
    return LoopStatus(
        mode=mode,
        comm_ok=False,
        inputs_good=False,
        last_cycle_on_time=on_time,
        last_error="read failed: no answer within 0.25 s",
    )


def make(loops=("a", "b"), **kw) -> tuple[ServiceHealth, Recorder, Clock]:
    clock, rec = Clock(), Recorder()
    kw.setdefault("window_s", 0.5)
    health = ServiceHealth(list(loops), notifier=rec, watchdog=True, clock=clock, **kw)
    return health, rec, clock


def run(health: ServiceHealth, clock: Clock, seconds: float, period: float = 0.05, **status):
    """Cycles of every loop in ``status`` (name -> LoopStatus) for ``seconds``."""
    steps = round(seconds / period)
    for _ in range(steps):
        clock.t += period
        for name, st in status.items():
            health.on_cycle(name, st)


def test_ready_only_after_every_loop_had_a_good_cycle():
    health, rec, clock = make()
    run(health, clock, 1.0, a=good(), b=comm_lost(Mode.MONITOR, on_time=True))
    assert rec.count("READY=1") == 0 and not health.ready
    assert rec.count("WATCHDOG=1") == 0  # not ready: no watchdog either
    # good comm but a bad measurement is not a good cycle
    bad_data = LoopStatus(mode=Mode.MONITOR, comm_ok=True, inputs_good=False)
    run(health, clock, 0.5, a=good(), b=bad_data)
    assert rec.count("READY=1") == 0
    run(health, clock, 0.05, a=good(), b=good(Mode.MONITOR))
    assert rec.count("READY=1") == 1 and health.ready
    ready_msg = next(m for m in rec.sent if "READY=1" in m)
    assert any(a.startswith("STATUS=") and "b MONITOR ok" in a for a in ready_msg)
    run(health, clock, 2.0, a=good(), b=good())
    assert rec.count("READY=1") == 1  # once


def test_watchdog_while_every_loop_is_on_time_and_rate_limited():
    health, rec, clock = make(window_s=0.5)  # a 1 s systemd watchdog
    run(health, clock, 5.0, a=good(), b=good())
    n = rec.count("WATCHDOG=1")
    assert 9 <= n <= 11  # two per watchdog interval, not one per cycle (100 cycles)
    assert health.healthy


def test_no_watchdog_once_one_loop_stalls_or_overruns_and_back_on_recovery():
    health, rec, clock = make(window_s=0.5)
    run(health, clock, 1.0, a=good(), b=good())
    # b overruns every cycle (e.g. reads time out): a alone is not enough
    run(health, clock, 0.5, a=good(), b=good(on_time=False))  # drains the last window
    before = rec.count("WATCHDOG=1")
    run(health, clock, 3.0, a=good(), b=good(on_time=False))
    assert rec.count("WATCHDOG=1") == before
    assert not health.healthy
    # b stops calling back at all (a stuck task): still nothing
    run(health, clock, 3.0, a=good())
    assert rec.count("WATCHDOG=1") == before
    # a PLC that does not answer, with quick (on-time) failures during the backoff
    run(health, clock, 3.0, a=good(), b=comm_lost(on_time=True))
    assert rec.count("WATCHDOG=1") == before
    run(health, clock, 1.0, a=good(), b=good())
    assert rec.count("WATCHDOG=1") > before and health.healthy


def test_a_single_overrun_within_the_window_does_not_stop_the_watchdog():
    health, rec, clock = make(window_s=0.5)
    run(health, clock, 1.0, a=good(), b=good())
    before = rec.count("WATCHDOG=1")
    run(health, clock, 0.05, a=good(), b=good(on_time=False))
    run(health, clock, 1.0, a=good(), b=good())
    assert rec.count("WATCHDOG=1") >= before + 2
    assert health.healthy


def test_status_only_on_change_and_rate_limited():
    health, rec, clock = make(loops=("a",), status_interval_s=1.0)
    health.start()
    run(health, clock, 3.0, a=good())
    statuses = rec.statuses()
    assert statuses[0] == "a starting"
    assert statuses.count("a AUTO ok") == 1  # with READY, then never again: no change
    # a flapping mode: at most one STATUS per second, and the last state gets out
    for i in range(40):
        run(health, clock, 0.05, a=good(Mode.AUTO if i % 2 else Mode.MANUAL))
    run(health, clock, 0.05, a=comm_lost())
    sent_while_flapping = len(rec.statuses()) - len(statuses)
    assert 1 <= sent_while_flapping <= 3
    run(health, clock, 1.5, a=comm_lost())
    assert rec.statuses()[-1] == "a HOLD: read failed: no answer within 0.25 s"


def test_status_text_is_one_line_and_bounded():
    health, rec, clock = make(loops=("a",))
    st = comm_lost()
    st.last_error = "first line\nsecond line " + "x" * 500
    run(health, clock, 2.0, a=st)
    text = rec.statuses()[-1]
    assert "\n" not in text and text.startswith("a HOLD: first line second line")
    assert len(text) < 200


def test_stopping_once_and_then_silence():
    health, rec, clock = make(loops=("a",))
    run(health, clock, 1.0, a=good())
    health.stopping()
    health.stopping()
    assert rec.count("STOPPING=1") == 1
    n = len(rec.sent)
    run(health, clock, 2.0, a=good())
    assert len(rec.sent) == n  # no watchdog, no status after STOPPING=1


def test_health_file_touched_only_while_healthy(tmp_path):
    f = tmp_path / "healthy"
    f.write_text("")  # stale, from an earlier run
    clock = Clock()
    health = ServiceHealth(["a"], window_s=3.0, health_file=f, clock=clock)
    assert health.active and not health.watchdog
    health.start()
    assert not f.exists()  # a stale file never reports an old run as healthy
    run(health, clock, 2.0, a=comm_lost(Mode.MONITOR, on_time=True))
    assert not f.exists()  # not ready yet
    run(health, clock, 0.1, a=good())
    assert f.exists()
    os.utime(f, (1.0, 1.0))
    run(health, clock, 1.5, a=good())
    assert f.stat().st_mtime > 1.0  # touched again (at most once per second)
    run(health, clock, 3.0, a=comm_lost())  # the PLC went silent: one window passes
    os.utime(f, (1.0, 1.0))
    run(health, clock, 5.0, a=comm_lost())
    assert f.stat().st_mtime == 1.0  # left to age: `apc-gateway health` reports it
    health.stopping()
    assert not f.exists()


def test_health_errors_are_logged_once_and_never_raised(tmp_path, caplog):
    clock = Clock()
    f = tmp_path / "missing-dir" / "healthy"
    health = ServiceHealth(["a"], window_s=0.2, health_file=f, clock=clock)
    with caplog.at_level(logging.DEBUG, logger="apc_gateway.service_health"):
        run(health, clock, 2.0, a=good())
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "cannot update the health file" in errors[0].getMessage()
    # a broken status object: logged once, not raised into the loop
    caplog.clear()
    with caplog.at_level(logging.ERROR, logger="apc_gateway.service_health"):
        for _ in range(5):
            health.on_cycle("a", object())  # type: ignore[arg-type]
    assert len(caplog.records) == 1


def test_from_environment_windows_and_warning(caplog):
    env = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "10000000"}
    h = ServiceHealth.from_environment({"a": 1.0, "b": 0.5}, environ=env)
    assert h.watchdog and h.window_s == 5.0
    h = ServiceHealth.from_environment({"a": 1.0}, environ={})
    assert not h.watchdog and not h.active and h.window_s == 3.0
    h = ServiceHealth.from_environment({"a": 0.05}, environ={"WATCHDOG_USEC": "1000000"})
    assert not h.watchdog and h.window_s == 1.0  # no socket: no watchdog; at least 1 s
    with caplog.at_level(logging.WARNING, logger="apc_gateway.service_health"):
        ServiceHealth.from_environment(
            {"a": 1.0}, environ={"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000"}
        )
    assert "shorter than 4 wall periods" in caplog.text


def test_watchdog_interval_parsing(caplog):
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "1500000"}) == 1.5
    mine = str(os.getpid())
    assert watchdog_interval({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": mine}) == 1.0
    assert watchdog_interval({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}) is None
    with caplog.at_level(logging.ERROR):
        assert watchdog_interval({"WATCHDOG_USEC": "soon"}) is None
    assert "WATCHDOG_USEC" in caplog.text


# ------------------------------------------------------------------ the real socket
def _bound(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(2)
    return s


def test_notifier_sends_one_datagram_to_a_socket_path():
    with tempfile.TemporaryDirectory(prefix="apc") as d:
        path = os.path.join(d, "notify")
        rx = _bound(path)
        try:
            n = SdNotifier.from_environment({"NOTIFY_SOCKET": path})
            assert n.enabled
            assert n.notify("READY=1", "STATUS=two\nlines")
            assert rx.recv(4096) == b"READY=1\nSTATUS=two lines"
            n.close()
        finally:
            rx.close()


def test_notifier_abstract_namespace():
    name = f"apc-test-{uuid.uuid4().hex}"
    rx = _bound("\0" + name)
    try:
        n = SdNotifier(f"@{name}")
        assert n.notify("WATCHDOG=1")
        assert rx.recv(4096) == b"WATCHDOG=1"
        n.close()
    finally:
        rx.close()


def test_notifier_is_a_no_op_without_notify_socket():
    n = SdNotifier.from_environment({})
    assert not n.enabled
    assert n.notify("READY=1") is False


def test_notifier_errors_logged_once_and_recovery_logged(caplog):
    with tempfile.TemporaryDirectory(prefix="apc") as d:
        path = os.path.join(d, "notify")
        n = SdNotifier(path)  # nobody listens yet
        with caplog.at_level(logging.DEBUG, logger="apc_gateway.service_health"):
            assert n.notify("WATCHDOG=1") is False
            assert n.notify("WATCHDOG=1") is False
            rx = _bound(path)
            try:
                assert n.notify("WATCHDOG=1") is True
                assert rx.recv(4096) == b"WATCHDOG=1"
            finally:
                rx.close()
                n.close()
    levels = [r.levelname for r in caplog.records]
    assert levels == ["ERROR", "DEBUG", "INFO"]


def test_notifier_refuses_a_relative_address(caplog):
    with caplog.at_level(logging.ERROR):
        n = SdNotifier("relative/socket")
    assert not n.enabled and "NOTIFY_SOCKET" in caplog.text
    assert n.notify("READY=1") is False


# ------------------------------------------------------------------ the file check
def test_check_health_file(tmp_path: Path):
    f = tmp_path / "h"
    r = check_health_file(f, 10)
    assert not r.ok and "does not exist" in r.message
    f.write_text("")
    now = f.stat().st_mtime
    assert check_health_file(f, 10, now=now + 9.9).ok
    r = check_health_file(f, 10, now=now + 12.0)
    assert not r.ok and "12.0 s ago" in r.message and "max 10 s" in r.message
    assert check_health_file(f, 10, now=now - 3600).ok  # a wall clock that stepped back
    r = check_health_file(tmp_path, 10)
    assert not r.ok and "not a regular file" in r.message

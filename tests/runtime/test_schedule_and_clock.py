from __future__ import annotations

import pytest

from apc_gateway.runtime import ManualClock, PeriodicSchedule


def test_on_time_cycles_follow_absolute_deadlines():
    sched = PeriodicSchedule(0.1, start=10.0)
    for k in range(1, 50):
        nxt = sched.advance(10.0 + (k - 1) * 0.1 + 0.03)  # each cycle takes 30 ms
        assert nxt == pytest.approx(10.0 + k * 0.1, abs=1e-12)  # no drift accumulates
    assert sched.overruns == 0 and sched.missed == 0


def test_an_overrun_skips_the_missed_slots_instead_of_bursting():
    sched = PeriodicSchedule(0.1, start=0.0)
    nxt = sched.advance(0.35)  # the first cycle took 350 ms: slots 0.1, 0.2, 0.3 are gone
    assert nxt == pytest.approx(0.4)
    assert sched.overruns == 1
    assert sched.missed == 3
    assert sched.lateness(0.42) == pytest.approx(0.02)


def test_period_must_be_positive():
    with pytest.raises(ValueError, match="period must be > 0 s, got 0"):
        PeriodicSchedule(0, start=0.0)


async def test_manual_clock_jumps_to_deadlines():
    clock = ManualClock(start=5.0)
    await clock.sleep_until(7.5)
    assert clock.now() == 7.5
    await clock.sleep_until(6.0)  # in the past: no jump back
    assert clock.now() == 7.5


async def test_stop_waker_ends_a_long_sleep_when_stop_is_set():
    import asyncio
    import time

    from apc_gateway.runtime import MonotonicClock
    from apc_gateway.runtime.clock import StopWaker

    stop = asyncio.Event()
    waker = StopWaker(stop, MonotonicClock())
    try:
        await waker.sleep_until(time.monotonic() + 0.01)  # a plain sleep to the deadline
        asyncio.get_running_loop().call_later(0.05, stop.set)
        t0 = time.monotonic()
        await waker.sleep_until(time.monotonic() + 30.0)
        assert time.monotonic() - t0 < 5.0  # woken by the stop request, not the deadline
        assert asyncio.current_task().cancelling() == 0  # its own cancellation is undone
        await waker.sleep_until(time.monotonic() + 30.0)  # stop is set: returns at once
    finally:
        waker.close()


async def test_stop_waker_lets_a_foreign_cancellation_through():
    import asyncio
    import time

    from apc_gateway.runtime import MonotonicClock
    from apc_gateway.runtime.clock import StopWaker

    stop = asyncio.Event()
    entered = asyncio.Event()

    async def sleeper() -> None:
        waker = StopWaker(stop, MonotonicClock())
        try:
            entered.set()
            await waker.sleep_until(time.monotonic() + 30.0)
        finally:
            waker.close()

    task = asyncio.create_task(sleeper())
    await entered.wait()
    await asyncio.sleep(0.01)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task

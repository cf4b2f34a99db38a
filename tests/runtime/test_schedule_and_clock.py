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

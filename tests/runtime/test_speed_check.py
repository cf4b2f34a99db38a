"""SpeedCheck: the plant's clock against --speed (time injected, no sleeping)."""

from __future__ import annotations

import math

from apc_gateway.runtime.speed_check import SpeedCheck


def _feed(check: SpeedCheck, rate: float, start: float, seconds: float, dt: float = 0.1):
    messages = []
    t = start
    while t < start + seconds:
        m = check.feed(t, 100.0 + rate * t)
        if m is not None:
            messages.append(m)
        t += dt
    return messages


def test_a_plant_at_20x_against_speed_1_is_reported_once_with_the_flag_to_use():
    check = SpeedCheck(1.0, window_s=2.0)
    messages = _feed(check, 20.0, 0.0, 10.0)
    assert len(messages) == 1 and check.mismatch
    assert "runs at 20x wall time" in messages[0] and "--speed 20" in messages[0]
    assert math.isclose(check.measured, 20.0, rel_tol=1e-6)


def test_matching_speeds_say_nothing_and_a_later_match_is_reported():
    check = SpeedCheck(20.0, window_s=2.0)
    assert _feed(check, 20.0, 0.0, 10.0) == []
    assert _feed(check, 1.0, 10.0, 5.0)[0].startswith("the plant's clock runs at 1x")
    assert "now matches --speed 20" in _feed(check, 20.0, 15.0, 6.0)[-1]
    assert not check.mismatch


def test_a_plant_restart_or_bad_values_restart_the_window():
    check = SpeedCheck(1.0, window_s=2.0)
    assert check.feed(0.0, 500.0) is None
    assert check.feed(1.0, 0.0) is None  # the emulator restarted: plant time went back
    assert check.feed(3.5, math.nan) is None
    assert check.feed(3.5, 2.5) is None  # 2.5 s of plant time in 2.5 s: matches
    assert not check.mismatch


def test_a_clock_that_does_not_move_is_not_judged():
    check = SpeedCheck(20.0, window_s=2.0)
    assert [check.feed(0.1 * k, 42.0) for k in range(100)] == [None] * 100
    assert not check.mismatch and check.measured is None

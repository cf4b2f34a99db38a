from __future__ import annotations

import math

import numpy as np
import pytest

from apc_gateway.fieldbus import Quality, SignalValue
from apc_gateway.runtime import MeasurementCheck, Mode, ModeMachine, SignalValidator


def _check(v, name="y1", **kw):
    return SignalValidator(name, MeasurementCheck(**kw)), SignalValue(v)


@pytest.mark.parametrize(
    ("value", "check", "detail"),
    [
        (math.nan, {}, "y1: not a finite number (nan)"),
        (math.inf, {}, "y1: not a finite number (inf)"),
        (11.0, {"low": 0.0, "high": 10.0}, "y1: 11 outside the range [0, 10]"),
        (-0.5, {"low": 0.0, "high": 10.0}, "y1: -0.5 outside the range [0, 10]"),
    ],
)
def test_implausible_values_are_bad_with_the_reason(value, check, detail):
    validator, sample = _check(value, **check)
    out = validator.validate(sample, 1.0)
    assert out.quality is Quality.BAD
    assert out.detail == detail


def test_rate_violation_latches_until_back_inside_the_envelope_of_the_last_good_value():
    v = SignalValidator("y1", MeasurementCheck(max_rate=1.0))
    assert v.validate(SignalValue(1.0), 0.0).quality is Quality.GOOD
    assert v.validate(SignalValue(1.5), 1.0).quality is Quality.GOOD
    out = v.validate(SignalValue(4.0), 2.0)
    assert out.quality is Quality.BAD
    assert out.detail == (
        "y1: 4 is 2.5 from the last good value 1.5 of 1 s ago, more than the rate limit "
        "1/s allows (latched until it is back)"
    )
    assert v.latched is not None
    # a sustained jump stays BAD: it is judged against the last GOOD value, not the last one
    assert v.validate(SignalValue(4.2), 3.0).quality is Quality.BAD  # 2.7 > 1 * 2 s
    assert v.validate(SignalValue(4.2), 3.5).quality is Quality.BAD  # 2.7 > 2.5
    back = v.validate(SignalValue(3.4), 3.5)  # 1.9 <= 1 * 2.5 s: inside the envelope
    assert back.quality is Quality.GOOD and back.detail.startswith("released: y1: 4 is 2.5")
    assert v.latched is None and v.last_good == (3.4, 3.5)


def test_a_broken_wire_after_a_nan_is_not_accepted_at_once():
    v = SignalValidator("y1", MeasurementCheck(low=0.0, high=10.0, max_rate=2.0))
    assert v.validate(SignalValue(5.5), 0.0).quality is Quality.GOOD
    assert v.validate(SignalValue(math.nan), 1.0).quality is Quality.BAD
    assert v.validate(SignalValue(0.01), 2.0).quality is Quality.BAD  # 5.49 > 2 * 2 s
    assert v.last_good == (5.5, 0.0)


def test_subnormal_values_are_bad():
    v = SignalValidator("y1", MeasurementCheck(low=-1.0, high=1.0))
    for x in (1e-40, -1e-39, 5e-324):
        out = v.validate(SignalValue(x), 0.0)
        assert out.quality is Quality.BAD and out.detail == f"y1: subnormal value {x!r}"
    assert v.validate(SignalValue(0.0), 0.0).quality is Quality.GOOD
    assert v.validate(SignalValue(1.2e-38), 1.0).quality is Quality.GOOD  # normal float32


def test_acknowledge_releases_a_latch_and_takes_the_value_as_the_new_reference():
    v = SignalValidator("y1", MeasurementCheck(max_rate=1.0))
    v.validate(SignalValue(5.0), 0.0)
    assert v.validate(SignalValue(0.0), 1.0).quality is Quality.BAD
    assert v.acknowledge() is True
    assert v.validate(SignalValue(0.0), 2.0).quality is Quality.GOOD
    assert v.last_good == (0.0, 2.0)
    assert v.acknowledge() is False  # nothing latched


def test_a_steady_sensor_is_never_frozen_when_the_model_predicts_no_motion():
    v = SignalValidator("y1", MeasurementCheck(frozen_cycles=3, frozen_motion=0.1))
    still = np.zeros(200)
    assert {v.validate(SignalValue(5.48193), float(t), still).quality for t in range(5000)} == {
        Quality.GOOD
    }
    small = np.full(200, 0.05)  # the inputs moved, but by the model not enough to show
    assert {v.validate(SignalValue(5.48193), 5000.0 + t, small).quality for t in range(50)} == {
        Quality.GOOD
    }


def test_a_value_that_does_not_move_although_the_model_says_it_should_is_frozen():
    v = SignalValidator("y1", MeasurementCheck(frozen_cycles=3, frozen_motion=0.1))
    motion = np.linspace(0.04, 8.0, 200)  # motion[m - 1]: predicted over the last m samples
    results = [v.validate(SignalValue(2.0), float(t), motion) for t in range(5)]
    assert [r.quality for r in results] == [Quality.GOOD] * 3 + [Quality.BAD] * 2
    assert results[3].detail == (
        "y1: frozen at 2 for 3 cycles although the model says it should have moved 0.12"
    )
    assert v.validate(SignalValue(2.01), 6.0, motion).quality is Quality.GOOD
    # unknown inputs (no read-back): the motion rule cannot judge
    w = SignalValidator("y1", MeasurementCheck(frozen_cycles=3, frozen_motion=0.1))
    assert {w.validate(SignalValue(2.0), float(t), None).quality for t in range(50)} == {
        Quality.GOOD
    }


def test_frozen_for_a_configured_time_whatever_the_inputs():
    v = SignalValidator("y1", MeasurementCheck(frozen_after_s=100.0))
    assert v.validate(SignalValue(1.0), 0.0).quality is Quality.GOOD
    assert v.validate(SignalValue(1.0), 99.0).quality is Quality.GOOD
    out = v.validate(SignalValue(1.0), 100.0)
    assert out.quality is Quality.BAD and out.detail == "y1: frozen at 1 for 100 s"


def test_bad_protocol_quality_passes_through():
    v = SignalValidator("y1", MeasurementCheck())
    sample = SignalValue(math.nan, Quality.BAD, "exception 4")
    assert v.validate(sample, 0.0) is sample


def test_auto_falls_to_hold_and_needs_a_request_to_return():
    m = ModeMachine(Mode.MONITOR, bad_cycles_to_hold=3)
    assert m.request(Mode.AUTO, inputs_good=True) == (True, "operator request")
    assert m.observe(inputs_good=False, comm_ok=True) == (False, "")
    assert m.observe(inputs_good=False, comm_ok=True) == (False, "")
    assert m.observe(inputs_good=False, comm_ok=True) == (True, "3 consecutive bad cycles")
    assert m.mode is Mode.HOLD
    assert m.observe(inputs_good=True, comm_ok=True) == (False, "")  # stays in HOLD
    assert m.mode is Mode.HOLD
    assert m.request(Mode.AUTO, inputs_good=True)[0]
    assert m.mode is Mode.AUTO


def test_communication_failures_count_toward_hold_like_bad_data():
    m = ModeMachine(Mode.AUTO, bad_cycles_to_hold=3)
    assert m.observe(inputs_good=False, comm_ok=False) == (False, "")  # one late reply
    assert m.observe(inputs_good=True, comm_ok=True) == (False, "")
    assert m.mode is Mode.AUTO
    assert m.observe(inputs_good=False, comm_ok=False) == (False, "")
    assert m.observe(inputs_good=False, comm_ok=False) == (False, "")
    assert m.observe(inputs_good=False, comm_ok=False) == (True, "communication lost for 3 cycles")
    assert m.request(Mode.AUTO, inputs_good=False) == (False, "AUTO refused: inputs are bad")
    assert m.mode is Mode.HOLD
    assert m.request(Mode.MONITOR, inputs_good=False)[0]
    mixed = ModeMachine(Mode.MANUAL, bad_cycles_to_hold=2)
    assert mixed.observe(inputs_good=False, comm_ok=True) == (False, "")
    assert mixed.observe(inputs_good=False, comm_ok=False) == (True, "2 consecutive bad cycles")


def test_a_failed_write_makes_the_cycle_bad_once():
    m = ModeMachine(Mode.AUTO, bad_cycles_to_hold=3)
    for _ in range(2):
        assert m.observe(inputs_good=True, comm_ok=True) == (False, "")
        assert m.write_failed() == (False, "")
    assert m.observe(inputs_good=True, comm_ok=True) == (False, "")
    assert m.write_failed() == (True, "communication lost for 3 cycles")
    # a bad read and a failed write in the same cycle count once
    n = ModeMachine(Mode.AUTO, bad_cycles_to_hold=3)
    for _ in range(2):
        n.observe(inputs_good=False, comm_ok=True)
        assert n.write_failed() == (False, "")
    assert n.bad_cycles == 2 and n.mode is Mode.AUTO

from __future__ import annotations

import math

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


def test_rate_of_change_limit():
    v = SignalValidator("y1", MeasurementCheck(max_rate=1.0))
    assert v.validate(SignalValue(1.0), 0.0).quality is Quality.GOOD
    assert v.validate(SignalValue(1.5), 1.0).quality is Quality.GOOD
    out = v.validate(SignalValue(4.0), 2.0)
    assert out.quality is Quality.BAD and "changes at 2.5/s, more than 1/s" in out.detail
    assert v.validate(SignalValue(4.2), 3.0).quality is Quality.GOOD  # a real step is accepted


def test_frozen_value_is_detected_and_clears_when_it_moves():
    v = SignalValidator("y1", MeasurementCheck(frozen_cycles=3))
    results = [v.validate(SignalValue(2.0), float(t)).quality for t in range(5)]
    assert results == [Quality.GOOD, Quality.GOOD, Quality.GOOD, Quality.BAD, Quality.BAD]
    assert v.validate(SignalValue(2.1), 6.0).quality is Quality.GOOD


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


def test_comm_loss_forces_hold_at_once_and_auto_is_refused_on_bad_inputs():
    m = ModeMachine(Mode.AUTO, bad_cycles_to_hold=5)
    assert m.observe(inputs_good=False, comm_ok=False) == (True, "communication lost")
    assert m.request(Mode.AUTO, inputs_good=False) == (False, "AUTO refused: inputs are bad")
    assert m.mode is Mode.HOLD
    assert m.request(Mode.MONITOR, inputs_good=False)[0]

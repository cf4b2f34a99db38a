"""The step test's signals: PRBS and step sequences, and the settings they refuse."""

from __future__ import annotations

import numpy as np
import pytest

from apc_gateway.commissioning.signals import SignalDesignError, design_signal


def test_prbs_switches_at_a_third_of_tau_between_plus_and_minus_the_amplitude():
    sig = design_signal("prbs", [0.4, 1.5], tau_s=21.0, period_s=1.0, duration_s=840.0, seed=3)
    assert sig.offsets.shape == (840, 2) and sig.switch == 7
    for j, a in enumerate((0.4, 1.5)):
        assert set(np.unique(sig.offsets[:, j]).tolist()) == {-a, a}
        moves = np.flatnonzero(np.diff(sig.offsets[:, j]))
        assert moves.size >= 10
        assert np.all((moves + 1) % 7 == 0)  # only on the clock
    # the inputs are excited independently: little cross-correlation
    c = np.corrcoef(sig.offsets.T)[0, 1]
    assert abs(c) < 0.2
    again = design_signal("prbs", [0.4, 1.5], tau_s=21.0, period_s=1.0, duration_s=840.0, seed=3)
    np.testing.assert_array_equal(sig.offsets, again.offsets)  # reproducible by its seed
    assert sig.describe() == "prbs, amplitude 0.4, 1.5, switching every 7 s, 840 s, seed 3"


def test_steps_move_one_input_at_a_time_held_four_tau():
    sig = design_signal("steps", [1.0, 2.0], tau_s=5.0, period_s=1.0)
    assert sig.switch == 20 and sig.samples == 2 * 4 * 20
    assert np.all(sig.offsets[:80, 1] == 0) and np.all(sig.offsets[80:, 0] == 0)
    np.testing.assert_array_equal(sig.offsets[0:80:20, 0], [1.0, 0.0, -1.0, 0.0])
    np.testing.assert_array_equal(sig.offsets[80::20, 1], [2.0, 0.0, -2.0, 0.0])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"amplitude": [0.0]}, "amplitude: each must be a finite number > 0"),
        ({"kind": "chirp"}, "signal: 'chirp' is not one of"),
        ({"tau_s": 0.5}, "shorter than the loop's period"),
        ({"duration_s": 20.0}, "fewer than 8 switching intervals"),
        ({"kind": "steps", "duration_s": 50.0}, "shorter than the step sequence"),
    ],
)
def test_bad_settings_are_refused_naming_them(kwargs, message):
    args = {"kind": "prbs", "amplitude": [0.4], "tau_s": 9.0, "period_s": 1.0} | kwargs
    kind = args.pop("kind")
    amplitude = args.pop("amplitude")
    with pytest.raises(SignalDesignError, match=message):
        design_signal(kind, amplitude, **args)

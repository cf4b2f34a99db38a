"""The permanent attack, Modbus: the real loop against a hostile PLC, one fault class each.

Each test runs ``configs/quadtank-modbus.toml`` in AUTO against :mod:`hostile_plc` (no
pymodbus on the PLC side) through the real :class:`~apc_gateway.fieldbus.modbus.ModbusAdapter`
and :class:`~apc_gateway.runtime.ControlLoop` on an injected clock, and asserts, in cycles
(one cycle = one period): the loop survives, no command outside range or rate limit, no
command computed from bad data, HOLD after exactly ``bad_cycles_to_hold`` bad or failed
cycles (and not after fewer), every faulted cycle judged bad, and a good cycle within two
periods of the fault's end. ``python tests/faults/attack.py`` prints the same as a table.
"""

from __future__ import annotations

import pytest
from fault_harness import Scenario, check, modbus_scenarios, run_modbus

pytestmark = pytest.mark.timeout(120)

TIMEOUT_S = 0.25  # plant.timeout_s of configs/quadtank-modbus.toml
SCENARIOS = modbus_scenarios(TIMEOUT_S)


@pytest.mark.parametrize("scenario", SCENARIOS, ids=[s.name for s in SCENARIOS])
async def test_fault_class(scenario: Scenario) -> None:
    check(await run_modbus(scenario))


def test_the_attack_covers_every_class_the_issue_names() -> None:
    names = " | ".join(s.name for s in SCENARIOS)
    for word in (
        "transaction id",
        "unit id",
        "function code",
        "byte count",
        "truncated",
        "oversize",
        "stale",
        "before timeout",
        "at the timeout",
        "after timeout",
        "NaN",
        "inf",
        "denormal",
        "stuck",
        "broken wire",
        "reset mid-frame",
        "never answer",
        "close right after accept",
    ):
        assert word in names, word
    codes = {s.fault.arg for s in SCENARIOS if s.name.startswith("exception ")}
    assert codes >= {1, 2, 3, 4, 5, 6, 8, 10, 11}

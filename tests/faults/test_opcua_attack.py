"""The permanent attack, OPC UA: the real loop against the emulator's faults at the timeout.

``configs/quadtank-opcua.toml`` (``timeout_s = 0.25``) through the real
:class:`~apc_gateway.fieldbus.opcua.OpcUaAdapter` against the real asyncua emulator, with
``delay:245`` .. ``delay:255`` (replies that race the timeout: asyncua's
``CancelledWithResultError``, defect 1 of issue 10), late and in-time replies, silence,
``exception`` (BadDeviceFailure) and a NaN sensor. One emulator for the module (its
``Server.init`` takes about 1.3 s); every scenario has its own adapter and loop on the
same injected clock, which also steps the plant. Same assertions as the Modbus attack.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import pytest
import pytest_asyncio
from fault_harness import (
    Scenario,
    TracingClock,
    check,
    opcua_emulator,
    opcua_scenarios,
    run_opcua,
)

pytestmark = [pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(120)]

SCENARIOS = opcua_scenarios()
SWEEP = [s for s in SCENARIOS if s.fault in {f"delay:{ms}" for ms in range(245, 256)}]
OTHERS = [s for s in SCENARIOS if s not in SWEEP]


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def plant() -> AsyncIterator[tuple[Any, Any, TracingClock]]:
    clock = TracingClock()
    async with opcua_emulator(clock) as (emu, runner):
        yield emu, runner, clock


async def test_replies_racing_the_timeout_245_to_255_ms(plant) -> None:
    """delay:245 .. delay:255, two cycles each; the race happens and nothing escapes."""
    emu, runner, clock = plant
    stray = 0
    for scenario in SWEEP:
        outcome = await run_opcua(scenario, emu, runner, clock)
        check(outcome)
        stray += outcome.stray_cancellations
    # on this machine 1-5 of the 22 faulted cycles race; 0 would mean the sweep missed
    # the window (then the deterministic test in test_timeout_race.py still covers it)
    assert stray >= 1


@pytest.mark.parametrize("scenario", OTHERS, ids=[s.name for s in OTHERS])
async def test_fault_class(plant, scenario: Scenario) -> None:
    emu, runner, clock = plant
    check(await run_opcua(scenario, emu, runner, clock))

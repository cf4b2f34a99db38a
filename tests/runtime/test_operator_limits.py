"""CV operating limits over the operator paths: loop file, PLC registers, cmd/limits."""

from __future__ import annotations

import numpy as np
from test_field_hardening import FaultyPlc, RecordingSink, run, tank_loop

from apc_gateway.config.models import LoopConfig, Register
from apc_gateway.runtime import ControlLoop, ManualClock, Mode, SignalPlan
from plant_emulators.models import QuadTankModel, load_params


def _with_limit_registers(cfg: LoopConfig, operating: tuple[float, float] | None) -> LoopConfig:
    y1 = cfg.outputs[0].model_copy(
        update={
            "low_limit_modbus": Register(table="holding", address=112, type="float32"),
            "high_limit_modbus": Register(table="holding", address=114, type="float32"),
            "operating_limits": operating,
        }
    )
    return LoopConfig.model_validate(
        cfg.model_dump() | {"outputs": [y1.model_dump(), cfg.outputs[1].model_dump()]}
    )


def _loop(cfg: LoopConfig) -> tuple[ControlLoop, FaultyPlc, RecordingSink, ManualClock]:
    plant = QuadTankModel(load_params("paper"), noise_std=0.002, seed=3)
    plc = FaultyPlc(SignalPlan.from_config(cfg), plant, np.array([2.5, 2.5]))
    sink = RecordingSink()
    clock = ManualClock(start=0.0)
    return ControlLoop(cfg, plc, sink, clock=clock), plc, sink, clock


async def test_a_setpoint_beyond_the_operator_limit_is_clamped_with_an_event():
    base, *_ = tank_loop()
    loop, plc, sink, clock = _loop(_with_limit_registers(base.config, (4.0, 6.0)))
    plc.registers.update({"y1:lo": 0.0, "y1:hi": 0.0})  # the HMI's power-up values
    await run(loop, plc, clock, 5)
    assert loop.limits.as_dict()["y1"] == [4.0, 6.0]  # power-up values are no request
    plc.registers[":mode"] = 2.0
    await run(loop, plc, clock, 2)
    assert (plc.registers["y1:lo"], plc.registers["y1:hi"]) == (4.0, 6.0)  # shown to the HMI
    plc.registers["y1:sp"] = 6.8  # inside the setpoint range, beyond the operator limit
    await run(loop, plc, clock, 150)
    assert loop.status.mode is Mode.AUTO
    clamped = [e for e in sink.events if e["kind"] == "setpoint_clamped"]
    assert len(clamped) == 1
    assert clamped[0]["data"] == {
        "output": "y1",
        "requested": 6.8,
        "value": 6.0,
        "limits": "[4, 6]",
    }
    assert loop.status.ysp["y1"] == 6.0 and loop.snapshot()["setpoints_requested"]["y1"] == 6.8
    assert abs(plc.y[0] - 6.0) < 0.02  # the loop holds the limit, not the request
    # the operator raises the high limit from the HMI: the request is met
    plc.registers["y1:hi"] = 7.0
    await run(loop, plc, clock, 150)
    changes = [e for e in sink.events if e["kind"] == "limits_change"]
    assert changes[-1]["data"] == {
        "output": "y1",
        "from": "[4, 6]",
        "to": "[4, 7]",
        "source": "PLC register",
    }
    assert sink.kinds().count("setpoint_clamp_released") == 1
    assert abs(plc.y[0] - 6.8) < 0.02


async def test_a_limit_outside_the_range_or_crossing_the_other_is_refused_and_written_back():
    base, *_ = tank_loop()
    loop, plc, sink, clock = _loop(_with_limit_registers(base.config, None))
    plc.registers.update({"y1:lo": 0.0, "y1:hi": 10.0})
    await run(loop, plc, clock, 3)
    plc.registers[":mode"] = 1.0  # MANUAL: the gateway writes to the PLC
    await run(loop, plc, clock, 2)
    plc.registers["y1:hi"] = 12.0  # beyond the range [0, 10]
    await run(loop, plc, clock, 1)
    refused = [e for e in sink.events if e["kind"] == "limits_refused"]
    assert refused[-1]["message"] == (
        "high limit of y1 = 12.0 refused: y1: high limit 12 is outside the range [0, 10]"
    )
    assert plc.registers["y1:hi"] == 10.0  # the active value (no limit: the range bound)
    plc.registers["y1:lo"] = 3.0
    await run(loop, plc, clock, 1)
    plc.registers["y1:hi"] = 2.0  # below the low limit
    await run(loop, plc, clock, 1)
    assert [e for e in sink.events if e["kind"] == "limits_refused"][-1]["message"] == (
        "high limit of y1 = 2.0 refused: y1: low limit 3 must be below the high limit 2"
    )
    assert loop.limits.as_dict()["y1"] == [3.0, None]


async def test_cmd_limits_sets_and_removes_limits_through_the_command_path():
    loop, plc, sink, clock = tank_loop()
    await run(loop, plc, clock, 3)
    assert loop.commands is not None
    loop.commands.receive("limits", b'{"output": "y2", "low": 3.0, "high": 4.0}', "op")
    await run(loop, plc, clock, 1)
    assert loop.limits.as_dict()["y2"] == [3.0, 4.0]
    applied = [e for e in sink.events if e["kind"] == "command_applied"][-1]
    assert applied["data"]["detail"] == "limits of y2 [-, -] -> [3, 4] (command)"
    loop.commands.receive("limits", b'{"output": "y2", "high": null}', "op")
    await run(loop, plc, clock, 1)
    assert loop.limits.as_dict()["y2"] == [3.0, None]
    loop.commands.receive("limits", b'{"output": "y2", "low": 11.0}', "op")
    await run(loop, plc, clock, 1)
    assert sink.events[-1]["kind"] == "command_not_applied"
    loop.commands.receive("limits", b'{"output": "y9", "low": 1.0}', "op")
    assert sink.events[-1]["kind"] == "command_rejected"

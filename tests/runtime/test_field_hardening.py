"""Regression tests of the field-hardening defects, on the live loop and a plant in memory.

The loop is the service's :class:`ControlLoop` on a manual clock; its PLC is the offline
:class:`SimulatedPlc` (the paper's quadruple tank behind registers) with faults injected
per read. Every number below is plant time at the loop's 1 s period.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

from apc_gateway.app import _supervise
from apc_gateway.config import load_loop_config
from apc_gateway.fieldbus.base import FieldbusTimeout, Reading, SignalValue
from apc_gateway.offline.loop_sim import SimulatedPlc
from apc_gateway.runtime import ControlLoop, ManualClock, Mode, SignalPlan
from apc_gateway.telemetry.base import NullSink
from plant_emulators.models import QuadTankModel, load_params

ROOT = Path(__file__).resolve().parents[2]
TANK = ROOT / "configs" / "quadtank-modbus.toml"


class RecordingSink(NullSink):
    def __init__(self) -> None:
        super().__init__()
        self.events: list[dict] = []

    def publish_event(self, loop: str, event: Mapping[str, object]) -> None:
        self.events.append(dict(event))

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.events]


class FaultyPlc(SimulatedPlc):
    """The simulated tank PLC with per-read faults and a log of every write."""

    def __init__(self, plan: SignalPlan, plant: QuadTankModel, u0: np.ndarray) -> None:
        super().__init__(plan, plant, {"y1": 5.48, "y2": 3.67}, 0, u0)
        self.override: dict[str, float] = {}
        self.raise_on_read: BaseException | None = None
        self.fail_reads = 0
        self.log: list[tuple[float, dict[str, float], bool]] = []
        self._faulted = False

    async def read(self) -> Reading:
        if self.fail_reads > 0:
            self.fail_reads -= 1
            self._faulted = True
            raise FieldbusTimeout("no answer within 0.25 s")
        if self.raise_on_read is not None:
            self._faulted = True
            raise self.raise_on_read
        reading = await super().read()
        values = dict(reading.values)
        for name, v in self.override.items():
            values[name] = SignalValue(v)
        self._faulted = bool(self.override)
        return Reading(values, reading.started, reading.finished)

    async def write(self, commands: Mapping[str, float]) -> None:
        self.log.append((self.time, dict(commands), self._faulted))
        await super().write(commands)


def tank_loop(**mode: object) -> tuple[ControlLoop, FaultyPlc, RecordingSink, ManualClock]:
    cfg = load_loop_config(TANK)
    cfg = cfg.model_copy(
        update={
            "persistence": cfg.persistence.model_copy(update={"path": None}),
            "telemetry": cfg.telemetry.model_copy(
                update={
                    "enabled": False,
                    "commands": cfg.telemetry.commands.model_copy(update={"enabled": True}),
                }
            ),
            "mode": cfg.mode.model_copy(update=mode),
        }
    )
    plant = QuadTankModel(load_params("paper"), noise_std=0.002, seed=3)
    plan = SignalPlan.from_config(cfg)
    plc = FaultyPlc(plan, plant, np.array([2.5, 2.5]))
    sink = RecordingSink()
    clock = ManualClock(start=0.0)
    return ControlLoop(cfg, plc, sink, clock=clock), plc, sink, clock


async def run(loop: ControlLoop, plc: FaultyPlc, clock: ManualClock, cycles: int) -> None:
    for _ in range(cycles):
        clock.time = plc.time
        await loop.cycle()
        plc.advance(loop.config.period_s)


async def auto(loop: ControlLoop, plc: FaultyPlc, clock: ManualClock) -> None:
    await run(loop, plc, clock, 5)
    plc.registers[":mode"] = 2.0
    await run(loop, plc, clock, 60)
    assert loop.status.mode is Mode.AUTO


def commands_since(plc: FaultyPlc, t: float) -> list[dict[str, float]]:
    """The pump commands written from plant time ``t`` on (writes without one left out)."""
    out = [{k: w[k] for k in ("v1", "v2") if k in w} for tt, w, _ in plc.log if tt >= t]
    return [w for w in out if w]


# ------------------------------------------------------------- defect 2: a false reading
async def test_a_broken_wire_in_auto_holds_the_pumps_and_stays_bad_until_it_is_repaired():
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    v_before = plc.u.copy()
    t_fault = plc.time
    plc.override["y1"] = 0.01  # 5.5 V -> 0.01 V: inside the range, a broken wire
    await run(loop, plc, clock, 3)
    assert loop.status.mode is Mode.HOLD  # bad_cycles_to_hold = 3
    await run(loop, plc, clock, 100)
    assert loop.status.quality["y1"] == "BAD" and "y1" in loop.status.latched
    assert "disagrees with the model" in loop.status.latched["y1"]
    for w in commands_since(plc, t_fault):  # held at the last good command, never driven
        assert w == {"v1": v_before[0], "v2": v_before[1]}, w
    assert all(
        not faulted or w.keys() <= {":heartbeat", ":mode", "v1", "v2"} for _, w, faulted in plc.log
    )
    assert loop.controller is not None and loop.controller.estimator.resets == 0
    plc.override.clear()  # repaired: the model agrees with the level again
    await run(loop, plc, clock, 2)
    assert loop.status.quality["y1"] == "GOOD" and not loop.status.latched
    assert loop.status.mode is Mode.HOLD  # AUTO only on a new request


async def test_an_operator_acknowledges_a_latched_measurement_by_register_and_command():
    loop, plc, sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.override["y1"] = 4.0  # a jump the rate limit (2 V/s) cannot explain
    await run(loop, plc, clock, 5)
    assert "y1" in loop.status.latched
    plc.registers[":ack"] = 1.0  # the HMI's acknowledge register
    await run(loop, plc, clock, 1)
    assert not loop.status.latched and loop.status.quality["y1"] == "GOOD"
    assert plc.registers[":ack"] == 0.0  # written back: the next ack is a new change
    ack = next(e for e in sink.events if e["kind"] == "acknowledged")
    data = ack["data"]
    assert data["outputs"] == ["y1"] and data["source"] == "ack register"
    # the audit trail: who, what was latched (old) and what the value now is (new)
    assert data["who"] == "ack register" and data["requested"] is None
    assert "disagrees with the model" in data["latched"]["y1"]
    assert data["values"]["y1"] == pytest.approx(4.0)
    plc.override["y1"] = 7.5
    await run(loop, plc, clock, 2)
    assert "y1" in loop.status.latched
    assert loop.commands is not None
    loop.commands.receive("ack", b'{"output": "y1", "id": "k1", "by": "ann"}', "op")
    await run(loop, plc, clock, 1)
    assert not loop.status.latched
    assert sink.events[-1]["kind"] != "command_not_applied"
    acks = [e["data"] for e in sink.events if e["kind"] == "acknowledged"]
    assert acks[-1]["who"] == "ann via zenoh session op" and acks[-1]["id"] == "k1"
    assert acks[-1]["requested"] == "y1" and acks[-1]["outputs"] == ["y1"]


async def test_a_plausible_sensor_step_inside_the_rate_limit_is_caught_by_the_model():
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    resets = loop.controller.estimator.resets
    updates = loop.controller.estimator.updates
    plc.override["y1"] = plc.y[0] - 1.2  # within 2 V/s, but no tank drains 1.2 V in 1 s
    await run(loop, plc, clock, 1)
    assert loop.status.quality["y1"] == "BAD"
    assert "suspect measurement" in loop.status.latched["y1"]
    assert loop.controller.estimator.updates == updates  # nothing learnt from it
    await run(loop, plc, clock, 10)
    assert loop.controller.estimator.resets == resets  # the supervision did not learn it
    plc.override.clear()
    await run(loop, plc, clock, 2)
    assert loop.status.quality["y1"] == "GOOD"


async def test_the_valve_change_is_not_a_suspect_measurement():
    loop, plc, sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.registers["y1:sp"] = 6.0
    await run(loop, plc, clock, 30)
    plc.plant.set_flow_ratios(g1=0.6)  # the paper's valve change
    await run(loop, plc, clock, 150)
    assert "fault" not in sink.kinds() or not any(
        "suspect" in e["message"] for e in sink.events if e["kind"] == "fault"
    )
    assert loop.status.mode is Mode.AUTO
    assert abs(plc.y[0] - 6.0) < 0.05


@pytest.mark.parametrize("value", [math.nan, math.inf, 1e-40, -3e-39])
async def test_nan_inf_and_subnormal_readings_hold_and_write_nothing_from_them(value):
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    v_before = plc.u.copy()
    t_fault = plc.time
    plc.override["y2"] = value
    await run(loop, plc, clock, 3)
    assert loop.status.mode is Mode.HOLD
    assert all(w == {"v1": v_before[0], "v2": v_before[1]} for w in commands_since(plc, t_fault))
    plc.override.clear()
    await run(loop, plc, clock, 2)
    assert loop.status.inputs_good


# --------------------------------------------------- defect 3: a steady plant is healthy
async def test_a_steady_noise_free_plant_in_monitor_is_never_frozen_and_keeps_its_heartbeat():
    loop, plc, sink, clock = tank_loop()
    plc.plant = QuadTankModel(load_params("paper"))  # no noise: bit-identical readings
    await run(loop, plc, clock, 600)
    assert loop.status.mode is Mode.MONITOR and loop.status.inputs_good
    assert "fault" not in sink.kinds()
    beats = [w[":heartbeat"] for _, w, _ in plc.log if ":heartbeat" in w]
    assert beats == [float(k % 65536) for k in range(1, 601)]  # every cycle, in MONITOR
    assert all(w.keys() <= {":heartbeat", ":mode"} for _, w, _ in plc.log)


async def test_a_stuck_sensor_is_frozen_once_the_loop_moves_its_inputs():
    loop, plc, sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.override["y1"] = plc.y[0]  # stuck at an in-range value
    plc.registers["y1:sp"] = 7.0  # the loop drives v1 up; y1 does not answer
    await run(loop, plc, clock, 40)
    assert loop.status.mode is Mode.HOLD
    frozen = [e["message"] for e in sink.events if e["kind"] == "fault"]
    assert any("frozen at" in m and "the model says it should have moved" in m for m in frozen)


# ------------------------------------------------------ defect 4: one late reply is one
async def test_one_timeout_holds_the_output_for_a_cycle_an_outage_reaches_hold_in_n():
    loop, plc, sink, clock = tank_loop()
    await auto(loop, plc, clock)
    for _ in range(20):
        plc.fail_reads = 1  # one late reply
        await run(loop, plc, clock, 4)
        assert loop.status.mode is Mode.AUTO
    plc.fail_reads = 2
    await run(loop, plc, clock, 3)
    assert loop.status.mode is Mode.AUTO
    plc.fail_reads = 3
    t_loss = plc.time
    await run(loop, plc, clock, 3)
    assert loop.status.mode is Mode.HOLD
    change = [e for e in sink.events if e["kind"] == "mode_change"][-1]
    assert change["data"]["reason"] == "communication lost for 3 cycles"
    assert plc.time - t_loss == 3.0


# ------------------------------------------------- defect 6: requests during an outage
async def test_auto_written_during_an_outage_is_refused_with_an_event_manual_is_honoured():
    loop, plc, sink, clock = tank_loop()
    await run(loop, plc, clock, 5)
    plc.registers[":mode"] = 1.0  # MANUAL
    await run(loop, plc, clock, 3)
    assert loop.status.mode is Mode.MANUAL
    plc.fail_reads = 4
    await run(loop, plc, clock, 2)
    plc.registers[":mode"] = 2.0  # AUTO written while the link is down
    await run(loop, plc, clock, 4)
    assert loop.status.mode is Mode.HOLD  # HOLD from the loss; AUTO is not taken
    refused = [e for e in sink.events if e["kind"] == "mode_request_refused"][-1]
    assert refused["message"].startswith("AUTO was written during the communication loss")
    assert plc.registers[":mode"] == 3.0  # the real mode is shown again
    plc.registers[":mode"] = 2.0  # written again once the link is back: granted
    await run(loop, plc, clock, 2)
    assert loop.status.mode is Mode.AUTO
    plc.fail_reads = 3
    await run(loop, plc, clock, 1)
    plc.registers[":mode"] = 1.0  # the operator takes over during the loss
    await run(loop, plc, clock, 3)
    assert loop.status.mode is Mode.MANUAL
    assert sink.events[-1]["kind"] in ("mode_change", "mode_request_honoured")
    assert any(e["kind"] == "mode_request_honoured" for e in sink.events)


# ------------------------------------------------------------ defect 5: stop = hand back
async def test_stop_in_auto_hands_the_loop_back_and_leaves_the_pumps_as_they_are():
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    pumps = plc.u.copy()
    await loop.shutdown()
    assert plc.log[-1][1] == {":mode": 1.0}
    assert list(plc.u) == list(pumps)
    assert loop.status.mode is Mode.MANUAL


async def test_on_stop_keep_writes_nothing():
    loop, plc, _sink, clock = tank_loop(on_stop="keep")
    await auto(loop, plc, clock)
    n = len(plc.log)
    await loop.shutdown()
    assert len(plc.log) == n


# --------------------------------------------- defect 1: no exception ends a loop's task
class _Weird(BaseException):
    pass


class _StrayCancel(asyncio.CancelledError):
    """What asyncua's wait_for2 raises when a reply races the timeout."""


@pytest.mark.parametrize(
    "exc",
    [
        _StrayCancel("reply raced the timeout"),
        _Weird("odd"),
        RuntimeError("bug"),
        GeneratorExit(),
        KeyError(":ack"),
    ],
)
async def test_no_exception_from_the_adapter_ends_the_loop(exc):
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.raise_on_read = exc
    stop = asyncio.Event()
    task = asyncio.create_task(loop.run(stop))
    for _ in range(50):
        await asyncio.sleep(0)
    assert not task.done()
    assert loop.status.mode is Mode.HOLD and not loop.status.comm_ok
    assert "adapter read raised" in loop.faults.active["comm"][0]
    plc.raise_on_read = None
    for _ in range(20):
        plc.advance(1.0)
        await asyncio.sleep(0)
    assert loop.status.comm_ok and "comm" not in loop.faults.active
    stop.set()
    await asyncio.wait_for(task, 5)


async def test_a_genuine_cancellation_still_ends_the_loop():
    loop, _plc, _sink, _clock = tank_loop()
    task = asyncio.create_task(loop.run(asyncio.Event()))
    for _ in range(10):
        await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


@pytest.mark.parametrize("ending", ["raise", "return", "stray-cancel"])
async def test_the_supervisor_restarts_a_loop_whose_task_ended_and_says_so(ending):
    stop = asyncio.Event()
    made: list[ControlLoop] = []
    sink = RecordingSink()

    def factory() -> ControlLoop:
        loop, _plc, _, _clock = tank_loop()
        loop.sink = sink
        if len(made) < 2:

            async def broken(stop: asyncio.Event) -> None:
                if ending == "raise":
                    raise _Weird("defect")
                if ending == "stray-cancel":
                    raise _StrayCancel("stray")

            loop.run = broken  # type: ignore[method-assign]
        made.append(loop)
        return loop

    task = asyncio.create_task(_supervise(factory, stop, first_delay_s=0.01, max_delay_s=0.04))
    while len(made) < 3:
        await asyncio.sleep(0.005)
    await asyncio.sleep(0.05)
    assert not task.done()
    restarts = [e for e in sink.events if e["kind"] == "loop_restart"]
    assert len(restarts) == 2 and restarts[0]["severity"] == "error"
    assert restarts[0]["data"] == {"delay_s": 0.01} and restarts[1]["data"] == {"delay_s": 0.02}
    why = "ended without a stop request" if ending == "return" else "failed"
    assert why in restarts[0]["message"]
    stop.set()
    await asyncio.wait_for(task, 5)


def test_the_frozen_check_asks_the_prior_model_which_inputs_move_which_output():
    from apc_gateway.runtime.measurements import Measurements

    drone = load_loop_config(ROOT / "configs" / "drone-modbus.toml")
    m = Measurements(drone)
    held = {"x": 0.0, "y": 0.0, "z": 1.0, "yaw": 0.5}
    frozen = []
    for k in range(40):  # x is commanded hard; the others are held where they are
        u = np.array([0.5 * (k > 2), 0.0, 0.0, 0.0])
        values = {n: SignalValue(v + (0.01 * k if n == "x" else 0.0)) for n, v in held.items()}
        out = m.check(Reading(values, k, k), float(k), u, None, np.ones(4))
        frozen.append([c.quality.name for c in out])
    assert all(q == ["GOOD"] * 4 for q in frozen)  # yaw does not answer u_x: not frozen
    m = Measurements(drone)
    for k in range(20):  # now x is stuck although u_x moves it (1 % of 40 m in ~12 samples)
        u = np.array([0.5 * (k > 0), 0.0, 0.0, 0.0])
        values = {n: SignalValue(v) for n, v in held.items()}
        out = m.check(Reading(values, k, k), float(k), u, None, np.ones(4))
    assert [c.quality.name for c in out] == ["BAD", "GOOD", "GOOD", "GOOD"]
    assert "should have moved" in out[0].detail


async def test_a_stuck_sensor_that_comes_back_is_good_again_within_two_periods():
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.override["y1"] = plc.y[0]
    plc.registers["y1:sp"] = 7.0
    await run(loop, plc, clock, 40)
    assert loop.status.quality["y1"] == "BAD"
    plc.override.clear()  # the transmitter answers again: the level has moved meanwhile
    await run(loop, plc, clock, 2)
    assert loop.status.quality["y1"] == "GOOD", loop.status.latched


async def test_missed_slots_of_an_overloaded_host_are_not_suspect_measurements():
    loop, plc, sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.registers["y1:sp"] = 7.5  # a large step: the levels move fast
    await run(loop, plc, clock, 3)
    for _ in range(10):  # the host stalls: every reading comes four periods after the last
        clock.time = plc.time
        await loop.cycle()
        plc.advance(4 * loop.config.period_s)
    assert loop.status.mode is Mode.AUTO and not loop.status.latched
    assert not any("suspect" in e["message"] for e in sink.events if e["kind"] == "fault")


async def test_a_frozen_sensor_holds_the_output_from_before_its_stuck_readings_at_the_rate():
    loop, plc, _sink, clock = tank_loop()
    await auto(loop, plc, clock)
    plc.registers["y1:sp"] = 7.5
    await run(loop, plc, clock, 2)
    t_stuck = plc.time
    prev = plc.u.copy()
    plc.override["y1"] = plc.y[0]  # stuck while the loop drives the pumps up
    await run(loop, plc, clock, 30)
    assert loop.status.mode is Mode.HOLD
    # the command computed from the first stuck reading (still the true level), not the
    # ramp the repeated readings caused
    first = commands_since(plc, t_stuck)[0]
    np.testing.assert_allclose(plc.u, [first["v1"], first["v2"]], atol=1e-12)
    assert plc.u[0] < max(w["v1"] for w in commands_since(plc, t_stuck)) - 0.5
    for w in commands_since(plc, t_stuck):
        step = np.abs(np.array([w["v1"], w["v2"]]) - prev)
        assert (step <= 1.0 + 1e-9).all(), (w, prev)  # rate_max 1 V/s at T = 1 s
        prev = np.array([w["v1"], w["v2"]])


def test_prediction_band_skips_an_error_whose_square_overflows():
    """An error beyond ~1.3e154 (a runaway prediction) is not taken into the scale."""
    from apc_gateway.runtime.model_check import PredictionBand

    band = PredictionBand([0.1], [8.0], [True])
    band.take([1e200], [True])
    assert band.scale.tolist() == [0.0]
    band.take([0.01], [True])
    assert band.scale.tolist() == [0.01]


def test_operating_limit_clamp_of_an_empty_vector_is_a_dimension_error():
    from apc_gateway.control import DimensionError, OperatingLimits

    with pytest.raises(DimensionError):
        OperatingLimits(0.0, 1.0, 1).clamp(np.array([]))

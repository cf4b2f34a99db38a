"""PlantRunner with an injected clock: scheduling, heartbeat watchdog, faults, writes."""

import math

import numpy as np
import pytest

from plant_emulators.models.drone import DRONE_SAMPLE_TIME
from plant_emulators.servers.faults import FaultSpecError
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import UnsupportedOperationError, make_plant
from plant_emulators.servers.signal_map import (
    Mode,
    ReadOnlySignalError,
    SignalValueError,
    StatusBit,
    UnknownSignalError,
)


def tank(clock, **kw) -> PlantRunner:
    r = PlantRunner(make_plant("quadtank"), clock=clock, **kw)
    r.start()
    return r


def drone(clock, **kw) -> PlantRunner:
    r = PlantRunner(make_plant("drone"), clock=clock, **kw)
    r.start()
    return r


def bits(r: PlantRunner) -> StatusBit:
    return StatusBit(r.status_word() & 0xFF)


# ------------------------------------------------------------------ scheduler
def test_plant_time_is_exact_at_speed_20(fake_clock) -> None:
    r = tank(fake_clock, speed=20)
    assert r.step_wall == pytest.approx(0.005)
    rng = np.random.default_rng(0)
    # 10 s of wall time, ticks woken 0..90 % of a step late: never an overrun
    for n in range(1, 2001):
        deadline = r.tick(fake_clock.t)
        fake_clock.t = deadline + rng.uniform(0, 0.9) * r.step_wall
        assert deadline == pytest.approx(1000.0 + n * 0.005)
    r.tick(1010.0)
    assert r.steps == 2000
    assert r.plant_time == pytest.approx(200.0, abs=1e-12)
    assert r.overruns == 0 and r.slipped_steps == 0


def test_drone_steps_exactly_its_sample_time(fake_clock) -> None:
    r = drone(fake_clock, speed=10, max_catchup_steps=1000)
    r.tick(fake_clock.advance(1.0))
    assert r.steps == math.floor(1.0 / (DRONE_SAMPLE_TIME / 10))
    assert r.plant_time == r.steps * DRONE_SAMPLE_TIME
    assert r.plant.model.time == pytest.approx(r.plant_time)


def test_polling_does_not_advance_the_plant(fake_clock) -> None:
    r = tank(fake_clock, speed=20)
    r.tick(fake_clock.advance(0.0049))
    for _ in range(100):
        r.snapshot()
    assert r.steps == 0
    r.tick(fake_clock.advance(0.0001))
    assert r.steps == 1


def test_late_tick_catches_up_without_losing_plant_time(fake_clock) -> None:
    r = tank(fake_clock, speed=20, max_catchup_steps=50)
    deadline = r.tick(fake_clock.advance(0.0123))  # 2 steps due: one overrun
    assert (r.steps, r.overruns) == (2, 1)
    assert deadline == pytest.approx(1000.015)
    r.tick(fake_clock.advance(0.2))  # 0.2123 s since start: 42 steps, within the bound
    assert r.steps == 42 and r.slipped_steps == 0
    assert not bits(r) & StatusBit.LAGGING


def test_hopeless_lag_is_bounded_and_slips(fake_clock) -> None:
    r = tank(fake_clock, speed=20, max_catchup_steps=50)
    deadline = r.tick(fake_clock.advance(1.0))  # 200 steps due
    assert r.steps == 50 and r.slipped_steps == 150
    assert bits(r) & StatusBit.LAGGING
    # the time base moved: the next step is due one step after now
    assert deadline == pytest.approx(fake_clock.t + 0.005)
    assert r.plant_time == pytest.approx(50 * 0.1)


def test_runner_rejects_bad_parameters(fake_clock) -> None:
    plant = make_plant("drone")
    for kw in ({"speed": 0}, {"speed": math.inf}, {"heartbeat_timeout": -1}, {"noise_std": -1}):
        with pytest.raises(ValueError):
            PlantRunner(plant, clock=fake_clock, **kw)
    with pytest.raises(SignalValueError, match="needs 4 values"):
        PlantRunner(plant, clock=fake_clock, safe_output=[0, 0])
    with pytest.raises(SignalValueError, match="outside"):
        PlantRunner(plant, clock=fake_clock, safe_output={"u_x": 2})
    with pytest.raises(SignalValueError, match="not a command"):
        PlantRunner(plant, clock=fake_clock, safe_output={"x": 0})
    with pytest.raises(UnsupportedOperationError):
        PlantRunner(plant, clock=fake_clock).set_flow_ratios(0.6)


# -------------------------------------------------------------- plant response
def test_tank_responds_to_pump_voltage(fake_clock) -> None:
    r = tank(fake_clock, speed=20)
    y0 = r.read("y1")
    r.write("v1", 6.0)
    r.tick(fake_clock.advance(0.25))  # 5 s plant time
    assert r.read("v1_applied") == 6.0
    assert r.read("y1") > y0 + 0.1
    assert r.read("y1") == pytest.approx(0.5 * r.read("h1"))


def test_drone_responds_to_command(fake_clock) -> None:
    r = drone(fake_clock, speed=20)
    r.write("u_x", 0.5)
    r.tick(fake_clock.advance(0.1))
    assert r.read("x") > 0.0 and r.read("y") == 0.0


def test_flow_ratio_change(fake_clock) -> None:
    r = tank(fake_clock)
    r.set_flow_ratios(g1=0.6)
    assert r.plant.model.params.gamma == (0.6, 0.6)
    assert r.status()["gamma"] == [0.6, 0.6]


# --------------------------------------------------------------------- writes
def test_write_validation_is_all_or_nothing(fake_clock) -> None:
    r = tank(fake_clock)
    with pytest.raises(ReadOnlySignalError):
        r.write("y1", 1.0)
    with pytest.raises(ReadOnlySignalError):
        r.write("status", 0)
    with pytest.raises(UnknownSignalError):
        r.write("v3", 1.0)
    for bad in (10.5, math.nan, -1.0):
        with pytest.raises(SignalValueError):
            r.write("v1", bad)
    with pytest.raises(SignalValueError):
        r.write_many({"v1": 4.0, "v2": 11.0})
    assert r.read("v1") == 2.5  # unchanged: nothing of the group applied
    assert r.write_many({"v1": 4.0, "v2": 1.0, "mode_request": 2}) == {
        "v1": 4.0,
        "v2": 1.0,
        "mode_request": 2,
    }
    assert (r.read("v1"), r.read("mode_request")) == (4.0, 2)


# ------------------------------------------------------------------ heartbeat
def test_heartbeat_watchdog(fake_clock) -> None:
    r = tank(fake_clock, speed=20, heartbeat_timeout=2.0, safe_output={"v2": 1.0})
    r.write("v1", 5.0)
    # never written: not armed, a plain client can drive the plant forever
    r.tick(fake_clock.advance(10.0))
    assert not r.fallback_active and not bits(r) & StatusBit.HEARTBEAT_ARMED
    r.write("heartbeat", 7)
    assert bits(r) & StatusBit.HEARTBEAT_ARMED
    # a stale heartbeat while the mode register keeps the outputs with the HMI: no shedding
    for mode in ("MONITOR", "MANUAL"):
        r.write("mode_request", Mode[mode])
        r.tick(fake_clock.advance(5.0))
        assert not r.fallback_active and list(r.applied) == [5.0, 2.5]
    r.write("heartbeat", 8)
    r.write("mode_request", Mode.AUTO)  # the gateway drives the outputs from now on
    r.tick(fake_clock.advance(1.9))
    r.write("heartbeat", 8)  # same value: does not feed the watchdog
    r.tick(fake_clock.advance(0.1))
    assert r.fallback_active
    assert bits(r) & StatusBit.FALLBACK_ACTIVE and bits(r) & StatusBit.ALARM_LATCHED
    r.tick(fake_clock.advance(0.01))
    assert list(r.applied) == [0.0, 1.0]  # the safe output (v1 default 0 V)
    assert r.read("v1_applied") == 0.0
    r.write("v1", 6.0)  # stored during fallback, applied after
    assert r.read("v1") == 6.0 and r.read("v1_applied") == 0.0
    r.write("heartbeat", 9)
    assert not r.fallback_active and not bits(r) & StatusBit.FALLBACK_ACTIVE
    r.tick(fake_clock.advance(0.01))
    assert list(r.applied) == [6.0, 2.5]
    # the alarm stays latched until reset
    assert bits(r) & StatusBit.ALARM_LATCHED
    r.write("alarm_reset", True)
    assert not bits(r) & StatusBit.ALARM_LATCHED
    # HOLD is the gateway's too; an operator taking over (MANUAL) ends the fallback
    r.write("mode_request", Mode.HOLD)
    r.tick(fake_clock.advance(2.0))
    assert r.fallback_active
    r.write("mode_request", Mode.MANUAL)
    r.tick(fake_clock.advance(0.01))
    assert not r.fallback_active
    r.tick(fake_clock.advance(0.01))
    assert list(r.applied) == [6.0, 2.5]


def test_heartbeat_timeout_zero_disables(fake_clock) -> None:
    r = drone(fake_clock, heartbeat_timeout=0)
    r.write("heartbeat", 1)
    r.tick(fake_clock.advance(100.0))
    assert not r.fallback_active


def test_alarm_reset_relatches_while_cause_persists(fake_clock) -> None:
    r = tank(fake_clock, heartbeat_timeout=1.0)
    r.write("heartbeat", 1)
    r.write("mode_request", Mode.AUTO)
    r.tick(fake_clock.advance(1.0))
    assert r.fallback_active
    r.alarm_reset()
    assert bits(r) & StatusBit.ALARM_LATCHED


# --------------------------------------------------------------------- faults
def test_sensor_faults(fake_clock) -> None:
    r = tank(fake_clock, speed=20)
    r.write("v1", 7.0)
    r.inject("nan:y1")
    assert math.isnan(r.read("y1"))
    assert bits(r) & StatusBit.SENSOR_FAULT
    r.inject("freeze:y2")
    frozen = r.read("y2")
    r.tick(fake_clock.advance(1.0))
    assert r.read("y2") == frozen and r.read("h2") * 0.5 != frozen
    assert math.isnan(r.read("y1"))
    assert r.clear("y1")[0].spec == "nan:y1"
    assert r.read("y1") == pytest.approx(0.5 * r.read("h1"))
    r.clear("all")
    assert r.read("y2") == pytest.approx(0.5 * r.read("h2"))
    assert not bits(r) & StatusBit.SENSOR_FAULT
    with pytest.raises(FaultSpecError):
        r.inject("nan:v1")  # a command is no sensor
    with pytest.raises(FaultSpecError):
        r.clear("bogus")


def test_noise_is_seeded_and_per_step(fake_clock) -> None:
    def run(seed):
        clock = type(fake_clock)()
        r = tank(clock, speed=20, noise_std=0.05, seed=seed)
        r.inject("noise:h1:0.5")
        out = []
        for _ in range(20):
            r.tick(clock.advance(0.005))
            out.append((r.read("y1"), r.read("h1")))
        return np.array(out), r

    a, r = run(1)
    b, _ = run(1)
    np.testing.assert_array_equal(a, b)
    assert np.std(np.diff(a[:, 0])) > 0.01  # fresh noise every step
    assert r.read("y1") != pytest.approx(0.5 * r.plant.model.levels[0], abs=1e-9)


def test_comm_faults_and_silence_expiry(fake_clock) -> None:
    r = drone(fake_clock)
    r.inject("silence:2")
    r.inject("delay:100")
    r.inject("exception:4")
    comm = r.comm_faults()
    assert comm.silent and comm.delay == pytest.approx(0.1) and comm.exception_code == 4
    assert bits(r) & StatusBit.COMM_FAULT
    r.tick(fake_clock.advance(2.0))
    assert not r.comm_faults().silent
    assert [f.spec for f in r.faults()] == ["delay:100", "exception:4"]
    r.clear("all")
    assert not r.comm_faults().any


def test_drop_calls_every_listener(fake_clock) -> None:
    r = drone(fake_clock)
    calls = []
    r.add_drop_listener(lambda: calls.append("a"))

    def broken():
        raise RuntimeError("boom")

    r.add_drop_listener(broken)
    r.add_drop_listener(lambda: calls.append("b"))
    r.inject("drop")
    assert calls == ["a", "b"]
    assert r.faults() == []  # one shot


def test_status_is_plain_data(fake_clock) -> None:
    r = tank(fake_clock)
    r.inject("nan:y1")
    st = r.status()
    assert st["plant"] == "quadtank" and st["params"] == "paper"
    assert st["values"]["y1"] is None  # NaN as null
    assert st["faults"] == ["nan:y1"]
    assert "sensor_fault" in st["status_bits"]

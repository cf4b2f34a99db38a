"""Reliability against the emulator: server restarts, bad sensors, gateway restarts."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math

import numpy as np
from conftest import emulator, gateway, loop_config, plant_time, until

from apc_gateway.control import ArxModel
from plant_emulators.models import QUADTANK_PARAMETER_SETS, QuadTankModel
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

SPEED = 40.0  # the tank's 1 s period is 25 ms of wall time


async def test_emulator_restart_goes_to_hold_then_monitor_and_resumes_on_request():
    async with emulator(speed=SPEED) as emu:
        _, port = emu.modbus_address
    first = emulator(speed=SPEED, port=port)
    emu = await first.__aenter__()
    try:
        cfg = loop_config(
            "quadtank-modbus.toml",
            emu,
            plant={"reconnect_initial_s": 0.01, "reconnect_max_s": 0.02, "timeout_s": 0.05},
        )
        current = {"emu": emu}
        async with gateway(cfg, speed=SPEED, clock_source=lambda: plant_time(current["emu"])) as gw:
            await until(lambda: len(gw.trace.t) > 2, 10, "first cycles")
            emu.runner.write("mode_request", 2)
            await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO")
            emu.runner.write("y1_sp", 6.0)
            await asyncio.sleep(0.5)
            await first.__aexit__(None, None, None)  # the PLC goes away
            await until(lambda: gw.loop.status.mode.name == "HOLD", 5, "HOLD after the loss")
            await asyncio.sleep(0.3)  # stays down for a while (12 periods)
            second = emulator(speed=SPEED, port=port)
            emu2 = await second.__aenter__()
            current["emu"] = emu2
            back = asyncio.get_running_loop().time()
            try:
                await until(lambda: gw.trace.status[-1]["comm_ok"], 5, "reconnection")
                reconnected = next(
                    w
                    for w, s in zip(gw.trace.wall, gw.trace.status, strict=True)
                    if w >= back and s["comm_ok"]
                )
                # within two periods of the server being back
                assert reconnected - back <= 2 * cfg.period_s / SPEED + 0.01
                await asyncio.sleep(0.5)  # 20 periods
                # the restarted PLC's register reads its power-up MONITOR: a mode with less
                # authority written during the loss is honoured (docs/plc-interface.md);
                # the gateway watches and writes nothing to the restarted PLC
                assert gw.loop.status.mode.name == "MONITOR"
                assert emu2.runner.read("mode_request") == 0
                emu2.runner.write("y1_sp", 6.0)
                emu2.runner.write("mode_request", 2)  # the operator's new request
                await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO again")
                t0 = plant_time(emu2)
                await until(lambda: plant_time(emu2) > t0 + 80, 10, "80 s of tracking")
                assert abs(emu2.runner.read("y1") - 6.0) < 0.2
                assert "write" not in gw.loop.faults.active  # before the test stops the PLC
            finally:
                await second.__aexit__(None, None, None)
        for s in gw.trace.status:
            assert all(math.isfinite(v) for v in s["u"].values())
    finally:
        await first.__aexit__(None, None, None)


async def _auto_tank(gw, emu):
    await until(lambda: len(gw.trace.t) > 2, 10, "first cycles")
    emu.runner.write("mode_request", 2)
    await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO")


async def test_nan_sensor_is_bad_never_written_and_pauses_adaptation():
    async with emulator(speed=SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu)
        async with gateway(cfg, speed=SPEED, clock_source=lambda: plant_time(emu)) as gw:
            await _auto_tank(gw, emu)
            emu.runner.write("y1_sp", 6.0)
            await asyncio.sleep(0.5)
            est = gw.loop.controller.estimator
            emu.inject("nan:y1")
            await until(lambda: gw.loop.status.quality.get("y1") == "BAD", 2, "BAD quality")
            updates, examined, v1 = est.updates, est.examined, emu.runner.read("v1")
            n_fault = len(gw.trace.t)
            await asyncio.sleep(0.4)  # 16 periods of bad data
            assert est.updates == updates and est.examined == examined  # adaptation paused
            assert emu.runner.read("v1") == v1  # nothing written from bad data
            assert gw.loop.status.mode.name == "HOLD"  # after 3 bad cycles
            assert "signal:y1" in gw.loop.faults.active
            assert all(s["good"] is False for s in gw.trace.status[n_fault + 1 :])
            emu.clear("all")
            await until(lambda: gw.loop.status.quality.get("y1") == "GOOD", 2, "GOOD again")
            # adaptation resumes (in HOLD, tracking) once the histories hold measured data:
            # the estimator examines samples again (whether one is fitted is the noise gate's
            # decision: a plant at rest in HOLD carries nothing to learn)
            await until(lambda: est.examined > examined, 5, "adaptation resumed")
            assert "signal:y1" not in gw.loop.faults.active
            emu.runner.write("mode_request", 2)
            await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO again")


async def test_out_of_range_and_frozen_sensors_are_bad():
    async with emulator(speed=SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu)
        async with gateway(cfg, speed=SPEED, clock_source=lambda: plant_time(emu)) as gw:
            await _auto_tank(gw, emu)
            emu.inject("noise:y2:40")  # a broken transmitter: far outside 0-10 V
            await until(lambda: gw.loop.status.quality.get("y2") == "BAD", 2, "y2 BAD")
            msg = gw.loop.faults.active["signal:y2"][0]
            assert "outside the range [0, 10]" in msg or "changes at" in msg
            emu.clear("all")
            await until(lambda: "signal:y2" not in gw.loop.faults.active, 3, "y2 recovery")
            emu.runner.write("mode_request", 2)  # AUTO again, then a step on y1
            await until(lambda: gw.loop.status.mode.name == "AUTO", 5, "AUTO again")
            emu.inject("freeze:y1")
            emu.runner.write("y1_sp", 6.5)
            # frozen_cycles = 3 in the shipped file: bad after 3 identical readings while the
            # model says y1 should have moved 1 % of its range (the pumps answer the step)
            await until(lambda: "signal:y1" in gw.loop.faults.active, 3, "frozen y1")
            assert "frozen at" in gw.loop.faults.active["signal:y1"][0]
            emu.clear("all")
            await until(
                lambda: "signal:y1" not in gw.loop.faults.active,
                3,
                "y1 recovery",
                lambda: gw.loop.faults.active,
            )


def _one_step_rms(model: ArxModel, params) -> float:
    """RMS one-step error (V) of an increments model on a noise-free PRBS test of the tank."""
    plant = QuadTankModel(params)
    rng = np.random.default_rng(7)
    N, hold = 600, 5
    v0 = np.asarray(params.v_nominal, dtype=float)
    u = v0 + 0.4 * np.repeat(rng.choice([-1.0, 1.0], size=(N // hold, 2)), hold, axis=0)
    y = np.empty((N + 1, 2))
    y[0] = plant.outputs()
    for k in range(N):
        y[k + 1] = plant.step(u[k], 1.0)
    dy, du = np.diff(y, axis=0), np.diff(np.vstack([v0, u]), axis=0)  # dy[k] = y(k+1) - y(k)
    n, m = model.n, model.m
    err = [
        dy[k] - model.predict_one(dy[k - n : k][::-1], du[k - m + 1 : k + 1][::-1])
        for k in range(max(n, m), N)
    ]
    return float(np.sqrt(np.mean(np.square(err))))


async def test_warm_start_predicts_better_than_a_cold_start(tmp_path, caplog):
    warm_dir, cold_dir = tmp_path / "warm", tmp_path / "cold"
    warm_dir.mkdir()
    cold_dir.mkdir()
    # The plant is not the one the shipped prior was fitted on: pumps 25 % weaker and the
    # valve at g1 = 0.6, so a model learnt on it predicts clearly better than the prior.
    params = dataclasses.replace(QUADTANK_PARAMETER_SETS["paper"], k=(1.2, 1.2), gamma=(0.6, 0.6))

    def fresh_plant() -> PlantRunner:  # noise-free, so the errors measure the model
        return PlantRunner(make_plant("quadtank", params), speed=SPEED, noise_std=0.0)

    async def run(state_dir, steps, hold):
        async with emulator(speed=SPEED, runner=fresh_plant()) as emu:
            cfg = loop_config("quadtank-modbus.toml", emu)
            # without sensor noise a level at rest repeats exactly: no frozen-value check
            # and no dead zone (it is there for the noise): every sample adapts
            outputs = [o.model_copy(update={"frozen_cycles": None}) for o in cfg.outputs]
            ctrl = cfg.controller
            adaptation = ctrl.adaptation.model_copy(update={"dead_zone": 0.0})
            cfg = cfg.model_copy(
                update={
                    "outputs": outputs,
                    "controller": ctrl.model_copy(update={"adaptation": adaptation}),
                }
            )
            runner = emu.runner
            y0 = np.array([runner.read("y1"), runner.read("y2")])
            clock = lambda: plant_time(emu)  # noqa: E731
            async with gateway(cfg, speed=SPEED, clock_source=clock, state_dir=state_dir) as gw:
                await _auto_tank(gw, emu)
                start = len(gw.trace.t)
                for k, (a, b) in enumerate(steps):
                    runner.write_many({"y1_sp": float(y0[0] + a), "y2_sp": float(y0[1] + b)})
                    t0 = plant_time(emu)
                    await until(lambda t0=t0: plant_time(emu) > t0 + hold, 10, f"step {k}")
            return gw, np.array(gw.trace.errors[start:])

    learn, _ = await run(warm_dir, [(0.6, -0.3), (-0.4, 0.5), (0.8, 0.2), (0.2, -0.1)], 60)
    # the estimator learns only from samples that carry information beyond the noise (the
    # live run's sampling jitter is noise to it): measured 137-160 of the 240 s
    assert learn.loop.controller.estimator.updates > 100
    assert (warm_dir / "quadtank.json").exists()
    # the same test on two identical fresh plants: warm (saved state) and cold (prior)
    test_steps = [(0.5, 0.3), (-0.3, -0.2)]
    warm, warm_err = await run(warm_dir, test_steps, 30)
    cold, cold_err = await run(cold_dir, test_steps, 30)
    assert warm.loop.status.warm_started and not cold.loop.status.warm_started
    assert warm.loop.controller.estimator.updates > learn.loop.controller.estimator.updates
    assert cold.loop.controller.estimator.updates < learn.loop.controller.estimator.updates
    # What warm starting buys, measured without the real-time sampling jitter of the live
    # runs (at speed 40 it shows as 0.003-0.005 V of one-step error during transients, as
    # large as the model difference: comparing the live errors failed 1 run in 5): the
    # model the loop saved predicts this plant better than the prior it started from.
    prior = ArxModel(
        np.asarray(learn.loop.config.controller.prior.A),
        np.asarray(learn.loop.config.controller.prior.B),
    )
    learnt, base = _one_step_rms(learn.loop.controller.model, params), _one_step_rms(prior, params)
    assert learnt < 0.5 * base, (learnt, base)  # measured 0.0026-0.0040 against 0.0105 V
    n = min(len(warm_err), len(cold_err), 40)  # the first cycles in AUTO, for the record
    assert np.isfinite(warm_err[:n]).all() and np.isfinite(cold_err[:n]).all()

    # a truncated state file is ignored with one clear warning, and the loop runs cold
    state = warm_dir / "quadtank.json"
    state.write_text(state.read_text()[:100])
    caplog.set_level(logging.WARNING)
    async with emulator(speed=SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu)
        async with gateway(
            cfg, speed=SPEED, clock_source=lambda: plant_time(emu), state_dir=warm_dir
        ) as gw:
            await until(lambda: gw.loops and gw.loop.controller is not None, 5, "controller")
            assert not gw.loop.status.warm_started
    warnings = [r.getMessage() for r in caplog.records if "ignoring saved state" in r.getMessage()]
    assert len(warnings) == 1
    assert "truncated or corrupt" in warnings[0]


async def test_a_steady_noise_free_plant_in_monitor_never_sheds():
    """The README's emulator (no --noise): a steady plant the gateway only watches."""
    async with emulator(speed=SPEED, noise=0.0, heartbeat_timeout=0.3) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu)
        async with gateway(cfg, speed=SPEED, clock_source=lambda: plant_time(emu)) as gw:
            await until(lambda: len(gw.trace.t) > 120, 20, "120 cycles in MONITOR")
            assert gw.loop.status.mode.name == "MONITOR"
            assert not gw.loop.faults.active, gw.loop.faults.active
            assert all(s["good"] for s in gw.trace.status[1:])
            status = emu.runner.status()
            assert status["heartbeat_armed"] and not status["fallback_active"]
            assert emu.runner.read("v1_applied") == emu.runner.read("v1") == 2.5

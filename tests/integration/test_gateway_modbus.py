"""The gateway against the emulated plants over real Modbus TCP (and real Zenoh)."""

from __future__ import annotations

import numpy as np
from conftest import emulator, free_port, gateway, loop_config, plant_time, until

from apc_gateway.control import overshoot
from plant_emulators.models.drone import DRONE_SAMPLE_TIME

TANK_SPEED = 40.0


def _window(trace, t0, t1):
    idx = [i for i, t in enumerate(trace.t) if t0 <= t < t1]
    return idx


async def test_tank_tracks_setpoint_steps_and_publishes_telemetry(subscribers, tmp_path):
    zport = free_port()
    async with emulator(speed=TANK_SPEED) as emu:
        cfg = loop_config("quadtank-modbus.toml", emu, zenoh_port=zport)
        async with gateway(
            cfg, speed=TANK_SPEED, clock_source=lambda: plant_time(emu), state_dir=tmp_path
        ) as gw:
            runner = emu.runner
            await until(lambda: len(gw.trace.t) > 2, 10, "first cycles")
            tele = subscribers(zport, "apc/lab/quadtank/telemetry")
            events = subscribers(zport, "apc/lab/quadtank/events")
            await until(lambda: plant_time(emu) > 5, 10, "plant time 5 s")
            runner.write("mode_request", 2)  # the HMI asks for AUTO
            await until(lambda: plant_time(emu) > 10, 10, "plant time 10 s")
            runner.write("y1_sp", 6.5)
            await until(lambda: plant_time(emu) > 110, 20, "plant time 110 s")
            runner.write("y2_sp", 4.5)
            await until(lambda: plant_time(emu) > 210, 20, "plant time 210 s")
        trace = gw.trace
    modes = [s["mode"] for s in trace.status]
    assert "AUTO" in modes and modes[-1] == "AUTO"
    y = np.array([[s["y"]["y1"], s["y"]["y2"]] for s in trace.status])
    for out, (t_step, t_end, y0, target) in {
        0: (10, 110, 5.48, 6.5),
        1: (110, 210, 3.67, 4.5),
    }.items():
        win = _window(trace, t_step + 1, t_end)
        tail = _window(trace, t_end - 10, t_end)
        # within 2 % of the 0-10 V range at the end of the step
        assert np.max(np.abs(y[tail, out] - target)) < 0.2
        assert overshoot(y[win, out], y0, target) < 15.0
    # the other level stays put while one steps (the coupling is compensated)
    win = _window(trace, 11, 110)
    assert np.max(np.abs(y[win, 1] - 3.67)) < 0.3
    # telemetry and events arrived at a real subscriber, with the documented content
    await until(lambda: len(tele.records) > 50, 5, "telemetry records")
    rec = tele.records[-1]
    assert rec["schema"] == "apc-gateway/telemetry/1"
    assert rec["loop"] == "quadtank" and rec["site"] == "lab"
    assert set(rec["y"]) == {"y1", "y2"} and set(rec["u"]) == {"v1", "v2"}
    assert rec["mode"] == "AUTO" and rec["quality"] == {"y1": "GOOD", "y2": "GOOD"}
    seqs = [r["seq"] for r in tele.records]
    assert seqs == sorted(seqs)
    kinds = [e["kind"] for e in events.records]
    assert "mode_change" in kinds
    change = next(e for e in events.records if e["kind"] == "mode_change")
    assert change["data"] == {
        "from": "MONITOR",
        "to": "AUTO",
        "reason": "operator request",
        "who": "PLC register",
    }


async def test_drone_flies_four_waypoints():
    # T = 66 ms: at speed 10 a cycle every 6.6 ms wall, which a loaded 2-core host misses
    # (the flight then lags the plant clock); speed 5 leaves the gateway 13 ms a cycle
    speed = 5.0
    waypoints = [
        (1.0, 1.0, 1.0, 0.5),
        (2.0, -1.0, 1.5, 0.0),
        (0.0, 0.0, 0.5, -0.5),
        (-1.0, 2.0, 1.0, 1.0),
    ]
    async with emulator("drone", speed=speed, noise=0.0) as emu:
        cfg = loop_config("drone-modbus.toml", emu)
        async with gateway(cfg, speed=speed, clock_source=lambda: plant_time(emu)) as gw:
            runner = emu.runner
            await until(lambda: len(gw.trace.t) > 5, 10, "first cycles")
            runner.write("mode_request", 2)
            reached = []
            for wp in waypoints:
                t0 = plant_time(emu)
                runner.write_many(dict(zip(("x_sp", "y_sp", "z_sp", "yaw_sp"), wp, strict=True)))
                await until(lambda t0=t0: plant_time(emu) > t0 + 10.0, 20, "10 s of flight")
                reached.append(tuple(gw.trace.status[-1]["y"][k] for k in ("x", "y", "z", "yaw")))
        trace = gw.trace
    for wp, pos in zip(waypoints, reached, strict=True):
        np.testing.assert_allclose(pos, wp, atol=0.02)
    for s in trace.status:
        assert all(abs(v) <= 1.0 for v in s["u"].values())
    assert all(np.isfinite(list(s["u"].values())).all() for s in trace.status if s["u"])
    assert cfg.period_s == DRONE_SAMPLE_TIME

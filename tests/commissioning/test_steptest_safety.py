"""The step test's safety on the emulated tank: ranges, rates, test limits, revoking TEST.

Every write the emulator receives (through its real Modbus server) is recorded by the
lockstep harness and checked, not what the gateway meant to write.
"""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

import numpy as np
from lockstep import Lockstep, lockstep

from apc_gateway.app import build_adapter
from apc_gateway.commissioning.signals import design_signal
from apc_gateway.commissioning.steptest_run import StepTestResult, run_step_test
from apc_gateway.config import load_loop_config
from apc_gateway.datafile import read_datafile
from plant_emulators.models import load_params
from plant_emulators.servers.plants import QuadTankPlant

ROOT = Path(__file__).resolve().parents[2]
LOOP = ROOT / "configs" / "quadtank-modbus.toml"
T = 1.0
RATE = 1.0  # V per s: the loop file's rate_max of v1 and v2
U0 = np.array([2.5, 2.5])  # the emulator's nominal pumps


async def _run(
    tmp: Path,
    *,
    amplitude: float,
    limits: list[tuple[float, float]],
    events: list[tuple[float, str, int]] = (),
    duration: float = 300.0,
) -> tuple[StepTestResult, Lockstep, Path]:
    async with lockstep(QuadTankPlant(load_params("paper")), noise=0.002, seed=7) as ls:
        cfg = ls.config(load_loop_config(LOOP))
        ls.clock.at(5.0, lambda: ls.runner.write("mode_request", cfg.mode.codes["TEST"]))
        for t, name, value in events:
            ls.clock.at(t, lambda name=name, value=value: ls.runner.write(name, value))
        signal = design_signal(
            "prbs", [amplitude] * 2, tau_s=6.0, period_s=T, duration_s=duration, seed=2
        )
        out = tmp / "data.csv"
        result = await run_step_test(
            cfg,
            signal,
            limits,
            out,
            adapter=build_adapter(cfg, clock=ls.clock.now),
            clock=ls.clock,
        )
        return result, ls, out


def _input_writes(ls: Lockstep) -> list[tuple[float, np.ndarray]]:
    return [
        (w["t"], np.array([w.get("v1", np.nan), w.get("v2", np.nan)]))
        for w in ls.writes
        if "v1" in w or "v2" in w
    ]


def test_no_write_leaves_an_input_range_or_rate_even_with_steps_four_times_the_rate(tmp_path):
    # +-2 V PRBS: a switch asks for 4 V in one period, the rate limit allows 1 V
    result, ls, _ = await_(_run(tmp_path, amplitude=2.0, limits=[(0.0, 10.0)] * 2))
    assert result.state == "finished", result.reason
    writes = _input_writes(ls)
    assert len(writes) >= 300
    previous = U0
    worst = 0.0
    for _t, u in writes:
        assert np.isfinite(u).all()
        assert np.all(u >= 0.0) and np.all(u <= 10.0), u
        worst = max(worst, float(np.max(np.abs(u - previous))))
        previous = u
    assert worst <= RATE * T + 1e-6, worst
    assert worst >= RATE * T - 1e-6  # the limit was reached: the check was not vacuous
    np.testing.assert_allclose(writes[-1][1], result.u0, atol=1e-6)  # back where it began


def test_a_cv_outside_its_test_limit_aborts_in_that_period_and_restores_the_inputs(tmp_path):
    hi = 5.6  # y1 starts at about 5.48 V: the +-1 V test takes it out within a minute
    result, ls, out = await_(_run(tmp_path, amplitude=1.0, limits=[(0.0, hi), (0.0, 10.0)]))
    assert result.state == "aborted"
    assert "y1" in result.reason and "outside its test limits" in result.reason
    df = read_datafile(out)
    t = np.array(df.column("time"))
    y1 = np.array(df.column("y.y1"))
    modes = df.column("mode")
    first_out = int(np.flatnonzero(y1 > hi)[0])
    assert modes[first_out] == "MANUAL"  # the cycle that read it left TEST
    assert modes[first_out - 1] == "TEST"
    t_abort = t[first_out] - (ls.clock.wall() - ls.clock.time)  # plant time of that cycle
    # after the abort every input write moves towards the values before the test
    writes = _input_writes(ls)
    after = [u for tw, u in writes if tw >= t_abort - 1e-9]
    dist = [float(np.max(np.abs(u - result.u0))) for u in after]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(dist)), dist
    assert dist[-1] < 1e-6
    kinds = [e["kind"] for e in result.events]
    assert "test_aborted" in kinds and "test_inputs_restored" in kinds


def test_revoking_test_stops_it_at_once(tmp_path):
    result, ls, out = await_(
        _run(tmp_path, amplitude=0.5, limits=[(0.0, 10.0)] * 2, events=[(60.5, "mode_request", 1)])
    )
    assert result.state == "stopped"
    df = read_datafile(out)
    t = np.array(df.column("time")) - (ls.clock.wall() - ls.clock.time)  # plant time
    modes = df.column("mode")
    k = int(np.flatnonzero(t >= 60.5)[0])  # the first cycle after the revoke
    assert modes[k] == "MANUAL" and modes[k - 1] == "TEST"
    assert all(m != "TEST" for m in modes[k:])
    # no test move after the revoke: each write is a step back to the values before it
    writes = _input_writes(ls)
    after = [u for tw, u in writes if tw >= 60.5]
    dist = [float(np.max(np.abs(u - result.u0))) for u in after]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(dist)), dist
    assert dist[-1] < 1e-6
    assert "test_stopped" in [e["kind"] for e in result.events]


def await_(coro):
    return asyncio.run(coro)

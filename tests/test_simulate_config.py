"""``apc-gateway simulate CONFIG --scenario NAME``: the live loop against a plant model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from apc_gateway.cli import main
from apc_gateway.config import ConfigError
from apc_gateway.offline.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def test_tank_scenario_runs_the_live_loop_and_tracks(capsys, tmp_path):
    cfg = ROOT / "configs" / "quadtank-modbus.toml"
    args = [
        "simulate",
        str(cfg),
        "--scenario",
        "tank-min-phase",
        "--json",
        "--report",
        str(tmp_path),
    ]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["final_mode"] == "AUTO"  # the mode request went through the mode register
    rows = {r["name"]: r for r in report["outputs"]}
    assert rows["y1"]["final_error"] < 0.05 and rows["y2"]["final_error"] < 0.05
    assert rows["y1"]["overshoot_pct"] < 15 and rows["y2"]["overshoot_pct"] < 15
    md = (tmp_path / "tank-min-phase.md").read_text()
    assert "| y1 |" in md and "![tank-min-phase](tank-min-phase.png)" in md
    assert (tmp_path / "tank-min-phase.png").stat().st_size > 10_000


def test_drone_scenario_reaches_every_waypoint(capsys):
    import asyncio

    from apc_gateway.config import load_loop_config
    from apc_gateway.offline.loop_sim import simulate_loop

    scenario = load_scenario("drone-waypoints")
    result, _ = asyncio.run(
        simulate_loop(load_loop_config(ROOT / "configs" / "drone-modbus.toml"), scenario)
    )
    for ev in scenario.sorted_events()[1:]:
        end = np.searchsorted(result.t, ev.t + 11.5)
        target = [ev.setpoints[k] for k in ("x", "y", "z", "yaw")]
        np.testing.assert_allclose(result.y[end - 1], target, atol=2e-3)
    assert np.all(np.abs(result.u) <= 1.0)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--scenario", "nope"],
            "unknown scenario 'nope'; simulate takes: tank-min-phase, tank-valve-30s, "
            "tank-disturbance, drone-waypoints",
        ),
        (["--scenario", "drone-waypoints"], "the loop has 2 outputs and 2 inputs, the plant 4"),
        (["--scenario", "tank-min-phase", "--plant", "drone"], "does not match scenario"),
        ([], "a loop file needs --scenario NAME"),
        (["--scenario", "missing.toml"], "missing.toml: no such scenario (shipped: "),
    ],
)
def test_bad_simulations_exit_2_with_a_reason(capsys, argv, message):
    assert main(["simulate", str(ROOT / "configs" / "quadtank-modbus.toml"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_scenario_files_are_validated_with_key_paths(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nplant = "quadtank"\nduration_s = 10\n[[events]]\nt = -1\nmod = "AUTO"\n'
    )
    with pytest.raises(ConfigError) as info:
        load_scenario(str(bad))
    assert f"{bad}: events[0].t: must be >= 0, got -1" in info.value.errors
    assert (
        f"{bad}: events[0].mod: unknown key (check the spelling); did you mean 'mode'?"
        in info.value.errors
    )


def _simulate(name: str):
    import asyncio

    from apc_gateway.config import load_loop_config
    from apc_gateway.offline.loop_sim import simulate_loop

    cfg = load_loop_config(ROOT / "configs" / "quadtank-modbus.toml")
    return asyncio.run(simulate_loop(cfg, load_scenario(name)))[0]


def test_valve_change_at_30_s_scenario_tracks_the_steps_after_it():
    res = _simulate("tank-valve-30s")
    err = np.abs(res.y - res.ysp)
    # measured: mean |e| 0.004-0.005 V (noise 0.002 V) at the end of each window after it
    for end in (99, 199, 399):
        assert err[end - 10 : end].mean(axis=0).max() < 0.02, end
    assert res.resets == 0  # a slow valve change is not an outlier


def test_sensor_step_scenario_resets_and_holds_the_measured_level():
    res = _simulate("tank-disturbance")
    assert res.reset_times == (60.0, 200.0)  # one reset per edge of the +0.3 V offset
    dev = np.abs(res.y - res.ysp)
    for end in (
        199,
        259,
        359,
    ):  # back on the setpoint before each event (measured 0.003-0.005 V, noise 0.005 V)
        assert dev[end - 10 : end, 0].mean() < 0.03, end
    # the +0.5 V step after the two resets: measured overshoot 9.4 % (noise above the dead
    # zone); 30 % when the samples right after a reset were fitted
    step = res.y[260:, 0]
    assert (step.max() - 6.0) / 0.5 < 0.15


def test_shipped_scenarios_are_package_data() -> None:
    """A wheel (container) install must have them: they live inside the package."""
    import tomllib

    import apc_gateway
    from apc_gateway.offline.scenario import SCENARIO_DIR

    pkg = Path(apc_gateway.__file__).resolve().parent
    assert pkg / "scenarios" == SCENARIO_DIR
    names = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
    assert names == ["drone-waypoints", "tank-disturbance", "tank-min-phase", "tank-valve-30s"]
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "scenarios/*.toml" in pyproject["tool"]["setuptools"]["package-data"]["apc_gateway"]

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
            "tank-disturbance, drone-waypoints, mixer-steps",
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
    assert names == [
        "drone-waypoints",
        "mixer-steps",
        "tank-disturbance",
        "tank-min-phase",
        "tank-valve-30s",
    ]
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "scenarios/*.toml" in pyproject["tool"]["setuptools"]["package-data"]["apc_gateway"]


# ------------------------------------------------ simulate on the user's own model
def _mixer_with_prior(tmp_path: Path, scale: float = 1.0) -> Path:
    """The mixer loop file with the true model (B scaled) as its prior."""
    from apc_gateway.commissioning.loopfile import updated_loop_text
    from plant_emulators.models.arx_file import load_arx_model

    spec = load_arx_model(ROOT / "configs" / "models" / "mixer-2x3.toml")
    text = (ROOT / "configs" / "mixer-modbus.toml").read_text()
    path = tmp_path / "mixer.toml"
    path.write_text(updated_loop_text(text, spec.A, spec.B * scale))
    return path


def test_tank_loop_on_its_own_prior_as_the_plant(capsys):
    cfg = ROOT / "configs" / "quadtank-modbus.toml"
    argv = ["simulate", str(cfg), "--scenario", "tank-min-phase", "--plant", "identified"]
    assert main([*argv, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["plant"] == "identified" and report["final_mode"] == "AUTO"
    assert report["notes"] == ["1 flow-ratio event(s) left out: the plant is a linear model"]
    rows = {r["name"]: r for r in report["outputs"]}
    assert rows["y1"]["final_error"] < 0.05 and rows["y2"]["final_error"] < 0.05
    assert rows["y1"]["overshoot_pct"] < 5 and rows["y2"]["overshoot_pct"] < 5


def test_mixer_on_a_model_file_and_on_a_pessimistic_one(capsys, tmp_path):
    loop = _mixer_with_prior(tmp_path)
    model = ROOT / "configs" / "models" / "mixer-2x3.toml"
    argv = ["simulate", str(loop), "--scenario", "mixer-steps", "--plant", f"arx:{model}"]
    assert main([*argv, "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["outputs"]}
    assert rows["q1"]["final_error"] < 0.1 and rows["q2"]["final_error"] < 0.1
    # a pessimistic model (five of B's coefficients 40 % above the prior's), a user scenario
    slow = tmp_path / "pessimistic.toml"
    slow.write_text(
        model.read_text()
        .replace("B = [\n  [[0.2,", "B = [\n  [[0.28,")
        .replace("[[0.05, 0.25, -0.1]],\n  [[0.12", "[[0.07, 0.35, -0.14]],\n  [[0.168")
    )
    assert slow.read_text() != model.read_text()
    scen = tmp_path / "steps.toml"
    scen.write_text(
        'name = "two-steps"\nplant = "arx"\nduration_s = 300\nnoise_std = 0.01\n'
        '[[events]]\nt = 5\nmode = "AUTO"\n[[events]]\nt = 20\nsetpoints = { q1 = 44.0 }\n'
    )
    argv = ["simulate", str(loop), "--scenario", str(scen), "--plant", f"arx:{slow}", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scenario"] == "two-steps" and report["final_mode"] == "AUTO"
    rows = {r["name"]: r for r in report["outputs"]}
    assert rows["q1"]["final_error"] < 0.1  # the adaptation copes with the gain error


@pytest.mark.parametrize(
    ("plant", "loop", "message"),
    [
        ("identified", "mixer-modbus.toml", "the loop file has no [controller.prior]"),
        ("arx:configs/models/mixer-2x3.toml", "quadtank-modbus.toml", "outputs are q1, q2"),
        ("arx:/nonexistent.toml", "quadtank-modbus.toml", "cannot read"),
        ("bogus", "quadtank-modbus.toml", "expected quadtank, drone, arx, all, identified"),
    ],
)
def test_simulate_plant_errors_are_one_line(capsys, plant, loop, message):
    cfg = ROOT / "configs" / loop
    scenario = "mixer-steps" if loop.startswith("mixer") else "tank-min-phase"
    argv = ["simulate", str(cfg), "--scenario", scenario, "--plant", plant]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err


def test_an_arx_scenario_needs_a_linear_plant(capsys):
    cfg = ROOT / "configs" / "quadtank-modbus.toml"
    assert main(["simulate", str(cfg), "--scenario", "mixer-steps"]) == 2
    assert "give --plant identified or --plant arx:MODEL.toml" in capsys.readouterr().err


def test_an_arx_model_sampled_at_another_period_is_refused(capsys, tmp_path):
    model = tmp_path / "m.toml"
    text = (ROOT / "configs" / "models" / "mixer-2x3.toml").read_text()
    model.write_text(text.replace("sample_time_s = 1.0", "sample_time_s = 0.5"))
    loop = _mixer_with_prior(tmp_path)
    argv = ["simulate", str(loop), "--scenario", "mixer-steps", "--plant", f"arx:{model}"]
    assert main(argv) == 2
    assert "sampled every 0.5 s, the loop runs every 1 s" in capsys.readouterr().err

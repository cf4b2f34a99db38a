"""``apc-gateway steptest``: bad arguments (one line, exit 2, nothing written to the plant)
and the refusal to test a loop a gateway drives."""

from __future__ import annotations

from pathlib import Path

import pytest
from lockstep import lockstep

from apc_gateway.app import build_adapter
from apc_gateway.cli import main
from apc_gateway.commissioning.signals import design_signal
from apc_gateway.commissioning.steptest_run import StepTestError, run_step_test
from apc_gateway.config import load_loop_config
from plant_emulators.models import load_params
from plant_emulators.servers.plants import QuadTankPlant

ROOT = Path(__file__).resolve().parents[2]
LOOP = ROOT / "configs" / "quadtank-modbus.toml"


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--amplitude", "6"], "--amplitude v1: 6 is not below half its range [0, 10]"),
        (["--amplitude", "v1=0.4"], "--amplitude: no amplitude for v2"),
        (["--amplitude", "v9=0.4"], "no input 'v9' (inputs: v1, v2)"),
        (["--amplitude", "x"], "--amplitude: 'x' is not a number"),
        (["--amplitude", "0.4", "--limit", "y1=5"], "expected OUTPUT=LO:HI"),
        (["--amplitude", "0.4", "--limit", "y1=6:5"], "LO must be below HI"),
        (["--amplitude", "0.4", "--tau", "0.2"], "shorter than the loop's period"),
        (["--amplitude", "0.4", "--signal", "steps", "--duration", "30"], "step sequence"),
    ],
)
def test_bad_arguments_are_one_line_and_touch_nothing(tmp_path, capsys, extra, message):
    argv = ["steptest", str(LOOP), "--tau", "20", "--out", str(tmp_path / "d.csv"), *extra]
    if "--tau" in extra:
        argv[argv.index("--tau") : argv.index("--tau") + 2] = []
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "d.csv").exists()


async def test_a_loop_a_gateway_drives_is_not_tested(tmp_path):
    async with lockstep(QuadTankPlant(load_params("paper"))) as ls:
        cfg = ls.config(load_loop_config(LOOP))
        ls.runner.write("mode_request", cfg.mode.codes["AUTO"])
        signal = design_signal("prbs", [0.4, 0.4], tau_s=20.0, period_s=1.0)
        with pytest.raises(StepTestError, match="the mode register reads AUTO"):
            await run_step_test(
                cfg,
                signal,
                [(0.0, 10.0)] * 2,
                tmp_path / "d.csv",
                adapter=build_adapter(cfg, clock=ls.clock.now),
                clock=ls.clock,
            )
        assert not [w for w in ls.writes if "v1" in w or "v2" in w]

"""Commissioning the emulated quadruple tank: step test -> identify -> --write -> AUTO.

The emulator is the nonlinear tank (the paper's Table 3 parameters) with sensor noise,
served by the real Modbus TCP server; the step test and the closed loop run the live
:class:`~apc_gateway.runtime.ControlLoop` over the loop file's own Modbus adapter, on a
virtual clock locked to the plant (:mod:`tests.commissioning.lockstep`), so the figures
do not depend on the load of the host.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from lockstep import lockstep  # tests/commissioning/lockstep.py (pytest's rootdir import)

from apc_gateway.app import build_adapter
from apc_gateway.cli import main
from apc_gateway.commissioning.signals import design_signal
from apc_gateway.commissioning.steptest_run import run_step_test
from apc_gateway.config import load_loop_config
from apc_gateway.datafile import read_datafile
from apc_gateway.offline import summarize
from apc_gateway.offline.closed_loop import ClosedLoopResult
from apc_gateway.runtime import ControlLoop
from apc_gateway.telemetry.base import NullSink
from plant_emulators.models import load_params
from plant_emulators.servers.plants import QuadTankPlant

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "configs" / "quadtank-modbus.toml"
NOISE = 0.002  # V, as the shipped tank scenarios
# The paper's experiment (apc_gateway/scenarios/tank-min-phase.toml): steps on both
# levels, the valve change g1 0.7 -> 0.6, a double step.
STEPS = [(20.0, {"y1": 6.5}), (150.0, {"y2": 4.5}), (430.0, {"y1": 5.5, "y2": 4.0})]
VALVE_T = 280.0
DURATION = 580.0
FINAL_ERROR_BOUND = 0.05  # V: tests/test_simulate_config.py's bound for the shipped loop


def _prior_free(text: str) -> str:
    """The loop file without its [controller.prior] table (a plant nobody identified)."""
    pattern = r"\n# Increments model.*?\n\[controller\.prior\]\n.*?\n\n"
    return re.sub(pattern, "\n", text, flags=re.S)


async def _steptest(tmp_path: Path, loop_file: Path) -> Path:
    async with lockstep(QuadTankPlant(load_params("paper")), noise=NOISE, seed=3) as ls:
        cfg = ls.config(load_loop_config(loop_file))
        ls.clock.at(5.0, lambda: ls.runner.write("mode_request", cfg.mode.codes["TEST"]))
        signal = design_signal("prbs", [0.4, 0.4], tau_s=20.0, period_s=1.0, duration_s=1200.0)
        out = tmp_path / "tank-steptest.csv"
        result = await run_step_test(
            cfg,
            signal,
            [(2.0, 9.0), (1.0, 8.0)],
            out,
            adapter=build_adapter(cfg, clock=ls.clock.now),
            clock=ls.clock,
        )
        assert result.state == "finished", result.reason
        return out


async def _closed_loop(loop_file: Path) -> tuple[ClosedLoopResult, list]:
    async with lockstep(QuadTankPlant(load_params("paper")), noise=NOISE, seed=5) as ls:
        cfg = ls.config(load_loop_config(loop_file))
        cfg = cfg.model_copy(
            update={"persistence": cfg.persistence.model_copy(update={"path": None})}
        )
        adapter = build_adapter(cfg, clock=ls.clock.now)
        log: list[tuple[float, list[float], list[float], list[float], str]] = []
        holder: list[ControlLoop] = []

        def on_cycle(_st: object) -> None:
            st = holder[0].status
            log.append(
                (
                    ls.t,
                    [st.y.get(o.name, np.nan) for o in cfg.outputs],
                    [st.ysp.get(o.name, np.nan) for o in cfg.outputs],
                    [st.u.get(i.name, np.nan) for i in cfg.inputs],
                    st.mode.name,
                )
            )
            if ls.t >= DURATION - 1:
                stop.set()

        import asyncio

        stop = asyncio.Event()
        loop = ControlLoop(cfg, adapter, NullSink(), clock=ls.clock, on_cycle=on_cycle)
        holder.append(loop)
        ls.clock.at(10.0, lambda: ls.runner.write("mode_request", cfg.mode.codes["AUTO"]))
        for t, sps in STEPS:
            for name, v in sps.items():
                ls.clock.at(t, lambda name=name, v=v: ls.runner.write(f"{name}_sp", v))
        ls.clock.at(VALVE_T, lambda: ls.runner.set_flow_ratios(g1=0.6))
        await loop.run(stop)
    t = np.array([r[0] for r in log])
    keep = t >= 10.0  # from the AUTO request on
    modes = sorted({r[4] for r, k in zip(log, keep, strict=True) if k and r[0] > 12.0})
    res = ClosedLoopResult(
        t=t[keep],
        y=np.array([r[1] for r in log])[keep],
        ysp=np.array([r[2] for r in log])[keep],
        u=np.array([r[3] for r in log])[keep],
        prediction_error=np.zeros((int(keep.sum()), 2)),
        resets=0,
        sample_time=1.0,
        output_names=("y1", "y2"),
        input_names=("v1", "v2"),
    )
    return res, modes


@pytest.fixture(scope="module")
def commissioned(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Step test, identify --write on the shipped loop file; the figures."""
    import asyncio

    tmp = tmp_path_factory.mktemp("tank")
    loop_file = tmp / "quadtank.toml"
    loop_file.write_text(_prior_free(SHIPPED.read_text()))
    assert "[controller.prior]" not in loop_file.read_text()
    data = asyncio.run(_steptest(tmp, loop_file))
    return {"tmp": tmp, "loop": loop_file, "data": data}


def test_the_step_test_records_every_period_with_units(commissioned):
    df = read_datafile(commissioned["data"])
    assert [c.header() for c in df.columns][:4] == ["time [s]", "seq", "mode", "y.y1 [V]"]
    seq = np.array(df.column("seq"))
    assert np.all(np.diff(seq) == 1)
    modes = df.column("mode")
    assert modes.count("TEST") >= 1200
    assert modes[-1] == "MANUAL"


def test_identify_fits_both_levels_to_90_percent_and_write_keeps_the_rest(commissioned, capsys):
    loop_file: Path = commissioned["loop"]
    before = loop_file.read_text()
    argv = ["identify", str(commissioned["data"]), "--loop", str(loop_file), "--json"]
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == 0, err
    report = json.loads(out)
    fits = {k: o["fit_pct"] for k, o in report["outputs"].items()}
    commissioned["fit"] = fits
    assert fits["y1"] >= 90.0 and fits["y2"] >= 90.0, fits
    assert loop_file.read_text() == before  # no --write: nothing written

    assert main([*argv[:-1], "--write"]) == 0
    after = loop_file.read_text()
    start = after.index("[controller.prior]")
    block_start = after.rfind("\n\n", 0, start) + 2
    block_end = after.index("\n\n", start) + 2
    # everything but the inserted block is byte-identical
    assert after[:block_start] + after[block_end:] == before
    cfg = load_loop_config(loop_file)
    assert cfg.controller.prior is not None
    assert np.isfinite(np.array(cfg.controller.prior.A)).all()

    # writing again replaces the block; the rest stays as it was
    assert main([*argv[:-1], "--write"]) == 0
    again = loop_file.read_text()
    s2 = again.index("[controller.prior]")
    b2 = again.rfind("\n\n", 0, s2) + 2
    e2 = again.index("\n\n", s2) + 2
    assert again[:b2] + again[e2:] == before


def test_the_identified_prior_tracks_the_papers_steps_in_auto(commissioned):
    import asyncio

    loop_file: Path = commissioned["loop"]
    if "[controller.prior]" not in loop_file.read_text():
        pytest.skip("needs the identify test's --write")
    res, modes = asyncio.run(_closed_loop(loop_file))
    assert modes == ["AUTO"]
    rows = {r.name: r for r in summarize(res)}
    commissioned["closed_loop"] = {k: vars(v) for k, v in rows.items()}
    for name in ("y1", "y2"):
        assert rows[name].overshoot_pct <= 5.0, (name, vars(rows[name]))
        assert rows[name].final_error < FINAL_ERROR_BOUND, (name, vars(rows[name]))


def test_the_shipped_prior_on_the_same_run_for_comparison(commissioned):
    """The shipped loop file (its hand-fitted prior) through the same run: the reference."""
    import asyncio

    res, modes = asyncio.run(_closed_loop(SHIPPED))
    assert modes == ["AUTO"]
    rows = {r.name: r for r in summarize(res)}
    for name in ("y1", "y2"):
        assert rows[name].final_error < FINAL_ERROR_BOUND, (name, vars(rows[name]))
    print(
        "\nfigures:",
        json.dumps(
            {
                "fit_pct": commissioned.get("fit"),
                "identified": commissioned.get("closed_loop"),
                "shipped": {k: vars(v) for k, v in rows.items()},
            }
        ),
    )

"""A new plant nobody here configured: the 2-output, 3-input ARX mixer with offsets.

``plant-emulator arx --model configs/models/mixer-2x3.toml`` (its runner and its Modbus TCP
or OPC UA server, in process) with the loop files that have no prior
(``configs/mixer-modbus.toml``, ``configs/mixer-opcua.toml``): step test, identify
--write, then AUTO on setpoint steps of both outputs, once over each protocol.
"""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path

import numpy as np
import pytest
from lockstep import lockstep

from apc_gateway.app import build_adapter
from apc_gateway.cli import main
from apc_gateway.commissioning.signals import design_signal
from apc_gateway.commissioning.steptest_run import run_step_test
from apc_gateway.config import load_loop_config
from apc_gateway.offline import summarize
from apc_gateway.offline.closed_loop import ClosedLoopResult
from apc_gateway.runtime import ControlLoop
from apc_gateway.telemetry.base import NullSink
from plant_emulators.models.arx_file import load_arx_model
from plant_emulators.servers.plants import ArxEmulatedPlant

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "configs" / "models" / "mixer-2x3.toml"
NOISE = 0.01  # %, the model file's noise_std
STEPS = [(20.0, {"q1": 45.0}), (150.0, {"q2": 22.0}), (280.0, {"q1": 42.0, "q2": 27.0})]
DURATION = 420.0


def _no_telemetry(cfg):
    return cfg.model_copy(update={"persistence": cfg.persistence.model_copy(update={"path": None})})


async def _steptest(tmp: Path, loop_file: Path, protocol: str) -> Path:
    spec = load_arx_model(MODEL)
    async with lockstep(ArxEmulatedPlant(spec), noise=NOISE, seed=11, protocol=protocol) as ls:
        cfg = _no_telemetry(ls.config(load_loop_config(loop_file)))
        assert cfg.controller.prior is None
        ls.clock.at(3.0, lambda: ls.runner.write("mode_request", cfg.mode.codes["TEST"]))
        signal = design_signal("prbs", [1.0] * 3, tau_s=6.0, period_s=1.0, duration_s=900.0)
        out = tmp / "mixer.csv"
        result = await run_step_test(
            cfg,
            signal,
            [(0.0, 100.0)] * 2,
            out,
            adapter=build_adapter(cfg, clock=ls.clock.now),
            clock=ls.clock,
        )
        assert result.state == "finished", result.reason
        # never outside an input's range or rate, on what the emulator received
        # (OPC UA writes arrive one node at a time: each input's own sequence)
        for name, u0 in zip(("f1", "f2", "f3"), spec.u0.tolist(), strict=True):
            u = np.array([u0] + [w[name] for w in ls.writes if name in w])
            assert u.size > 800, name
            assert np.all(u >= 0.0) and np.all(u <= 20.0), name
            assert np.max(np.abs(np.diff(u))) <= 0.5 + 1e-6, name
        return out


async def _auto(loop_file: Path, protocol: str) -> ClosedLoopResult:
    spec = load_arx_model(MODEL)
    async with lockstep(ArxEmulatedPlant(spec), noise=NOISE, seed=12, protocol=protocol) as ls:
        cfg = _no_telemetry(ls.config(load_loop_config(loop_file)))
        log: list[tuple] = []
        stop = asyncio.Event()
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

        loop = ControlLoop(
            cfg,
            build_adapter(cfg, clock=ls.clock.now),
            NullSink(),
            clock=ls.clock,
            on_cycle=on_cycle,
        )
        holder.append(loop)
        ls.clock.at(5.0, lambda: ls.runner.write("mode_request", cfg.mode.codes["AUTO"]))
        for t, sps in STEPS:
            for name, v in sps.items():
                ls.clock.at(t, lambda name=name, v=v: ls.runner.write(f"{name}_sp", v))
        await loop.run(stop)
    keep = [r[0] >= 10.0 for r in log]
    rows = [r for r, k in zip(log, keep, strict=True) if k]
    assert {r[4] for r in rows} == {"AUTO"}
    return ClosedLoopResult(
        t=np.array([r[0] for r in rows]),
        y=np.array([r[1] for r in rows]),
        ysp=np.array([r[2] for r in rows]),
        u=np.array([r[3] for r in rows]),
        prediction_error=np.zeros((len(rows), 2)),
        resets=0,
        sample_time=1.0,
        output_names=("q1", "q2"),
        input_names=("f1", "f2", "f3"),
    )


@pytest.fixture(scope="module", params=["modbus", "opcua"])
def mixer(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict:
    protocol = request.param
    tmp = tmp_path_factory.mktemp(f"mixer-{protocol}")
    loop_file = tmp / "mixer.toml"
    shutil.copy(ROOT / "configs" / f"mixer-{protocol}.toml", loop_file)
    data = asyncio.run(_steptest(tmp, loop_file, protocol))
    return {"tmp": tmp, "loop": loop_file, "data": data, "protocol": protocol}


def test_identified_b_is_within_10_percent_of_the_true_b(mixer, capsys):
    import json

    loop_file = mixer["loop"]
    argv = ["identify", str(mixer["data"]), "--loop", str(loop_file), "--write", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["written"] is True
    true = load_arx_model(MODEL)
    B = np.array(load_loop_config(loop_file).controller.prior.B)
    A = np.array(load_loop_config(loop_file).controller.prior.A)
    err_b = np.linalg.norm(B - true.B) / np.linalg.norm(true.B)
    err_a = np.linalg.norm(A - true.A) / np.linalg.norm(true.A)
    print(
        f"\nfigures: mixer |B - B_true|/|B_true| = {err_b:.4f}, A: {err_a:.4f}, fit",
        {k: round(v["fit_pct"], 2) for k, v in report["outputs"].items()},
    )
    assert err_b <= 0.10, (err_b, B, true.B)
    # each coefficient that matters (>= 0.05) within 10 % of itself, too
    big = np.abs(true.B) >= 0.05
    rel = np.abs(B - true.B)[big] / np.abs(true.B)[big]
    assert rel.max() <= 0.10, rel
    gains = np.array(
        [[report["outputs"][o]["gains"][i] for i in ("f1", "f2", "f3")] for o in ("q1", "q2")]
    )
    true_gain = np.linalg.solve(np.eye(2) - true.A.sum(axis=0), true.B.sum(axis=0))
    np.testing.assert_allclose(gains, true_gain, rtol=0.1, atol=0.05)


def test_auto_tracks_steps_on_both_outputs(mixer):
    if "[controller.prior]" not in mixer["loop"].read_text():
        pytest.skip("needs the identify test's --write")
    res = asyncio.run(_auto(mixer["loop"], mixer["protocol"]))
    rows = {r.name: r for r in summarize(res)}
    print("\nfigures: mixer AUTO", {k: vars(v) for k, v in rows.items()})
    for name in ("q1", "q2"):
        assert rows[name].final_error < 0.1, vars(rows[name])  # 10 x the noise
        assert rows[name].overshoot_pct < 10.0, vars(rows[name])
    # each step reached: within 0.2 % of the setpoint 60 s after every step
    for t_step, sps in STEPS:
        k = int(np.searchsorted(res.t, t_step + 60.0))
        for name, v in sps.items():
            i = ("q1", "q2").index(name)
            assert abs(res.y[k, i] - v) < 0.2, (t_step, name, res.y[k, i], v)

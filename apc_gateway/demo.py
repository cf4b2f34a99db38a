"""``apc-gateway demo``: the paper's quadruple-tank experiment, end to end.

The composition starts the quadruple-tank emulator (Table 3 parameters, sensor noise
2 mV) as a real Modbus TCP server on loopback, runs the gateway on the shipped loop file
``configs/quadtank-modbus.toml`` (its copy in the package, so a wheel install runs it too;
real Modbus client, real Zenoh telemetry on loopback) and plays an operator's scenario
through the PLC registers, as an HMI would:

====  ========================================================================
t/s   action (plant time)
====  ========================================================================
0     gateway starts in MONITOR
10    HMI requests AUTO (bumpless: the outputs stay where they are)
20    setpoint y1 5.48 -> 6.5 V
150   setpoint y2 3.67 -> 4.5 V
280   valve change g1 0.7 -> 0.6 (the paper's online change; adaptation re-learns)
430   setpoints y1 -> 5.5 V, y2 -> 4.0 V
580   end
====  ========================================================================

It prints progress live and ends with ISE/IAE/ITAE (``T * sum`` from the AUTO request to
the end, T = 1 s) and the overshoot of every setpoint step per level, and writes a PNG plot
of y, ysp and u.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from apc_gateway.app import LoopSpec, install_stop_handlers, run_service
from apc_gateway.config import ConfigError, load_loop_config
from apc_gateway.configs_data import QUADTANK_MODBUS, packaged_loop_file
from apc_gateway.control import iae, ise, itae, overshoot
from apc_gateway.runtime import LoopStatus
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

__all__ = ["SCENARIO", "DemoResult", "run_demo", "run_scenario"]

_log = logging.getLogger(__name__)

SCENARIO: tuple[tuple[float, str, dict[str, float]], ...] = (
    (10.0, "write", {"mode_request": 2}),
    (20.0, "write", {"y1_sp": 6.5}),
    (150.0, "write", {"y2_sp": 4.5}),
    (280.0, "flow", {"g1": 0.6}),
    (430.0, "write", {"y1_sp": 5.5, "y2_sp": 4.0}),
)
END_S = 580.0


def shipped_config() -> Path:
    """The loop file the demo runs: the packaged copy of ``configs/quadtank-modbus.toml``.

    It is package data (:mod:`apc_gateway.configs_data`), so the demo runs from a wheel
    install as well as from a checkout.
    """
    return packaged_loop_file(QUADTANK_MODBUS)


@dataclass
class DemoResult:
    """Trajectories of a demo run, one row per gateway cycle (plant time)."""

    t: list[float] = field(default_factory=list)
    y: list[list[float]] = field(default_factory=list)
    ysp: list[list[float]] = field(default_factory=list)
    u: list[list[float]] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    telemetry_records: int = 0


async def run_scenario(
    *,
    speed: float = 25.0,
    config: Path | None = None,
    state_dir: Path | None = None,
    scenario: tuple[tuple[float, str, dict[str, float]], ...] = SCENARIO,
    end_s: float = END_S,
    progress: bool = True,
    telemetry: bool = True,
) -> DemoResult:
    """Run the scenario against a fresh emulator; return what the gateway saw."""
    path = config or shipped_config()
    base = load_loop_config(path)
    runner = PlantRunner(make_plant("quadtank"), speed=speed, noise_std=0.002, seed=1)
    result = DemoResult()
    async with PlantEmulator(runner, modbus=("127.0.0.1", 0)) as emu:
        assert emu.modbus_address is not None
        host, port = emu.modbus_address
        zenoh_port = _free_port() if telemetry else 0
        cfg = base.model_copy(
            update={
                "plant": base.plant.model_copy(update={"host": host, "port": port}),
                "telemetry": base.telemetry.model_copy(
                    update={"enabled": telemetry, "listen": [f"tcp/127.0.0.1:{zenoh_port}"]}
                ),
            }
        )
        stop = asyncio.Event()
        with contextlib.suppress(RuntimeError):
            install_stop_handlers(stop)
        tmp = tempfile.TemporaryDirectory(prefix="apc-demo-")
        state = state_dir or Path(tmp.name)
        last_print = -math.inf

        def on_cycle(name: str, st: LoopStatus) -> None:
            nonlocal last_print
            t = float(runner.read("plant_time"))
            result.t.append(t)
            result.y.append([st.y.get(o, math.nan) for o in ("y1", "y2")])
            result.ysp.append([st.ysp.get(o, math.nan) for o in ("y1", "y2")])
            result.u.append([st.u.get(i, math.nan) for i in ("v1", "v2")])
            result.mode.append(st.mode.name)
            if progress and t - last_print >= 20.0:
                last_print = t
                print(
                    f"t={t:6.1f} s  {st.mode.name:7s} "
                    f"y1={st.y.get('y1', math.nan):5.2f}/{st.ysp.get('y1', math.nan):5.2f} V  "
                    f"y2={st.y.get('y2', math.nan):5.2f}/{st.ysp.get('y2', math.nan):5.2f} V  "
                    f"v1={st.u.get('v1', math.nan):5.2f} v2={st.u.get('v2', math.nan):5.2f} V",
                    flush=True,
                )

        async def operator() -> None:
            pending = list(scenario)
            while not stop.is_set():
                t = float(runner.read("plant_time"))
                while pending and t >= pending[0][0]:
                    at, kind, values = pending.pop(0)
                    if kind == "write":
                        runner.write_many(values)
                    else:
                        runner.set_flow_ratios(**values)
                    text = f"t={at:.0f} s: {kind} {values}"
                    result.events.append(text)
                    if progress:
                        print(f"  -> {text}", flush=True)
                if t >= end_s:
                    stop.set()
                    return
                await asyncio.sleep(0.01)

        try:
            await asyncio.gather(
                run_service(
                    [LoopSpec(cfg, path)],
                    stop=stop,
                    speed=speed,
                    state_dir=state,
                    telemetry=telemetry,
                    on_cycle=on_cycle,
                ),
                operator(),
            )
        finally:
            tmp.cleanup()
    return result


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def summarize(result: DemoResult, scenario=SCENARIO) -> list[dict[str, float | str]]:
    """Indices per level from the AUTO request to the end, and overshoot of each step."""
    t = np.array(result.t)
    y = np.array(result.y)
    sp = np.array(result.ysp)
    auto = np.array([m == "AUTO" for m in result.mode])
    start = int(np.argmax(auto)) if auto.any() else len(t)
    T = 1.0
    rows: list[dict[str, float | str]] = []
    for i, name in enumerate(("y1", "y2")):
        ys, sps = y[start:, i], sp[start:, i]
        steps = np.flatnonzero(np.abs(np.diff(sps)) > 1e-9) + 1
        worst = 0.0
        bounds = [*steps.tolist(), len(sps)]
        for a, b in itertools.pairwise(bounds):
            if abs(sps[a] - ys[a - 1]) > 0.05:
                worst = max(worst, overshoot(ys[a:b], ys[a - 1], sps[a]))
        rows.append(
            {
                "output": name,
                "ise": float(ise(ys, sps, T)),
                "iae": float(iae(ys, sps, T)),
                "itae": float(itae(ys, sps, T)),
                "overshoot_pct": worst,
                "final_error": float(abs(ys[-1] - sps[-1])) if len(ys) else math.nan,
            }
        )
    return rows


def plot(result: DemoResult, path: Path) -> Path | None:
    """Write a PNG of y, ysp and u; ``None`` when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    t = np.array(result.t)
    y, sp, u = np.array(result.y), np.array(result.ysp), np.array(result.u)
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
    for i, c in ((0, "tab:blue"), (1, "tab:orange")):
        ax1.plot(t, y[:, i], color=c, label=f"y{i + 1}")
        ax1.plot(t, sp[:, i], color=c, linestyle="--", label=f"y{i + 1} setpoint")
        ax2.plot(t, u[:, i], color=c, label=f"v{i + 1}")
    for at, kind, _ in SCENARIO:
        if kind == "flow":
            ax1.axvline(at, color="grey", linestyle=":", label="g1 0.7 -> 0.6")
    ax1.set_ylabel("level sensor (V)")
    ax2.set_ylabel("pump voltage (V)")
    ax2.set_xlabel("plant time (s)")
    ax1.legend(loc="best", fontsize=8)
    ax2.legend(loc="best", fontsize=8)
    ax1.set_title("MIMO-APC on the quadruple tank (emulated, over Modbus TCP)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(*, speed: float = 25.0, out_dir: Path = Path("out"), plot_png: bool = True) -> int:
    """The README's main job; returns the exit code."""
    try:
        load_loop_config(shipped_config())
    except ConfigError as exc:
        print(f"apc-gateway demo: {exc}", file=sys.stderr)
        return 1
    print(
        f"quadruple tank (paper, Table 3) emulated at {speed:g}x over Modbus TCP on loopback, "
        f"gateway on {shipped_config().name}; {END_S:.0f} s of plant time"
    )
    result = asyncio.run(run_scenario(speed=speed))
    if not any(m == "AUTO" for m in result.mode):
        print("apc-gateway demo: the loop never reached AUTO", file=sys.stderr)
        return 1
    print("\nindices from the AUTO request to the end (T*sum, T = 1 s); overshoot per step")
    head = ("level", "ISE", "IAE", "ITAE", "overshoot %", "final |e| V")
    print("{:6s} {:>9s} {:>9s} {:>11s} {:>12s} {:>12s}".format(*head))
    for row in summarize(result):
        print(
            f"{row['output']:6s} {row['ise']:9.3f} {row['iae']:9.3f} {row['itae']:11.1f} "
            f"{row['overshoot_pct']:12.2f} {row['final_error']:12.4f}"
        )
    if plot_png:
        written = plot(result, out_dir / "demo-quadtank.png")
        if written is None:
            print("matplotlib is not installed: no plot (pip install 'apc-gateway[plot]')")
        else:
            print(f"plot written to {written}")
    return 0

"""``apc-gateway bench gateway``: what a cycle of N tank loops costs the gateway.

For each loop count N it starts cheap Modbus responders (:mod:`.responder`: the tank's
register map and plant model, no pymodbus; one process per 50 loops) pinned to one core,
and then, pinned to the other core, in interleaved blocks:

* the gateway (:mod:`.worker`): N loops of the packaged tank file in AUTO, real Modbus
  adapters, one real Zenoh session when telemetry is on, at a 100 ms period
  (``--speed 10``), staggered phases;
* the raw-client floor (:mod:`.floor`): the same requests per cycle on the same
  deadlines from a bare asyncio protocol with ``struct``;
* optionally the gateway of another checkout (``--baseline DIR``, on ``PYTHONPATH``),
  the "before" of a change.

Each reports the CPU seconds of its process over the measured window; the figures are
medians over the blocks: gateway CPU per cycle (us, all threads), the floor's, their
ratio, loops per core at 100 ms (100 ms / CPU per cycle), missed cycles, latency
(read -> compute -> write of a cycle) and schedule jitter p50/p99, requests per cycle.
A shared machine makes absolute times drift between runs: compare within a run.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from apc_gateway.config import load_loop_config
from apc_gateway.configs_data import QUADTANK_MODBUS, QUADTANK_MODBUS_1REQ, packaged_loop_file

__all__ = ["GatewayRun", "cycle_requests", "run_gateway_bench"]

_CONFIG = packaged_loop_file(QUADTANK_MODBUS)  # configs/quadtank-modbus.toml, packaged
_HERE = Path(__file__).resolve().parent
_LOOPS_PER_RESPONDER = 50
_SPEED = 10.0  # the tank file's 1 s period runs every 100 ms


@dataclass(frozen=True)
class GatewayRun:
    """Figures of one loop count (medians over the blocks; times in ms unless ``_us``)."""

    loops: int
    period_ms: float
    layout: str
    requests_per_cycle: float
    cpu_us_per_cycle: float
    floor_cpu_us_per_cycle: float
    ratio: float
    io_cpu_us_per_cycle: float
    io_ratio: float
    loops_per_core: float
    baseline_cpu_us_per_cycle: float | None
    missed_cycles: int
    latency_p50_ms: float
    latency_p99_ms: float
    jitter_p50_ms: float
    jitter_p99_ms: float
    cpu_share: float
    cycles: int
    blocks: int
    modes: dict[str, int]

    def as_json(self) -> dict[str, Any]:
        """The JSON object of this run."""
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pinned(cpu: int | None) -> Any:
    if cpu is None:
        return None
    return lambda: os.sched_setaffinity(0, {cpu})


def _cores() -> tuple[int | None, int | None]:
    """(gateway core, responder core), or (None, None) on a single core."""
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[0], cpus[1]) if len(cpus) >= 2 else (None, None)


def config_for(layout: str) -> Path:
    """The packaged loop file a layout runs (``"3req"``, ``"fc23"``: the tank file)."""
    if layout == "1req":
        return packaged_loop_file(QUADTANK_MODBUS_1REQ)
    return _CONFIG


def cycle_requests(layout: str) -> list[dict[str, Any]]:
    """The Modbus requests of one AUTO cycle of the tank file in ``layout``, in order.

    ``"3req"``: the file as shipped (read input block, read holding block, write);
    ``"fc23"``: ``write_read = "fc23"`` (read input block; write + read holding block);
    ``"1req"``: the one-request layout (measurements mirrored into holding registers).
    """
    from apc_gateway.app import build_adapter
    from apc_gateway.fieldbus.modbus import lib
    from apc_gateway.fieldbus.modbus.codec import encode_command
    from apc_gateway.fieldbus.modbus.plan import group_writes
    from apc_gateway.runtime.plan import HEARTBEAT

    cfg = load_loop_config(config_for(layout))
    if layout == "fc23":
        cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"write_read": "fc23"})})
    adapter: Any = build_adapter(cfg)
    wr = adapter.write_read_block
    out: list[dict[str, Any]] = []
    for b in adapter.read_plan:
        if wr is None or b != wr:
            out.append(
                {"fc": lib.READ_FC[b.table], "address": b.address, "count": b.count, "regs": []}
            )
    writes = {i.name: i.initial if i.initial is not None else i.safe for i in cfg.inputs}
    writes[HEARTBEAT] = 1.0
    points = adapter._writes  # the adapter's own write points (by signal name)
    encoded = [
        (points[n], encode_command(points[n], v, cfg.plant.word_order)) for n, v in writes.items()
    ]
    groups = group_writes(encoded, 123, 1968)
    carrier = max(groups, key=lambda g: len(g.payload)) if wr is not None else None
    for g in groups:
        if g is not carrier:
            out.append(
                {"fc": 16, "address": g.start, "count": len(g.payload), "regs": list(g.payload)}
            )
    if carrier is not None:
        out.append(
            {
                "fc": 23,
                "address": carrier.start,
                "read": wr.address,
                "count": wr.count,
                "regs": list(carrier.payload),
            }
        )
    return out


def _baseline_config(baseline: Path) -> Path:
    """The tank file of the baseline checkout (its own format), else the packaged one."""
    own = baseline / "apc_gateway" / "configs_data" / QUADTANK_MODBUS
    return own if own.is_file() else _CONFIG


def _child(
    argv: list[str], cpu: int | None, env: dict[str, str] | None = None, timeout: float = 300
) -> dict[str, Any]:
    proc = subprocess.run(
        argv,
        capture_output=True,
        text=True,
        timeout=timeout,
        preexec_fn=_pinned(cpu),
        env=env,
        check=False,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{argv[1]} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(lines[-1])


def _one_count(
    count: int,
    *,
    layout: str,
    duration_s: float,
    warmup_s: float,
    blocks: int,
    telemetry: bool,
    baseline: Path | None,
) -> GatewayRun:
    gw_cpu, rsp_cpu = _cores()
    responders: list[subprocess.Popen[str]] = []
    try:
        ports: list[int] = []
        for k in range(math.ceil(count / _LOOPS_PER_RESPONDER)):
            n = min(_LOOPS_PER_RESPONDER, count - k * _LOOPS_PER_RESPONDER)
            argv = [sys.executable, "-m", "apc_gateway.bench.responder", "--count", str(n)]
            argv += ["--speed", str(_SPEED)] + (["--mirror"] if layout == "1req" else [])
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
                preexec_fn=_pinned(rsp_cpu),
            )
            responders.append(proc)
            assert proc.stdout is not None
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError("a responder did not start")
            ports += json.loads(line)["ports"]
        base = load_loop_config(config_for(layout))
        period = base.period_s / _SPEED
        job = {
            "config": str(config_for(layout)),
            "ports": ports,
            "speed": _SPEED,
            "warmup": warmup_s,
            "duration": duration_s,
            "telemetry": telemetry,
            "write_read": "fc23" if layout in ("fc23", "1req") else "off",
        }
        floor_job = {
            "ports": ports,
            "requests": cycle_requests(layout),
            "period": period,
            "warmup": warmup_s,
            "duration": duration_s,
        }
        worker = str(_HERE / "worker.py")
        gw: list[dict[str, Any]] = []
        fl: list[dict[str, Any]] = []
        bl: list[dict[str, Any]] = []
        io: list[dict[str, Any]] = []
        for _ in range(blocks):
            gw.append(
                _child(
                    [sys.executable, worker, json.dumps(job | {"zenoh_port": _free_port()})], gw_cpu
                )
            )
            fl.append(
                _child(
                    [sys.executable, "-m", "apc_gateway.bench.floor", json.dumps(floor_job)], gw_cpu
                )
            )
            io.append(_child([sys.executable, worker, json.dumps(job | {"io_only": True})], gw_cpu))
            if baseline is not None:
                env = dict(os.environ, PYTHONPATH=str(baseline))
                old = job | {
                    "zenoh_port": _free_port(),
                    "write_read": "off",
                    "config": str(_baseline_config(baseline)),
                }
                bl.append(_child([sys.executable, worker, json.dumps(old)], gw_cpu, env))
    finally:
        for proc in responders:
            if proc.stdin is not None:
                proc.stdin.close()
        for proc in responders:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def per_cycle(rs: list[dict[str, Any]]) -> float:
        return float(np.median([1e6 * r["cpu_s"] / max(r["cycles"], 1) for r in rs]))

    cpu = per_cycle(gw)
    floor = per_cycle(fl)
    io_cpu = per_cycle(io)
    latency = np.concatenate([r["latency_ms"] for r in gw]) if gw else np.zeros(1)
    jitter = np.concatenate([r["jitter_ms"] for r in gw]) if gw else np.zeros(1)
    modes: dict[str, int] = {}
    for r in gw:
        for m, n in r["modes"].items():
            modes[m] = modes.get(m, 0) + n
    cycles = sum(r["cycles"] for r in gw)
    return GatewayRun(
        loops=count,
        period_ms=1e3 * period,
        layout=layout,
        requests_per_cycle=sum(r["requests"] for r in gw) / max(cycles, 1),
        cpu_us_per_cycle=cpu,
        floor_cpu_us_per_cycle=floor,
        ratio=cpu / floor,
        io_cpu_us_per_cycle=io_cpu,
        io_ratio=io_cpu / floor,
        loops_per_core=1e6 * period / cpu,
        baseline_cpu_us_per_cycle=per_cycle(bl) if bl else None,
        missed_cycles=sum(r["missed"] for r in gw),
        latency_p50_ms=float(np.percentile(latency, 50)),
        latency_p99_ms=float(np.percentile(latency, 99)),
        jitter_p50_ms=float(np.percentile(jitter, 50)),
        jitter_p99_ms=float(np.percentile(jitter, 99)),
        cpu_share=float(np.median([r["cpu_s"] / r["wall_s"] for r in gw])),
        cycles=cycles,
        blocks=blocks,
        modes=modes,
    )


def run_gateway_bench(
    counts: Sequence[int] = (1, 10, 100),
    duration_s: float = 10.0,
    telemetry: bool = True,
    *,
    layout: str = "3req",
    warmup_s: float = 8.0,
    blocks: int = 3,
    baseline: Path | None = None,
) -> list[GatewayRun]:
    """Run the benchmark for each loop count (fresh responders per count).

    Parameters
    ----------
    counts : sequence of int
        Loop counts.
    duration_s, warmup_s : float
        Measured and settling wall time of each block (s).
    telemetry : bool
        One Zenoh session for the gateway's loops (no subscriber).
    layout : {"3req", "fc23", "1req"}
        The register map and request mix (see :func:`cycle_requests`).
    blocks : int
        Interleaved gateway/floor(/baseline) blocks per count.
    baseline : Path, optional
        A checkout whose ``apc_gateway`` runs as the "before" gateway (3 requests).
    """
    if layout not in ("3req", "fc23", "1req"):
        raise ValueError(f"layout must be 3req, fc23 or 1req, got {layout!r}")
    return [
        _one_count(
            n,
            layout=layout,
            duration_s=duration_s,
            warmup_s=warmup_s,
            blocks=blocks,
            telemetry=telemetry,
            baseline=baseline,
        )
        for n in counts
    ]

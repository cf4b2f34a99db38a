"""The gateway under test in ``bench gateway``: N tank loops in one process, measured.

``python worker.py '<json>'`` runs N loops of the packaged tank file in AUTO against the
given Modbus ports (``run_service``, real adapters, one real Zenoh session when
telemetry is on), lets them settle, then measures for a fixed wall time and prints one
JSON line: CPU seconds of this process (every thread), cycles completed, missed slots,
requests sent, latencies and schedule jitter of every cycle.

It uses only the service's public composition (``apc_gateway.app.run_service``,
``load_loop_config``, ``LoopSpec``), so the same file also runs the gateway of another
checkout (``PYTHONPATH``): that is how the "before" figures of ``docs/performance.md``
were measured side by side with the "after" ones.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["main"]


async def _run(job: dict[str, Any]) -> dict[str, Any]:
    from apc_gateway.app import LoopSpec, run_service
    from apc_gateway.config import load_loop_config

    path = Path(job["config"])
    base = load_loop_config(path)
    speed = float(job["speed"])
    specs = []
    for k, port in enumerate(job["ports"]):
        plant: dict[str, Any] = {"port": port}
        if job.get("write_read", "off") != "off":
            plant["write_read"] = job["write_read"]
        telemetry: dict[str, Any] = {"enabled": bool(job["telemetry"])}
        if job["telemetry"]:
            telemetry.update(listen=[f"tcp/127.0.0.1:{job['zenoh_port']}"], queue_size=10000)
        cfg = base.model_copy(
            update={
                "name": f"tank{k:03d}",
                "plant": base.plant.model_copy(update=plant),
                "mode": base.mode.model_copy(update={"initial": "AUTO"}),
                "persistence": base.persistence.model_copy(update={"path": None}),
                "telemetry": base.telemetry.model_copy(update=telemetry),
            }
        )
        specs.append(LoopSpec(cfg, path))
    latency: list[float] = []
    jitter: list[float] = []
    modes: dict[str, int] = {}
    loops: list[Any] = []
    measuring = False

    def on_cycle(_: str, st: Any) -> None:
        if measuring:
            latency.append(st.latency_ms)
            jitter.append(st.jitter_ms)
            modes[st.mode.name] = modes.get(st.mode.name, 0) + 1

    stop = asyncio.Event()
    task = asyncio.ensure_future(
        run_service(
            specs,
            stop=stop,
            speed=speed,
            telemetry=bool(job["telemetry"]),
            on_cycle=on_cycle,
            loops_out=loops,
        )
    )
    # the settling time counts from the first cycle of every loop (start-up, imports and
    # connects take seconds on a loaded host and would eat into it)
    while len(loops) < len(specs) or any(lp.status.cycles == 0 for lp in loops):
        if task.done():
            break
        await asyncio.sleep(0.05)
    await asyncio.sleep(float(job["warmup"]))
    missed0 = sum(lp.status.missed for lp in loops)
    requests0 = sum(lp.adapter.stats.requests for lp in loops)
    measuring = True
    cpu0, wall0 = time.process_time(), time.perf_counter()
    await asyncio.sleep(float(job["duration"]))
    cpu1, wall1 = time.process_time(), time.perf_counter()
    measuring = False
    missed = sum(lp.status.missed for lp in loops) - missed0
    requests = sum(lp.adapter.stats.requests for lp in loops) - requests0
    stop.set()
    await task
    return {
        "cpu_s": cpu1 - cpu0,
        "wall_s": wall1 - wall0,
        "cycles": len(latency),
        "missed": int(missed),
        "requests": int(requests),
        "latency_ms": latency,
        "jitter_ms": jitter,
        "modes": modes,
    }


async def _run_io(job: dict[str, Any]) -> dict[str, Any]:
    """The gateway's fieldbus I/O alone: each loop's adapter reads and writes per period.

    The same adapters as a loop (``build_adapter`` of the loop file), the same requests
    (every read block, then the inputs and the heartbeat written), on the same staggered
    deadlines with a plain sleep; no validation, controller, telemetry or persistence.
    That is the Modbus I/O share of a cycle, to set beside the raw-client floor.
    """
    from apc_gateway.app import build_adapter
    from apc_gateway.config import load_loop_config
    from apc_gateway.runtime.plan import HEARTBEAT

    base = load_loop_config(Path(job["config"]))
    period = base.period_s / float(job["speed"])
    writes: dict[str, float] = {
        i.name: i.initial if i.initial is not None else i.safe for i in base.inputs
    }
    adapters = []
    for port in job["ports"]:
        plant: dict[str, Any] = {"port": port}
        if job.get("write_read", "off") != "off":
            plant["write_read"] = job["write_read"]
        cfg = base.model_copy(update={"plant": base.plant.model_copy(update=plant)})
        adapters.append(build_adapter(cfg))
    counts = [0, 0]  # cycles, failed cycles
    stop = asyncio.Event()

    async def one(adapter: Any, start: float) -> None:
        await adapter.connect()
        k = 0
        beat = dict(writes)
        while not stop.is_set():
            delay = start + k * period - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            try:
                await adapter.read()
                beat[HEARTBEAT] = float(k % 1000)
                await adapter.write(beat)
                counts[0] += 1
            except Exception:
                counts[1] += 1
            k += 1
            now = time.monotonic()
            if now > start + k * period:  # an overrun skips the missed slots
                k = int((now - start) / period) + 1

    t0 = time.monotonic() + 0.2
    n = len(adapters)
    tasks = [asyncio.ensure_future(one(a, t0 + period * k / n)) for k, a in enumerate(adapters)]
    await asyncio.sleep(float(job["warmup"]))
    c0, f0 = counts
    req0 = sum(a.stats.requests for a in adapters)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    await asyncio.sleep(float(job["duration"]))
    cpu1, wall1 = time.process_time(), time.perf_counter()
    c1, f1 = counts
    req1 = sum(a.stats.requests for a in adapters)
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    for a in adapters:
        await a.close()
    return {
        "cpu_s": cpu1 - cpu0,
        "wall_s": wall1 - wall0,
        "cycles": c1 - c0,
        "failed": f1 - f0,
        "requests": req1 - req0,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the job given as one JSON argument; print the result as one JSON line."""
    import logging

    logging.basicConfig(level=logging.ERROR)
    args = sys.argv[1:] if argv is None else argv
    job = json.loads(args[0])
    result = asyncio.run(_run_io(job) if job.get("io_only") else _run(job))
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

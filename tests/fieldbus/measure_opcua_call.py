"""Micro-measurement (not a test): CPU of one OPC UA cycle, the adapter against asyncua.

The emulator's OPC UA server (the quadruple tank) runs in a child process pinned to the
second core; this process, pinned to the first, runs cycles of one batched Read (8
values: the shipped loop file's reads) and one batched Write (v1, v2, heartbeat) in
interleaved blocks, three ways:

* ``adapter``: :class:`~apc_gateway.fieldbus.opcua.OpcUaAdapter` ``read()`` + ``write()``;
* ``asyncua``: the same two service calls straight on asyncua's ``UaClient`` with the
  same prebuilt parameters (what the library itself costs per cycle);
* the difference is the adapter's own share (timeouts, decoding, typed Variants).

Run::

    .venv/bin/python tests/fieldbus/measure_opcua_call.py [--cycles 400] [--blocks 5]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PERIOD = 0.02  # s between cycles: the server and the client sleep in between, as in service

_SERVER = """
import asyncio, sys
from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant
async def main():
    runner = PlantRunner(make_plant("quadtank"), speed=1.0, heartbeat_timeout=0.0)
    async with PlantEmulator(runner, opcua="opc.tcp://127.0.0.1:0/apc") as emu:
        print(emu.opcua_endpoint, flush=True)
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
asyncio.run(main())
"""


async def _measure(endpoint: str, cycles: int, blocks: int) -> dict[str, list[float]]:
    from apc_gateway.app import build_adapter
    from apc_gateway.config import load_loop_config
    from apc_gateway.fieldbus.opcua.lib import ua
    from apc_gateway.runtime.plan import HEARTBEAT

    cfg = load_loop_config(ROOT / "configs" / "quadtank-opcua.toml")
    plant = cfg.plant.model_copy(update={"endpoint": endpoint, "timeout_s": 2.0})
    cfg = cfg.model_copy(update={"plant": plant})
    adapter = build_adapter(cfg, ROOT / "configs")
    await adapter.connect()
    session = adapter._conn.session  # type: ignore[attr-defined]
    uaclient = session.client.uaclient
    names = list(session.write_nodes)
    commands = {n: 2.5 for n in names if n != HEARTBEAT} | {HEARTBEAT: 1.0}

    def write_params(k: int) -> ua.WriteParameters:
        items = []
        for n in names:
            v = float(k % 1000) if n == HEARTBEAT else commands[n]
            vtype = session.write_types[n]
            value = int(v) if vtype not in (ua.VariantType.Double, ua.VariantType.Float) else v
            items.append(
                ua.WriteValue(
                    NodeId=session.write_nodes[n],
                    AttributeId=ua.AttributeIds.Value,
                    Value=ua.DataValue(Value=ua.Variant(value, vtype), StatusCode=None),
                )
            )
        return ua.WriteParameters(NodesToWrite=items)

    async def adapter_cycle(k: int) -> None:
        await adapter.read()
        await adapter.write(commands | {HEARTBEAT: float(k % 1000)})

    async def raw_cycle(k: int) -> None:
        await uaclient.read(session.read_params)
        await uaclient.write(write_params(k))

    out: dict[str, list[float]] = {"adapter": [], "asyncua": []}
    try:
        for _ in range(blocks):
            for name, cycle in (("adapter", adapter_cycle), ("asyncua", raw_cycle)):
                for k in range(20):  # warm
                    await cycle(k)
                cpu0 = time.process_time()
                for k in range(cycles):
                    await cycle(k)
                    await asyncio.sleep(PERIOD)
                out[name].append(1e6 * (time.process_time() - cpu0) / cycles)
    finally:
        await adapter.close()
    return out


def main() -> None:
    """Print the medians (us CPU per cycle) as one JSON line."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--cycles", type=int, default=400)
    parser.add_argument("--blocks", type=int, default=5)
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    server = subprocess.Popen(
        [sys.executable, "-c", _SERVER],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=(lambda: os.sched_setaffinity(0, {cpus[-1]})) if len(cpus) > 1 else None,
    )
    try:
        assert server.stdout is not None
        endpoint = server.stdout.readline().strip()
        if len(cpus) > 1:
            os.sched_setaffinity(0, {cpus[0]})
        res = asyncio.run(_measure(endpoint, args.cycles, args.blocks))
    finally:
        assert server.stdin is not None
        server.stdin.close()
        server.wait(timeout=20)
    med = {k: statistics.median(v) for k, v in res.items()}
    med["adapter_share"] = med["adapter"] - med["asyncua"]
    print(json.dumps({"us_cpu_per_cycle_median": med, "blocks": res}))


if __name__ == "__main__":
    main()

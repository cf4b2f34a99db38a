"""Micro-measurement (not a test): latency of ``ModbusAdapter.read()`` on loopback.

Three read blocks per cycle, as a small loop has them: 2 float32 holding registers,
2 float32 input registers and 2 uint16 holding registers further up. The server is
pymodbus' own ``ModbusTcpServer`` in a child process (so server work does not share the
client's event loop). For comparison the same three requests are also timed with a bare
``AsyncModbusTcpClient``, which shows the adapter's own overhead.

Run::

    .venv/bin/python tests/fieldbus/measure_read_latency.py [--cycles 2000]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import statistics
import time

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from apc_gateway.config.models import Register
from apc_gateway.fieldbus.modbus import ModbusAdapter, ModbusPoint, ModbusSettings


def _serve(port_queue: mp.Queue, stop: mp.Event) -> None:  # type: ignore[type-arg]
    async def main() -> None:
        regs = [SimData(0, count=64, values=0, datatype=DataType.REGISTERS)]
        bits = [SimData(0, count=16, values=False, datatype=DataType.BITS)]
        device = SimDevice(1, simdata=(bits, bits, regs, regs))
        server = ModbusTcpServer([device], address=("127.0.0.1", 0))
        await server.serve_forever(background=True)
        port_queue.put(server.transport.sockets[0].getsockname()[1])  # type: ignore[attr-defined]
        while not stop.is_set():
            await asyncio.sleep(0.05)
        await server.shutdown()

    asyncio.run(main())


def _percentiles(samples: list[float]) -> str:
    q = statistics.quantiles(samples, n=100)
    return (
        f"median {statistics.median(samples) * 1e3:.3f} ms, p90 {q[89] * 1e3:.3f} ms, "
        f"p99 {q[98] * 1e3:.3f} ms, max {max(samples) * 1e3:.3f} ms"
    )


async def _measure(port: int, cycles: int) -> None:
    reads = [
        ModbusPoint("y1", Register(table="holding", address=0, type="float32")),
        ModbusPoint("y2", Register(table="holding", address=2, type="float32")),
        ModbusPoint("u1", Register(table="input", address=0, type="float32")),
        ModbusPoint("u2", Register(table="input", address=2, type="float32")),
        ModbusPoint("mode", Register(table="holding", address=20, type="uint16")),
        ModbusPoint("status", Register(table="holding", address=21, type="uint16")),
    ]
    adapter = ModbusAdapter(ModbusSettings(host="127.0.0.1", port=port), reads, [])
    await adapter.connect()
    print("read plan:", [(b.table, b.address, b.count) for b in adapter.read_plan])
    client = AsyncModbusTcpClient("127.0.0.1", port=port, retries=0, reconnect_delay=0)
    await client.connect()

    async def bare_cycle() -> None:
        await client.read_holding_registers(0, count=4, device_id=1)
        await client.read_holding_registers(20, count=2, device_id=1)
        await client.read_input_registers(0, count=4, device_id=1)

    samples: list[float] = []
    bare: list[float] = []
    for i in range(cycles + 200):  # interleaved, so that drift of the machine hits both
        t0 = time.perf_counter()
        await adapter.read()
        t1 = time.perf_counter()
        await bare_cycle()
        t2 = time.perf_counter()
        if i >= 200:  # warm-up
            samples.append(t1 - t0)
            bare.append(t2 - t1)
    await adapter.close()
    client.close()
    print(f"ModbusAdapter.read() x{cycles}: {_percentiles(samples)}")
    print(f"bare pymodbus, same 3 requests x{cycles}: {_percentiles(bare)}")
    diff = [a - b for a, b in zip(samples, bare, strict=True)]
    print(f"adapter overhead per read (paired): median {statistics.median(diff) * 1e3:.3f} ms")


def main() -> None:
    """Start the server process, measure, stop it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=2000)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    port_queue: mp.Queue = ctx.Queue()  # type: ignore[type-arg]
    stop = ctx.Event()
    proc = ctx.Process(target=_serve, args=(port_queue, stop), daemon=True)
    proc.start()
    try:
        port = port_queue.get(timeout=20)
        asyncio.run(_measure(port, args.cycles))
    finally:
        stop.set()
        proc.join(timeout=5)
        if proc.is_alive():
            proc.terminate()


if __name__ == "__main__":
    main()

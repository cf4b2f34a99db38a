"""Host N quadruple-tank emulators (Modbus TCP, loopback) in one process for the benchmark.

``python -m apc_gateway.bench.emulator_host --count N --speed X`` prints one JSON line
``{"ports": [...]}`` when every server listens, then runs until SIGTERM/SIGINT or stdin
closes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys

from plant_emulators.servers.emulator import PlantEmulator
from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant

__all__ = ["main"]


async def _serve(count: int, speed: float) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    async with contextlib.AsyncExitStack() as stack:
        ports = []
        for k in range(count):
            runner = PlantRunner(
                make_plant("quadtank"), speed=speed, noise_std=0.002, seed=k, heartbeat_timeout=0
            )
            emu = await stack.enter_async_context(PlantEmulator(runner, modbus=("127.0.0.1", 0)))
            assert emu.modbus_address is not None
            ports.append(emu.modbus_address[1])
        print(json.dumps({"ports": ports}), flush=True)
        reader = asyncio.StreamReader()
        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
        eof = asyncio.create_task(reader.read())
        done = asyncio.create_task(stop.wait())
        await asyncio.wait({eof, done}, return_when=asyncio.FIRST_COMPLETED)
        eof.cancel()
        done.cancel()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the emulator host."""
    parser = argparse.ArgumentParser(prog="apc-gateway-bench-emulators")
    parser.add_argument("--count", type=int, required=True)
    parser.add_argument("--speed", type=float, default=10.0)
    args = parser.parse_args(argv)
    asyncio.run(_serve(args.count, args.speed))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The raw-client floor of ``bench gateway``: the gateway's requests, nothing else.

``python -m apc_gateway.bench.floor '<json>'`` runs, for each port, a loop that sends the
same Modbus requests a gateway cycle sends (one after the other, each waiting for its
reply) on the same absolute deadlines (``next += period``, staggered phases, a plain
sleep), with a bare asyncio protocol and ``struct``: frames built by hand, the reply's
transaction id and length checked, the registers unpacked. No validation, no controller,
no telemetry. It prints the CPU seconds it used over the measured window and the cycles
it completed: the least a Python asyncio client can spend on these requests.
"""

from __future__ import annotations

import asyncio
import json
import struct
import sys
import time
from typing import Any

__all__ = ["Request", "main"]

Request = tuple[int, int, int, list[int]]
"""``(function, address, count, registers written)``: one request of a cycle."""


class _Client(asyncio.BufferedProtocol):
    def __init__(self) -> None:
        self.buf = bytearray(512)
        self.view = memoryview(self.buf)
        self.n = 0
        self.want = 0
        self.fut: asyncio.Future[bytes] | None = None
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def get_buffer(self, sizehint: int) -> memoryview:
        return self.view[self.n :]

    def buffer_updated(self, nbytes: int) -> None:
        self.n += nbytes
        if self.n >= 6 and self.n >= 6 + ((self.buf[4] << 8) | self.buf[5]):
            data = bytes(self.buf[: self.n])
            self.n = 0
            fut, self.fut = self.fut, None
            if fut is not None and not fut.done():
                fut.set_result(data)

    def connection_lost(self, exc: Exception | None) -> None:
        fut, self.fut = self.fut, None
        if fut is not None and not fut.done():
            fut.set_exception(ConnectionError("closed"))


def _frame(tid: int, unit: int, req: Request) -> bytes:
    fc, address, count, regs = req
    if fc in (3, 4):
        pdu = struct.pack(">BHH", fc, address, count)
    elif fc == 16:
        pdu = struct.pack(f">BHHB{len(regs)}H", fc, address, len(regs), 2 * len(regs), *regs)
    else:  # 23: read address/count, then write address (in `count`'s place: see below)
        raise ValueError("use _frame23")
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


def _frame23(tid: int, unit: int, read: tuple[int, int], write_at: int, regs: list[int]) -> bytes:
    pdu = struct.pack(
        f">BHHHHB{len(regs)}H", 23, read[0], read[1], write_at, len(regs), 2 * len(regs), *regs
    )
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


async def _loop(
    port: int,
    requests: list[dict[str, Any]],
    period: float,
    start: float,
    stop: asyncio.Event,
    counts: list[int],
) -> None:
    loop = asyncio.get_running_loop()
    transport, client = await loop.create_connection(_Client, "127.0.0.1", port)
    tid = 0
    k = 0
    try:
        while not stop.is_set():
            deadline = start + k * period
            delay = deadline - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            for req in requests:
                tid = tid % 0xFFFF + 1
                if req["fc"] == 23:
                    frame = _frame23(
                        tid, 1, (req["read"], req["count"]), req["address"], req["regs"]
                    )
                else:
                    frame = _frame(tid, 1, (req["fc"], req["address"], req["count"], req["regs"]))
                fut: asyncio.Future[bytes] = loop.create_future()
                client.fut = fut
                transport.write(frame)
                reply = await fut
                if struct.unpack_from(">H", reply)[0] != tid:
                    raise ConnectionError("transaction id mismatch")
                if reply[7] in (3, 4, 23):
                    struct.unpack_from(f">{reply[8] // 2}H", reply, 9)
            counts[0] += 1
            k += 1
            now = time.monotonic()
            if now > start + k * period:  # an overrun skips the missed slots
                k = int((now - start) / period) + 1
    finally:
        transport.close()


async def _run(job: dict[str, Any]) -> dict[str, Any]:
    stop = asyncio.Event()
    counts = [0]
    period = float(job["period"])
    t0 = time.monotonic() + 0.2
    n = len(job["ports"])
    tasks = [
        asyncio.ensure_future(
            _loop(port, job["requests"], period, t0 + period * k / n, stop, counts)
        )
        for k, port in enumerate(job["ports"])
    ]
    await asyncio.sleep(float(job["warmup"]))
    c0, cpu0, wall0 = counts[0], time.process_time(), time.perf_counter()
    await asyncio.sleep(float(job["duration"]))
    c1, cpu1, wall1 = counts[0], time.process_time(), time.perf_counter()
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    return {"cpu_s": cpu1 - cpu0, "wall_s": wall1 - wall0, "cycles": c1 - c0}


def main(argv: list[str] | None = None) -> int:
    """Run the job given as one JSON argument; print the result as one JSON line."""
    args = sys.argv[1:] if argv is None else argv
    print(json.dumps(asyncio.run(_run(json.loads(args[0])))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

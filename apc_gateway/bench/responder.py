"""A cheap Modbus TCP responder for the benchmarks: the quadtank map, no pymodbus.

``python -m apc_gateway.bench.responder --count N [--speed X] [--mirror] [--host H]``
listens on N free ports (of 127.0.0.1 unless ``--host``), one plant each, prints one JSON
line ``{"ports": [...]}`` when they all listen, and runs until SIGTERM/SIGINT or stdin
closes.

It answers the register map of the quadruple-tank emulator (``plant-emulator quadtank
--print-map``: input registers 0-19, holding registers 100-110; with ``--mirror`` the
measurements and applied commands also in holding registers 112-119, the layout of
``plant-emulator --holding-mirror``) with functions 3, 4, 6, 16 and 23, from a plain
register array per plant: the nonlinear plant model
(:class:`plant_emulators.models.QuadTankModel`, the paper's parameters) is stepped to the
plant time of each measurement read, from the pump voltages last written. Nothing else of
the emulator runs (no heartbeat watchdog, no faults, no OPC UA), so a whole core of these
serves hundreds of loops and the gateway benchmark measures the gateway, not its PLCs.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import struct
import sys
import time

import numpy as np

from plant_emulators.models import QUADTANK_PARAMETER_SETS, QuadTankModel

__all__ = ["MIRROR_BASE", "Plant", "main"]

MIRROR_BASE = 112
"""First holding register of the mirrored measurements (y1, y2, v1_applied, v2_applied)."""

_HOLDING = 100  # first holding register of the map
_N_HOLDING = 20  # 100-119
_N_INPUT = 20
_F32 = struct.Struct(">f")


def _words(x: float) -> tuple[int, int]:
    b = _F32.pack(x)
    return (b[0] << 8) | b[1], (b[2] << 8) | b[3]


def _float(hi: int, lo: int) -> float:
    return float(_F32.unpack(bytes((hi >> 8, hi & 255, lo >> 8, lo & 255)))[0])


class Plant:
    """One quadruple tank and its registers.

    Parameters
    ----------
    speed : float
        Plant seconds per wall second.
    mirror : bool
        Also serve the measurements in holding registers 112-119.
    request_auto : float, optional
        Seconds after the gateway's first write at which the "HMI" writes AUTO (2) into
        the mode register 100, once.
    """

    def __init__(self, speed: float, mirror: bool, request_auto: float | None = None) -> None:
        params = QUADTANK_PARAMETER_SETS["paper"]
        self.request_auto = request_auto
        self._written = False
        self.model = QuadTankModel(params)
        self.speed = speed
        self.mirror = mirror
        self.input = [0] * _N_INPUT
        self.holding = [0] * _N_HOLDING
        v0 = params.v_nominal
        self.holding[2:4] = _words(v0[0])
        self.holding[4:6] = _words(v0[1])
        y_sp = self.model.outputs()
        self.holding[6:8] = _words(float(y_sp[0]))
        self.holding[8:10] = _words(float(y_sp[1]))
        self._t = time.monotonic()
        self._refresh()

    def step(self) -> None:
        """Advance the model to now with the pump voltages in registers 102-105."""
        now = time.monotonic()
        dt = (now - self._t) * self.speed
        self._t = now
        if dt > 0:
            h = self.holding
            u = np.clip([_float(h[2], h[3]), _float(h[4], h[5])], 0.0, 10.0)
            self.model.step(u, dt)
            self._refresh(u)

    def _refresh(self, u: np.ndarray | None = None) -> None:
        y = self.model.outputs()
        values = [float(y[0]), float(y[1])]
        if u is not None:
            values += [float(u[0]), float(u[1])]
        else:
            h = self.holding
            values += [_float(h[2], h[3]), _float(h[4], h[5])]
        for k, v in enumerate(values):
            self.input[4 + 2 * k : 6 + 2 * k] = _words(v)
            if self.mirror:
                a = MIRROR_BASE - _HOLDING + 2 * k
                self.holding[a : a + 2] = _words(v)

    def read(self, table: list[int], base: int, address: int, count: int) -> list[int] | None:
        """Registers ``address .. address + count - 1`` of a table, or None (exception 2)."""
        i = address - base
        if i < 0 or count < 1 or i + count > len(table) or count > 125:
            return None
        return table[i : i + count]

    def write(self, address: int, regs: list[int]) -> bool:
        """Write holding registers (not the mirror); False: exception 2."""
        i = address - _HOLDING
        top = (MIRROR_BASE - _HOLDING) if self.mirror else 11
        if i < 0 or i + len(regs) > top:
            return False
        self.holding[i : i + len(regs)] = regs
        if not self._written and self.request_auto is not None:
            asyncio.get_running_loop().call_later(self.request_auto, self._auto)
        self._written = True
        return True

    def _auto(self) -> None:
        self.holding[0] = 2  # what an operator does on the HMI: request AUTO


class _Server(asyncio.Protocol):
    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.buf = b""
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:
        buf = self.buf + data
        while len(buf) >= 8:
            length = (buf[4] << 8) | buf[5]
            end = 6 + length
            if len(buf) < end:
                break
            reply = self._answer(buf[7:end])
            assert self.transport is not None
            self.transport.write(
                struct.pack(">HHHB", *struct.unpack_from(">HH", buf), len(reply) + 1, buf[6])
                + reply
            )
            buf = buf[end:]
        self.buf = buf

    def _answer(self, pdu: bytes) -> bytes:
        p = self.plant
        fc = pdu[0]
        try:
            if fc in (3, 4):
                address, count = struct.unpack_from(">HH", pdu, 1)
                if fc == 4:
                    p.step()
                    regs = p.read(p.input, 0, address, count)
                else:
                    regs = p.read(p.holding, _HOLDING, address, count)
                if regs is None:
                    return bytes((fc | 0x80, 2))
                return bytes((fc, 2 * count)) + struct.pack(f">{count}H", *regs)
            if fc == 6:
                address, value = struct.unpack_from(">HH", pdu, 1)
                return pdu[:5] if p.write(address, [value]) else bytes((fc | 0x80, 2))
            if fc == 16:
                address, count, _ = struct.unpack_from(">HHB", pdu, 1)
                regs = list(struct.unpack_from(f">{count}H", pdu, 6))
                return pdu[:5] if p.write(address, regs) else bytes((fc | 0x80, 2))
            if fc == 23:
                r_addr, r_count, w_addr, w_count, _ = struct.unpack_from(">HHHHB", pdu, 1)
                regs = list(struct.unpack_from(f">{w_count}H", pdu, 10))
                if not p.write(w_addr, regs):
                    return bytes((fc | 0x80, 2))
                if p.mirror and r_addr <= MIRROR_BASE < r_addr + r_count:
                    p.step()
                out = p.read(p.holding, _HOLDING, r_addr, r_count)
                if out is None:
                    return bytes((fc | 0x80, 2))
                return bytes((fc, 2 * r_count)) + struct.pack(f">{r_count}H", *out)
        except (struct.error, IndexError):
            return bytes((fc | 0x80, 3))
        return bytes((fc | 0x80, 1))


async def _serve(
    count: int, speed: float, mirror: bool, host: str = "127.0.0.1", auto: float | None = None
) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    servers = []
    ports = []
    for _ in range(count):
        plant = Plant(speed, mirror, auto)
        server = await loop.create_server(lambda plant=plant: _Server(plant), host, 0)
        servers.append(server)
        ports.append(server.sockets[0].getsockname()[1])
    print(json.dumps({"ports": ports}), flush=True)
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    eof = asyncio.ensure_future(reader.read())
    done = asyncio.ensure_future(stop.wait())
    await asyncio.wait({eof, done}, return_when=asyncio.FIRST_COMPLETED)
    eof.cancel()
    done.cancel()
    for server in servers:
        server.close()
    with contextlib.suppress(Exception):
        await asyncio.wait_for(asyncio.gather(*(s.wait_closed() for s in servers)), 2.0)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the responder."""
    parser = argparse.ArgumentParser(prog="apc-gateway-bench-responder")
    parser.add_argument("--count", type=int, required=True)
    parser.add_argument("--speed", type=float, default=10.0)
    parser.add_argument("--mirror", action="store_true", help="measurements in holding 112-119")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on")
    parser.add_argument(
        "--request-auto",
        type=float,
        metavar="S",
        help="write AUTO into the mode register S seconds after the gateway's first write",
    )
    args = parser.parse_args(argv)
    asyncio.run(_serve(args.count, args.speed, args.mirror, args.host, args.request_auto))
    return 0


if __name__ == "__main__":
    sys.exit(main())

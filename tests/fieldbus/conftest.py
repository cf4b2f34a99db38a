"""Fixtures of the fieldbus adapter tests: a real pymodbus 3.16 TCP server with fault hooks.

Helpers are fixtures (no conftest imports). The server is pymodbus' own
``ModbusTcpServer`` with one ``SimDevice`` holding the four tables separately; its async
``action`` hook (run for every request after pymodbus' address checks) refreshes the
addressed table from plain Python lists owned by the test, records writes, and injects
exception responses, holes in the address map and delayed replies. ``trace_pdu`` counts
every request as received and can replace a reply.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from collections import deque
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from pymodbus.constants import ExcCodes
from pymodbus.pdu import ModbusPDU
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

SIZE = 64  # registers / bits per table
_TABLE_OF_FC = {1: "coil", 5: "coil", 15: "coil", 2: "discrete", 4: "input"}
_TABLE_OF_FC.update(dict.fromkeys((3, 6, 16, 22, 23), "holding"))


class FakeClock:
    """A settable monotonic clock (s) for ``ModbusAdapter(clock=...)``."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (right now)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakePLC:
    """A pymodbus TCP server on 127.0.0.1 whose memory and faults the test controls.

    Attributes
    ----------
    regs : dict[str, list[int]]
        ``"holding"`` and ``"input"`` registers (read on every request).
    bits : dict[str, list[bool]]
        ``"coil"`` and ``"discrete"`` bits.
    requests : list[tuple[int, int, int]]
        ``(function code, address, count)`` of every request received.
    writes : list[tuple[int, int, list]]
        ``(function code, address, values)`` of every write that reached the datastore.
    connections : int
        TCP connections accepted so far.
    fail : dict[tuple[int, int], int]
        ``(function code, address) -> exception code`` to answer with.
    holes : set[tuple[str, int]]
        ``(table, address)`` refused with ILLEGAL_DATA_ADDRESS when a request covers it.
    delays : deque[float]
        Reply delays (s), one consumed per request (the reply is built after the delay).
    delay_all : float
        Delay (s) of every request once ``delays`` is empty.
    counter : int | None
        Holding register set to the request sequence number when a read is answered.
    """

    def __init__(self, device_id: int = 1) -> None:
        self.device_id = device_id
        self.regs: dict[str, list[int]] = {"holding": [0] * SIZE, "input": [0] * SIZE}
        self.bits: dict[str, list[bool]] = {"coil": [False] * SIZE, "discrete": [False] * SIZE}
        self.requests: list[tuple[int, int, int]] = []
        self.writes: list[tuple[int, int, list[Any]]] = []
        self.connections = 0
        self.fail: dict[tuple[int, int], int] = {}
        self.holes: set[tuple[str, int]] = set()
        self.delays: deque[float] = deque()
        self.delay_all = 0.0
        self.counter: int | None = None
        self.mangle_reply: Callable[[ModbusPDU], ModbusPDU] | None = None
        self.inflight = 0
        self.max_inflight = 0
        self.port = 0
        self._seq = 0
        self._server: ModbusTcpServer | None = None
        self._release = asyncio.Event()

    # ------------------------------------------------------------------ memory
    # Independent codecs (struct, not pymodbus) to check the adapter's own.
    @staticmethod
    def encode(fmt: str, value: float, word_order: str = "big") -> list[int]:
        """Registers of ``value`` packed with struct format ``fmt`` ("f", "h", "I", ...)."""
        data = struct.pack(">" + fmt, value)
        regs = [int.from_bytes(data[i : i + 2], "big") for i in range(0, len(data), 2)]
        return regs[::-1] if word_order == "little" else regs

    @staticmethod
    def decode(fmt: str, regs: list[int], word_order: str = "big") -> float:
        """Inverse of `encode`."""
        regs = regs[::-1] if word_order == "little" else regs
        return struct.unpack(">" + fmt, b"".join(r.to_bytes(2, "big") for r in regs))[0]

    def put(self, table: str, address: int, fmt: str, value: float, word_order: str = "big"):
        """Store ``value`` in registers ``table`` from ``address`` on."""
        regs = self.encode(fmt, value, word_order)
        self.regs[table][address : address + len(regs)] = regs

    # ------------------------------------------------------------------ server
    async def start(self, port: int | None = None) -> int:
        """Listen on 127.0.0.1 (``port`` or the previous one, or a free one)."""
        self._release = asyncio.Event()
        device = SimDevice(
            self.device_id,
            simdata=(
                [SimData(0, count=SIZE, values=False, datatype=DataType.BITS)],
                [SimData(0, count=SIZE, values=False, datatype=DataType.BITS)],
                [SimData(0, count=SIZE, values=0, datatype=DataType.REGISTERS)],
                [SimData(0, count=SIZE, values=0, datatype=DataType.REGISTERS)],
            ),
            action=self._action,
        )
        self._server = ModbusTcpServer(
            [device],
            address=("127.0.0.1", port if port is not None else self.port),
            trace_pdu=self._trace_pdu,
            trace_connect=self._trace_connect,
        )
        await self._server.serve_forever(background=True)
        self.port = self._server.transport.sockets[0].getsockname()[1]  # type: ignore[attr-defined]
        return self.port

    async def stop(self) -> None:
        """Stop listening, close every connection, let delayed handlers finish."""
        self._release.set()
        if self._server is not None:
            server, self._server = self._server, None
            await server.shutdown()
        for _ in range(5):  # let handlers woken by the release run to their end
            await asyncio.sleep(0)

    def _trace_connect(self, up: bool) -> None:
        if up:
            self.connections += 1

    def _trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        if not sending:
            count = getattr(pdu, "count", 0) or len(getattr(pdu, "registers", []) or [])
            self.requests.append((pdu.function_code, pdu.address, count))
            return pdu
        if self.mangle_reply is not None:
            mangle, self.mangle_reply = self.mangle_reply, None
            return mangle(pdu)
        return pdu

    async def _action(
        self,
        fc: int,
        start: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        self._seq += 1
        seq = self._seq
        self.inflight += 1
        self.max_inflight = max(self.max_inflight, self.inflight)
        try:
            delay = self.delays.popleft() if self.delays else self.delay_all
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._release.wait(), delay)
            table = _TABLE_OF_FC[fc]
            n = len(set_values) if set_values is not None else count
            if set_values is None and table in ("coil", "discrete"):
                n = count * 16  # the hook gets the count of 16-bit words for bit tables
            if (fc, address) in self.fail:
                return ExcCodes(self.fail[(fc, address)])
            if any((table, a) in self.holes for a in range(address, address + n)):
                return ExcCodes.ILLEGAL_ADDRESS
            if set_values is not None:
                self.writes.append((fc, address, list(set_values)))
                if table == "coil":
                    for i, b in enumerate(set_values):
                        self.bits[table][address + i] = bool(b)
                else:
                    self.regs[table][address : address + len(set_values)] = list(set_values)
                return None
            if self.counter is not None and table == "holding":
                self.regs["holding"][self.counter] = seq
            if table in ("coil", "discrete"):  # 16 bits per word, bit 0 = lowest address
                mem = self.bits[table]
                for w in range(SIZE // 16):
                    registers[w - start] = sum(1 << k for k in range(16) if mem[16 * w + k])
            else:
                registers[0:SIZE] = self.regs[table]
            return None
        finally:
            self.inflight -= 1


@pytest.fixture
async def plc() -> AsyncIterator[FakePLC]:
    """A started :class:`FakePLC`; stopped at teardown."""
    p = FakePLC()
    await p.start(0)
    yield p
    await p.stop()


@pytest.fixture
async def stopped_plc() -> AsyncIterator[FakePLC]:
    """A :class:`FakePLC` not started yet, with a free port reserved in ``port``."""
    p = FakePLC()
    p.port = free_port()
    yield p
    await p.stop()


@pytest.fixture
def fake_clock() -> FakeClock:
    return FakeClock()

"""A hostile Modbus TCP PLC written without pymodbus (asyncio streams and struct).

It serves the quadruple-tank register map of the emulator (``plant-emulator quadtank
--print-map``: input registers 0-19, holding registers 100 and up, coil 0) with the real
plant behind it (:class:`plant_emulators.servers.plant_runner.PlantRunner` around
:class:`plant_emulators.servers.plants.QuadTankPlant`), stepped by an injected clock, and
injects one :class:`Fault` per request on the requests it targets:

==================  ===================================================================
protocol            wrong transaction id, wrong unit id, wrong function code, a byte
                    count that disagrees with the data, a reply with fewer registers
                    than asked, a truncated frame, an oversize MBAP length, a stale
                    (earlier) reply before the real one, each exception code
timing              the reply held for a time (just before / at / after the timeout)
data                NaN, +inf, -inf, a denormal, a sensor stuck at its value, a sensor
                    that fails to a plausible value (broken wire)
connection          reset in the middle of a frame, accept and never answer, close
                    right after accept
==================  ===================================================================

Faults target the reads of the measurement block (function 4 covering ``y1``) unless
``Fault.target`` says ``"write"`` (functions 5, 6, 15, 16 and 23, Read/Write Multiple
Registers: its write first, then its read, as the standard orders) or ``"all"``. Every
write is recorded with the plant time and whether the measurement the gateway received
last was faulted.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import math
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

from plant_emulators.servers.plant_runner import PlantRunner
from plant_emulators.servers.plants import make_plant
from plant_emulators.servers.signal_map import DataType, Signal, SignalError, StatusBit, Table

__all__ = ["DATA_KINDS", "Fault", "HostilePLC", "Kind", "WriteRecord"]

_FC_TABLE = {1: Table.COIL, 2: Table.DISCRETE_INPUT, 3: Table.HOLDING_REGISTER}
_FC_TABLE[4] = Table.INPUT_REGISTER
DENORMAL = 1.0e-40  # a float32 subnormal (the smallest normal is 1.18e-38)


class Kind(enum.StrEnum):
    """What the PLC does wrong."""

    WRONG_TID = "wrong_tid"
    WRONG_UNIT = "wrong_unit"
    WRONG_FC = "wrong_fc"
    WRONG_BYTE_COUNT = "wrong_byte_count"
    SHORT_REPLY = "short_reply"
    TRUNCATED = "truncated"
    OVERSIZE_LENGTH = "oversize_length"
    STALE = "stale"
    EXCEPTION = "exception"
    DELAY = "delay"
    NAN = "nan"
    POS_INF = "+inf"
    NEG_INF = "-inf"
    DENORMAL = "denormal"
    STUCK = "stuck"
    BROKEN_WIRE = "broken_wire"
    RESET_MID_FRAME = "reset_mid_frame"
    NEVER_ANSWER = "never_answer"
    CLOSE_AFTER_ACCEPT = "close_after_accept"


DATA_KINDS = frozenset(
    {Kind.NAN, Kind.POS_INF, Kind.NEG_INF, Kind.DENORMAL, Kind.STUCK, Kind.BROKEN_WIRE}
)
"""Faults that answer correctly framed replies carrying a false measurement."""


@dataclass(frozen=True)
class Fault:
    """One fault, applied to every targeted request while it is set.

    Attributes
    ----------
    kind : Kind
    arg : float
        Exception code (EXCEPTION), seconds (DELAY), the value a broken wire reads
        (BROKEN_WIRE).
    signal : str
        Measurement a data fault acts on.
    target : {"measurement", "write", "all"}
        The requests faulted: reads of the measurement block, writes, or every request.
    """

    kind: Kind
    arg: float = 0.0
    signal: str = "y1"
    target: str = "measurement"

    def __str__(self) -> str:
        text = self.kind.value
        if self.kind in (Kind.EXCEPTION, Kind.DELAY, Kind.BROKEN_WIRE):
            text += f":{self.arg:g}"
        if self.kind in DATA_KINDS:
            text += f"@{self.signal}"
        if self.target != "measurement":
            text += f" ({self.target})"
        return text


@dataclass(frozen=True)
class WriteRecord:
    """One write request as the PLC received it.

    Attributes
    ----------
    plant_time : float
        Plant time (s) when it arrived.
    values : dict[str, float]
        Decoded signals of the request (refused ones included).
    measurement_faulted : bool
        The latest measurement request was served under a fault (a false value, a
        mangled reply or none), i.e. the gateway had no true reading for this cycle.
    refused : bool
        The PLC answered the write with an exception (range, NaN, fault).
    after_stop : bool
        Written after the test asked the gateway to stop (shutdown writes).
    """

    plant_time: float
    values: dict[str, float]
    measurement_faulted: bool
    refused: bool
    after_stop: bool


@dataclass(eq=False)
class _Conn:
    writer: asyncio.StreamWriter
    task: asyncio.Task[None] | None = None


@dataclass
class HostilePLC:
    """The hostile PLC; ``await start()``, then set :attr:`fault` between requests.

    Parameters
    ----------
    clock : Callable[[], float]
        Monotonic clock (s) the plant is stepped by (speed 1: plant time = clock time
        since start).
    device_id : int
        Unit id the PLC answers to.
    """

    clock: Callable[[], float]
    device_id: int = 1
    runner: PlantRunner = field(init=False)
    fault: Fault | None = None
    writes: list[WriteRecord] = field(default_factory=list)
    requests: int = 0
    measurement_requests: int = 0
    faulted_requests: int = 0
    connections: int = 0
    stopping: bool = False
    measurement_faulted: bool = False
    overflowed: bool = False
    port: int = 0

    def __post_init__(self) -> None:
        self.runner = PlantRunner(
            make_plant("quadtank"), speed=1.0, heartbeat_timeout=0.0, clock=self.clock
        )
        sm = self.runner.signal_map
        self._tables = {t: sm.by_table(t) for t in Table}
        self._y = sm[self.measured_signal()].address
        self._stuck: dict[str, float] = {}
        self._last_reply: bytes | None = None
        self._conns: set[_Conn] = set()
        self._server: asyncio.Server | None = None

    @staticmethod
    def measured_signal() -> str:
        """The signal whose block is the measurement read (the target of read faults)."""
        return "y1"

    # ------------------------------------------------------------------ control
    def set_fault(self, fault: Fault | None) -> None:
        """Set (or clear, with None) the fault of the next requests."""
        self.fault = fault
        self._stuck.clear()
        if fault is not None and fault.kind is Kind.STUCK:
            self.runner.tick()
            self._stuck[fault.signal] = float(self.runner.read(fault.signal))
        if fault is not None and fault.kind is Kind.CLOSE_AFTER_ACCEPT:
            self.drop_connections()

    def write_register(self, name: str, value: float) -> None:
        """What an HMI does: write a holding register signal (mode request, setpoint)."""
        self.runner.write(name, value)

    def drop_connections(self) -> None:
        """Close every client connection now."""
        for conn in list(self._conns):
            conn.writer.close()

    @property
    def plant_time(self) -> float:
        """Plant time (s)."""
        return float(self.runner.plant_time)

    # --------------------------------------------------------------- lifecycle
    async def start(self) -> int:
        """Listen on 127.0.0.1, a free port; return it."""
        self.runner.start()
        self._server = await asyncio.start_server(self._accept, "127.0.0.1", 0)
        self.port = int(self._server.sockets[0].getsockname()[1])
        return self.port

    async def stop(self) -> None:
        """Close the listener and every connection; wait for the handlers to end."""
        if self._server is not None:
            self._server.close()
        for conn in list(self._conns):
            conn.writer.close()
            if conn.task is not None:
                conn.task.cancel()
        tasks = [c.task for c in self._conns if c.task is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=5)
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 5)
            self._server = None

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        conn = _Conn(writer, asyncio.current_task())  # type: ignore[arg-type]
        self._conns.add(conn)
        try:
            if self.fault is not None and self.fault.kind is Kind.CLOSE_AFTER_ACCEPT:
                self.measurement_faulted = True
                return
            while True:
                header = await reader.readexactly(7)
                tid, pid, length, unit = struct.unpack(">HHHB", header)
                if pid != 0 or not 2 <= length <= 254:
                    return  # not Modbus: hang up, as a PLC would
                pdu = await reader.readexactly(length - 1)
                await self._request(conn, tid, unit, pdu)
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        except asyncio.CancelledError:
            pass
        finally:
            self._conns.discard(conn)
            with contextlib.suppress(Exception):
                writer.close()

    # ---------------------------------------------------------------- requests
    async def _request(self, conn: _Conn, tid: int, unit: int, pdu: bytes) -> None:
        self.requests += 1
        self.runner.tick()
        if self.runner.status_word() & StatusBit.OVERFLOW:
            self.overflowed = True  # the plant was upset: a tank at its rim
        fc = pdu[0]
        is_measurement = False
        if fc == 4 and len(pdu) >= 5:
            address, count = struct.unpack(">HH", pdu[1:5])
            is_measurement = address <= self._y < address + count
        is_write = fc in (5, 6, 15, 16, 23)
        fault = self.fault
        targeted = fault is not None and (
            fault.target == "all"
            or (fault.target == "measurement" and is_measurement)
            or (fault.target == "write" and is_write)
        )
        if is_measurement:
            self.measurement_requests += 1
            # a held reply carries the true value (or none: the gateway gave up)
            self.measurement_faulted = targeted and fault.kind is not Kind.DELAY
        if targeted:
            self.faulted_requests += 1
        assert fault is not None or not targeted
        if unit != self.device_id:
            reply = bytes([fc | 0x80, 11])
        else:
            reply = self._answer(fc, pdu, fault if targeted else None)
        frame = _frame(tid, unit, reply)
        if not targeted:
            self._send(conn, frame, is_measurement)
            return
        assert fault is not None
        await self._send_faulted(conn, fault, tid, unit, fc, reply, frame, is_measurement)

    def _send(self, conn: _Conn, frame: bytes, is_measurement: bool) -> None:
        if conn.writer.is_closing():
            return
        conn.writer.write(frame)
        if is_measurement:
            self._last_reply = frame

    async def _send_faulted(
        self,
        conn: _Conn,
        fault: Fault,
        tid: int,
        unit: int,
        fc: int,
        reply: bytes,
        frame: bytes,
        is_measurement: bool,
    ) -> None:
        k = fault.kind
        w = conn.writer
        if k is Kind.WRONG_TID:
            w.write(_frame((tid + 0x5555) & 0xFFFF, unit, reply))
        elif k is Kind.WRONG_UNIT:
            w.write(_frame(tid, (unit + 1) & 0xFF, reply))
        elif k is Kind.WRONG_FC:
            wrong = 3 if fc != 3 else 4
            w.write(_frame(tid, unit, bytes([wrong]) + reply[1:]))
        elif k is Kind.WRONG_BYTE_COUNT:  # the count byte claims two bytes more than follow
            w.write(_frame(tid, unit, bytes([reply[0], (reply[1] + 2) & 0xFF]) + reply[2:]))
        elif k is Kind.SHORT_REPLY:  # consistent framing, one register less than asked
            data = reply[2:-2]
            w.write(_frame(tid, unit, bytes([reply[0], len(data)]) + data))
        elif k is Kind.TRUNCATED:  # the frame stops half way; the connection stays open
            w.write(frame[: len(frame) // 2])
        elif k is Kind.OVERSIZE_LENGTH:
            w.write(struct.pack(">HHHB", tid, 0, 4000, unit) + reply)
        elif k is Kind.STALE:  # an earlier reply first (its old id and data), then this one
            if self._last_reply is not None:
                w.write(self._last_reply)
            self._send(conn, frame, is_measurement)
        elif k is Kind.DELAY:
            await asyncio.sleep(fault.arg)
            self._send(conn, frame, is_measurement)
        elif k is Kind.RESET_MID_FRAME:
            w.write(frame[: len(frame) // 2])
            with contextlib.suppress(Exception):
                await w.drain()
            sock = w.get_extra_info("socket")
            if sock is not None:  # RST instead of FIN
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            w.transport.abort()
        elif k in (Kind.NEVER_ANSWER, Kind.CLOSE_AFTER_ACCEPT):
            pass  # read, never answered (close-after-accept: a connection made earlier)
        else:  # exception and data faults are in the reply already
            self._send(conn, frame, is_measurement)

    def _answer(self, fc: int, pdu: bytes, fault: Fault | None) -> bytes:
        """The reply PDU to a request (a data or exception fault already applied)."""
        if fault is not None and fault.kind is Kind.EXCEPTION:
            if fc == 16 and len(pdu) >= 6:  # recorded, refused, not applied
                address, count, _ = struct.unpack(">HHB", pdu[1:6])
                regs = list(struct.unpack(f">{count}H", pdu[6 : 6 + 2 * count]))
                self._write_registers(address, regs, apply=False)
            if fc == 23 and len(pdu) >= 10:
                _, _, address, count, _ = struct.unpack(">HHHHB", pdu[1:10])
                regs = list(struct.unpack(f">{count}H", pdu[10 : 10 + 2 * count]))
                self._write_registers(address, regs, apply=False)
            return bytes([fc | 0x80, int(fault.arg)])
        try:
            if fc in (3, 4) and len(pdu) == 5:
                address, count = struct.unpack(">HH", pdu[1:5])
                regs = self._read_registers(_FC_TABLE[fc], address, count, fault)
                if regs is None:
                    return bytes([fc | 0x80, 2])
                return bytes([fc, 2 * count]) + struct.pack(f">{count}H", *regs)
            if fc in (1, 2) and len(pdu) == 5:
                address, count = struct.unpack(">HH", pdu[1:5])
                bits = self._read_bits(_FC_TABLE[fc], address, count)
                if bits is None:
                    return bytes([fc | 0x80, 2])
                packed = bytearray((count + 7) // 8)
                for i, b in enumerate(bits):
                    packed[i // 8] |= int(b) << (i % 8)
                return bytes([fc, len(packed)]) + bytes(packed)
            if fc == 16 and len(pdu) >= 6:
                address, count, _ = struct.unpack(">HHB", pdu[1:6])
                regs = list(struct.unpack(f">{count}H", pdu[6 : 6 + 2 * count]))
                code = self._write_registers(address, regs)
                return bytes([fc | 0x80, code]) if code else pdu[:5]
            if fc == 23 and len(pdu) >= 10:  # the write first, then the read (the standard)
                r_address, r_count, address, count, _ = struct.unpack(">HHHHB", pdu[1:10])
                regs = list(struct.unpack(f">{count}H", pdu[10 : 10 + 2 * count]))
                code = self._write_registers(address, regs)
                if code:
                    return bytes([fc | 0x80, code])
                out = self._read_registers(Table.HOLDING_REGISTER, r_address, r_count, fault)
                if out is None:
                    return bytes([fc | 0x80, 2])
                return bytes([fc, 2 * r_count]) + struct.pack(f">{r_count}H", *out)
            if fc == 6 and len(pdu) == 5:
                address, value = struct.unpack(">HH", pdu[1:5])
                code = self._write_registers(address, [value])
                return bytes([fc | 0x80, code]) if code else pdu
            if fc == 5 and len(pdu) == 5:
                address, value = struct.unpack(">HH", pdu[1:5])
                code = self._write_coils(address, [value == 0xFF00])
                return bytes([fc | 0x80, code]) if code else pdu
            if fc == 15 and len(pdu) >= 6:
                address, count, _ = struct.unpack(">HHB", pdu[1:6])
                bits = [bool(pdu[6 + i // 8] >> (i % 8) & 1) for i in range(count)]
                code = self._write_coils(address, bits)
                return bytes([fc | 0x80, code]) if code else pdu[:5]
        except (struct.error, IndexError):
            return bytes([fc | 0x80, 3])
        return bytes([fc | 0x80, 1])

    # ------------------------------------------------------------------ memory
    def _value(self, sig: Signal, fault: Fault | None) -> float:
        value = float(self.runner.read(sig.name))
        if fault is None or fault.signal != sig.name:
            return value
        k = fault.kind
        if k is Kind.NAN:
            return math.nan
        if k is Kind.POS_INF:
            return math.inf
        if k is Kind.NEG_INF:
            return -math.inf
        if k is Kind.DENORMAL:
            return DENORMAL
        if k is Kind.STUCK:
            return self._stuck.get(sig.name, value)
        if k is Kind.BROKEN_WIRE:
            return fault.arg
        return value

    def _read_registers(
        self, table: Table, address: int, count: int, fault: Fault | None
    ) -> list[int] | None:
        if count < 1 or count > 125:
            return None
        regs: dict[int, int] = {}
        for sig in self._tables[table]:
            if sig.end <= address or sig.address >= address + count:
                continue
            if sig.dtype is DataType.FLOAT32:
                words = struct.unpack(">HH", struct.pack(">f", self._value(sig, fault)))
            else:
                words = (int(self.runner.read(sig.name)) & 0xFFFF,)
            for i, word in enumerate(words):
                regs[sig.address + i] = word
        if any(a not in regs for a in range(address, address + count)):
            return None  # a gap or past the end: ILLEGAL DATA ADDRESS
        return [regs[a] for a in range(address, address + count)]

    def _read_bits(self, table: Table, address: int, count: int) -> list[bool] | None:
        if table is Table.DISCRETE_INPUT:
            if address + count > 16:
                return None
            word = self.runner.status_word()
            return [bool(word >> (address + i) & 1) for i in range(count)]
        coils = {s.address: s for s in self._tables[Table.COIL]}
        if any(address + i not in coils for i in range(count)):
            return None
        return [bool(self.runner.read(coils[address + i].name)) for i in range(count)]

    def _write_registers(self, address: int, regs: list[int], *, apply: bool = True) -> int:
        end = address + len(regs)
        values: dict[str, float] = {}
        covered: set[int] = set()
        for sig in self._tables[Table.HOLDING_REGISTER]:
            if sig.end <= address or sig.address >= end:
                continue
            if sig.address < address or sig.end > end:
                return 2  # half a float32
            i = sig.address - address
            words = regs[i : i + sig.registers]
            if sig.dtype is DataType.FLOAT32:
                values[sig.name] = struct.unpack(">f", struct.pack(">HH", *words))[0]
            else:
                values[sig.name] = float(words[0])
            covered.update(range(sig.address, sig.end))
        if covered != set(range(address, end)):
            return 2
        refused = not apply
        if apply:
            try:
                self.runner.write_many(values)
            except SignalError:
                refused = True
        self.writes.append(
            WriteRecord(self.plant_time, values, self.measurement_faulted, refused, self.stopping)
        )
        return 3 if refused else 0

    def _write_coils(self, address: int, bits: list[bool]) -> int:
        coils = {s.address: s for s in self._tables[Table.COIL]}
        names = {}
        for i, bit in enumerate(bits):
            sig = coils.get(address + i)
            if sig is None:
                return 2
            names[sig.name] = bit
        self.runner.write_many(names)
        return 0


def _frame(tid: int, unit: int, pdu: bytes) -> bytes:
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu

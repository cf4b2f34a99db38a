"""Modbus TCP client adapter (the only module of :mod:`apc_gateway` importing pymodbus).

:class:`ModbusAdapter` implements :class:`~apc_gateway.fieldbus.base.FieldbusAdapter` on
top of pymodbus 3.16's ``AsyncModbusTcpClient``. What it adds to the library:

Block reads
    The read points are grouped per table into blocks of at most ``max_block``
    registers (``16 * max_block``, at most 2000, bits for coils and discrete inputs),
    merging points separated by gaps of at most ``max_gap`` registers
    (``16 * max_gap`` bits). One request per block per cycle. A device that refuses a
    gap with ILLEGAL_DATA_ADDRESS (exception 2) makes the adapter split that block at
    its gaps, at once and for good (logged once).
Codecs
    Values are decoded and encoded with pymodbus' own ``convert_from_registers`` /
    ``convert_to_registers``; ``engineering = raw * scale + offset``. Commands are
    validated (finite, integer types rounded half away from zero and range-checked)
    before any byte goes out.
Quality
    A read block answered with a Modbus exception response makes each of its signals
    BAD (``"exception 4 (SLAVE_DEVICE_FAILURE)"``) and the cycle still returns a
    :class:`~apc_gateway.fieldbus.base.Reading`; a non-finite float is BAD. A timeout
    or a lost connection raises instead (no partial reading).
Timeouts and transaction ids
    Every request is bounded by ``timeout_s`` (``asyncio.timeout``; pymodbus' own
    timeout is set longer, as a backstop only). After any timeout, protocol error or
    cancellation the connection is closed and the next request goes out on a new TCP
    connection with a new client, so a late reply can never be taken as the answer of
    a later request. (pymodbus 3.16's own server stamps a reply delayed in its
    datastore with the transaction id of the *latest* request on the connection, so
    the client's transaction id check alone does not catch it.) Only a genuine
    cancellation of the calling task (``Task.cancelling() > 0``) leaves the adapter as
    a cancellation; any other exception becomes a ``FieldbusError``.
Reply framing
    Every received byte is checked before pymodbus parses it (its ``trace_packet``
    hook): protocol id 0, an MBAP length of 2..254, the transaction id and unit id of
    the request in flight, its function code (or the exception code of it), a byte
    count that matches both the data and the quantity asked for, the echo of a write,
    no bytes beyond the reply and none while nothing is asked. A reply that fails is a
    protocol error at once (:class:`~apc_gateway.fieldbus.base.FieldbusError`, the
    connection is reset), not a timeout later; pymodbus never sees it, so it neither
    logs hex dumps nor raises inside its protocol callback (which asyncio would log
    with a traceback). Stale replies (an earlier transaction id) count as protocol
    errors: after a timeout the adapter reconnects, so a conforming device never sends
    one.
Reconnection
    pymodbus' automatic reconnection is disabled (``reconnect_delay=0``) and its
    retries too (``retries=0``). ``connect()`` makes one attempt; ``read()`` and
    ``write()`` on a dead link make one attempt when the backoff interval has elapsed
    (exponential from ``reconnect_initial_s`` to ``reconnect_max_s``, reset after a
    successful request) and otherwise raise
    :class:`~apc_gateway.fieldbus.base.NotConnectedError` at once. The first attempt
    after the end of a healthy period is immediate. A connection closed by the peer is
    noticed at once, also in the middle of a request.
One request in flight
    ``read()`` and ``write()`` are serialised by an :class:`asyncio.Lock`.
Logging on the edge
    ERROR once when communication fails, DEBUG for each further failed attempt while
    it stays down, INFO once on recovery with the time it was down; per-block exception
    responses are logged (WARNING) when they start or change and (INFO) when they end.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import struct
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.pdu import ModbusPDU

from apc_gateway.config.models import ModbusPlant, Register

from .base import (
    FieldbusError,
    FieldbusTimeout,
    InvalidCommandError,
    LinkBackoff,
    NotConnectedError,
    Quality,
    Reading,
    SignalValue,
    WriteRefusedError,
    cancel_requested,
    round_half_away,
)

__all__ = [
    "InvalidCommandError",
    "ModbusAdapter",
    "ModbusPoint",
    "ModbusSettings",
    "ModbusStats",
    "ModbusWriteRefusedError",
    "ReadBlock",
    "exception_name",
]

_log = logging.getLogger(__name__)

Table = Literal["holding", "input", "coil", "discrete"]
WordOrder = Literal["big", "little"]

#: Protocol limits per request (Modbus Application Protocol v1.1b3).
_MAX_READ_REGISTERS = 125
_MAX_READ_BITS = 2000
_MAX_WRITE_REGISTERS = 123
_MAX_WRITE_BITS = 1968
_FLOAT32_MAX = 3.4028234663852886e38

_DATATYPE = AsyncModbusTcpClient.DATATYPE
_DATATYPES = {
    "float32": _DATATYPE.FLOAT32,
    "int16": _DATATYPE.INT16,
    "uint16": _DATATYPE.UINT16,
    "int32": _DATATYPE.INT32,
    "uint32": _DATATYPE.UINT32,
}
_INT_RANGES = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}
_READ_FC = {"coil": 1, "discrete": 2, "holding": 3, "input": 4}
_READ_METHOD = {
    "coil": "read_coils",
    "discrete": "read_discrete_inputs",
    "holding": "read_holding_registers",
    "input": "read_input_registers",
}
_TABLE_ORDER: tuple[Table, ...] = ("coil", "discrete", "holding", "input")

#: Names of the exception codes as the Modbus specification has them.
_EXCEPTION_NAMES = {
    1: "ILLEGAL_FUNCTION",
    2: "ILLEGAL_DATA_ADDRESS",
    3: "ILLEGAL_DATA_VALUE",
    4: "SLAVE_DEVICE_FAILURE",
    5: "ACKNOWLEDGE",
    6: "SLAVE_DEVICE_BUSY",
    7: "NEGATIVE_ACKNOWLEDGE",
    8: "MEMORY_PARITY_ERROR",
    10: "GATEWAY_PATH_UNAVAILABLE",
    11: "GATEWAY_TARGET_DEVICE_FAILED_TO_RESPOND",
}
_ILLEGAL_DATA_ADDRESS = 2


def exception_name(code: int) -> str:
    """Text of a Modbus exception code, e.g. ``"exception 4 (SLAVE_DEVICE_FAILURE)"``.

    Parameters
    ----------
    code : int
        Exception code of a Modbus exception response (1-255).

    Returns
    -------
    str
    """
    return f"exception {code} ({_EXCEPTION_NAMES.get(code, 'UNKNOWN')})"


class ModbusWriteRefusedError(WriteRefusedError):
    """The device answered one or more write requests with an exception response.

    Attributes
    ----------
    refusals : Mapping[str, int]
        Exception code by refused signal name. Signals not listed were written.
    """

    def __init__(self, refusals: Mapping[str, int]) -> None:
        self.refusals = dict(refusals)
        parts = ", ".join(f"{name}: {exception_name(code)}" for name, code in refusals.items())
        super().__init__(f"write refused by the device ({parts})")


@dataclass(frozen=True)
class ModbusPoint:
    """One signal at one Modbus location.

    Attributes
    ----------
    name : str
        Signal name (unique among the adapter's reads, and among its writes).
    register : Register
        Table, zero-based address, data type, word order, ``scale`` and ``offset``
        (``engineering = raw * scale + offset``).
    """

    name: str
    register: Register


@dataclass(frozen=True)
class ModbusSettings:
    """Connection and request parameters of one Modbus TCP server.

    Attributes
    ----------
    host : str
        Host name or IP address of the server (PLC).
    port : int
        TCP port.
    device_id : int
        Unit id sent with each request (0-255).
    timeout_s : float
        Per-request and per-connect timeout (s).
    reconnect_initial_s, reconnect_max_s : float
        First and largest interval between reconnection attempts (s); the interval
        doubles after each failed attempt.
    word_order : {"big", "little"}
        Default word order of 32-bit values ("big": high word at the lower address).
    max_block : int
        Largest read request in registers (1-125); bit tables use ``16 * max_block``
        bits, at most 2000.
    max_gap : int
        Largest run of unused registers (``16 * max_gap`` bits) a read block may span
        to save a request (0 = contiguous blocks only).
    """

    host: str
    port: int = 502
    device_id: int = 1
    timeout_s: float = 0.5
    reconnect_initial_s: float = 0.2
    reconnect_max_s: float = 10.0
    word_order: WordOrder = "big"
    max_block: int = 120
    max_gap: int = 4

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("host must not be empty")
        if not 1 <= self.port <= 65535:
            raise ValueError(f"port must be in 1..65535, got {self.port}")
        if not 0 <= self.device_id <= 255:
            raise ValueError(f"device_id must be in 0..255, got {self.device_id}")
        for key in ("timeout_s", "reconnect_initial_s", "reconnect_max_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number of seconds, got {value}")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        if self.word_order not in ("big", "little"):
            raise ValueError(f"word_order must be 'big' or 'little', got {self.word_order!r}")
        if not 1 <= self.max_block <= _MAX_READ_REGISTERS:
            raise ValueError(f"max_block must be in 1..125, got {self.max_block}")
        if self.max_gap < 0:
            raise ValueError(f"max_gap must be >= 0, got {self.max_gap}")

    @classmethod
    def from_config(cls, plant: ModbusPlant, *, max_gap: int = 4) -> ModbusSettings:
        """Settings of the ``[plant]`` section of a loop file.

        Parameters
        ----------
        plant : ModbusPlant
        max_gap : int, optional
            See the class attributes (not part of the loop file yet).

        Returns
        -------
        ModbusSettings
        """
        return cls(
            host=plant.host,
            port=plant.port,
            device_id=plant.device_id,
            timeout_s=plant.timeout_s,
            reconnect_initial_s=plant.reconnect_initial_s,
            reconnect_max_s=plant.reconnect_max_s,
            word_order=plant.word_order,
            max_block=plant.max_block,
            max_gap=max_gap,
        )


@dataclass
class ModbusStats:
    """Counters of one adapter (cumulative since construction).

    Attributes
    ----------
    requests : int
        Requests sent.
    timeouts : int
        Requests not answered within ``timeout_s``.
    reconnects : int
        Successful connections after the first one.
    connect_failures : int
        Failed connection attempts.
    exception_responses : int
        Requests answered with a Modbus exception response.
    last_error : str
        The latest communication fault or exception response ("" if none yet).
    rtt_last_s : float
        Round trip of the latest answered request (s; NaN before the first).
    stray_cancellations : int
        Cancellations raised inside pymodbus although the calling task was not
        cancelled, translated into :class:`~apc_gateway.fieldbus.base.FieldbusError`.
    protocol_errors : int
        Replies refused by the framing check (see the module docstring).
    """

    requests: int = 0
    timeouts: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    exception_responses: int = 0
    last_error: str = ""
    rtt_last_s: float = math.nan
    stray_cancellations: int = 0
    protocol_errors: int = 0


@dataclass(frozen=True)
class ReadBlock:
    """One read request of the cycle.

    Attributes
    ----------
    table : {"holding", "input", "coil", "discrete"}
    address : int
        First register (bit) read, zero-based.
    count : int
        Registers (bits) read.
    signals : tuple[str, ...]
        Signals decoded from the block, by address.
    """

    table: Table
    address: int
    count: int
    signals: tuple[str, ...]


@dataclass(frozen=True)
class _Member:
    point: ModbusPoint
    offset: int  # from the block start, in registers (bits)
    width: int


@dataclass(frozen=True)
class _Block:
    table: Table
    start: int
    count: int
    members: tuple[_Member, ...]
    gaps: bool

    @property
    def info(self) -> ReadBlock:
        names = tuple(m.point.name for m in self.members)
        return ReadBlock(self.table, self.start, self.count, names)

    @property
    def label(self) -> str:
        return f"{self.table} {self.start}..{self.start + self.count - 1}"


@dataclass(frozen=True)
class _WriteGroup:
    table: Table
    start: int
    payload: tuple[Any, ...]  # registers (int) or bits (bool)
    names: tuple[str, ...]


def _is_bit_table(table: str) -> bool:
    return table in ("coil", "discrete")


def _plan_blocks(points: Sequence[ModbusPoint], max_block: int, max_gap: int) -> list[_Block]:
    """Group read points into blocks: per table, by address, greedily.

    A point joins the open block when the gap before it is at most ``max_gap``
    registers (``16 * max_gap`` bits) and the block then still spans at most
    ``max_block`` registers (``16 * max_block`` bits, at most 2000).
    """
    blocks: list[_Block] = []
    for table in _TABLE_ORDER:
        pts = sorted(
            (p for p in points if p.register.table == table),
            key=lambda p: (p.register.address, -p.register.width),
        )
        bits = _is_bit_table(table)
        limit = min(_MAX_READ_BITS, 16 * max_block) if bits else max_block
        gap_limit = 16 * max_gap if bits else max_gap
        groups: list[tuple[list[ModbusPoint], bool]] = []
        end = 0
        for p in pts:
            a, e = p.register.address, p.register.address + p.register.width
            if groups:
                members, gaps = groups[-1]
                start = members[0].register.address
                if a - end <= gap_limit and max(e, end) - start <= limit:
                    members.append(p)
                    groups[-1] = (members, gaps or a > end)
                    end = max(e, end)
                    continue
            groups.append(([p], False))
            end = e
        for members, gaps in groups:
            block = _sub_block(table, [_Member(p, 0, p.register.width) for p in members])
            blocks.append(_Block(table, block.start, block.count, block.members, gaps))
    return blocks


def _split_at_gaps(block: _Block) -> list[_Block]:
    """The contiguous sub-blocks of a block (for devices that refuse gap addresses)."""
    out: list[_Block] = []
    group: list[_Member] = []
    end = 0
    for m in block.members:
        a = block.start + m.offset
        if group and a > end:
            out.append(_sub_block(block.table, group))
            group = []
        if not group:
            end = a
        group.append(m)
        end = max(end, a + m.width)
    out.append(_sub_block(block.table, group))
    return out


def _sub_block(table: Table, members: list[_Member]) -> _Block:
    start = min(m.point.register.address for m in members)
    end = max(m.point.register.address + m.width for m in members)
    return _Block(
        table,
        start,
        end - start,
        tuple(_Member(m.point, m.point.register.address - start, m.width) for m in members),
        False,
    )


@dataclass(frozen=True)
class _Expected:
    """The request in flight, as the reply must match it."""

    tid: int
    unit: int
    fc: int
    address: int
    count: int


_MBAP = struct.Struct(">HHHB")
_MAX_MBAP_LENGTH = 254  # unit id + a PDU of at most 253 bytes


def _screen_reply(data: bytes, expected: _Expected | None) -> str | None:
    """Why ``data`` (the receive buffer) cannot be the reply to ``expected``, or None.

    None also for a reply that is still incomplete but plausible so far.
    """
    if not data:
        return None
    if expected is None:
        return f"{len(data)} bytes from the device while no request was pending"
    if len(data) >= 4 and data[2:4] != b"\0\0":
        return f"reply with protocol id {int.from_bytes(data[2:4], 'big')}, not 0 (Modbus)"
    if len(data) < _MBAP.size:
        return None
    tid, _, length, unit = _MBAP.unpack_from(data)
    if not 2 <= length <= _MAX_MBAP_LENGTH:
        return f"reply with MBAP length {length} (2..{_MAX_MBAP_LENGTH})"
    if tid != expected.tid:
        return (
            f"reply with transaction id {tid}, expected {expected.tid} (a stale or foreign reply)"
        )
    if unit != expected.unit:
        return f"reply from unit id {unit}, expected {expected.unit}"
    pdu = data[_MBAP.size : _MBAP.size + length - 1]
    fc = pdu[0] if pdu else None
    if fc is not None and fc not in (expected.fc, expected.fc | 0x80):
        return f"reply with function code {fc}, expected {expected.fc}"
    if len(data) < 6 + length:
        return None  # the rest is on its way
    if len(data) > 6 + length:
        return f"{len(data) - 6 - length} bytes after the reply"
    if fc == expected.fc | 0x80:
        return None if len(pdu) == 2 else f"exception reply of {len(pdu)} bytes, expected 2"
    if expected.fc in (1, 2, 3, 4):
        want = (expected.count + 7) // 8 if expected.fc in (1, 2) else 2 * expected.count
        got = len(pdu) - 2
        if len(pdu) < 2 or pdu[1] != got:
            count = pdu[1] if len(pdu) >= 2 else None
            return f"reply byte count {count} but {got} data bytes follow"
        if got != want:
            return f"reply with {got} data bytes, expected {want} for {expected.count} values"
        return None
    if len(pdu) != 5:
        return f"write reply of {len(pdu)} bytes, expected 5"
    address, quantity = struct.unpack_from(">HH", pdu, 1)
    if address != expected.address or (expected.fc in (15, 16) and quantity != expected.count):
        return (
            f"write reply echoes address {address} quantity {quantity}, "
            f"expected {expected.address} / {expected.count}"
        )
    return None


class ModbusAdapter:
    """Modbus TCP client of one PLC, implementing the ``FieldbusAdapter`` protocol.

    Parameters
    ----------
    settings : ModbusSettings
    reads : Sequence[ModbusPoint]
        Signals returned by :meth:`read` (any table), in this order.
    writes : Sequence[ModbusPoint]
        Signals accepted by :meth:`write` (holding registers or coils).
    clock : Callable[[], float], optional
        Monotonic clock (s) for the reading timestamps and the reconnection backoff.

    Raises
    ------
    ValueError
        Duplicate names, a write point in a read-only table, or overlapping write points.

    Notes
    -----
    A read blocks for at most ``timeout_s`` per request (plus one connection attempt of
    at most ``timeout_s`` when the link is down and the backoff has elapsed); the first
    request that times out ends the call. Blocks are read in table order (coils,
    discrete inputs, holding registers, input registers), then by address.
    """

    def __init__(
        self,
        settings: ModbusSettings,
        reads: Sequence[ModbusPoint],
        writes: Sequence[ModbusPoint],
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._settings = settings
        self._clock = clock
        self._reads = tuple(reads)
        self._writes = {p.name: p for p in writes}
        _check_names(self._reads, "reads")
        _check_names(tuple(writes), "writes")
        for p in writes:
            if not p.register.writable:
                raise ValueError(f"write point {p.name}: table {p.register.table!r} is read-only")
        _check_no_overlap(tuple(writes))
        self._blocks = _plan_blocks(self._reads, settings.max_block, settings.max_gap)
        self.stats = ModbusStats()
        self._where = f"{settings.host}:{settings.port} (unit {settings.device_id})"
        self._lock = asyncio.Lock()
        self._client: AsyncModbusTcpClient | None = None
        self._generation = 0
        self._link_lost = False
        self._inflight: asyncio.Timeout | None = None
        self._expected: _Expected | None = None
        self._protocol_error = ""
        self._closed = False
        self._ever_connected = False
        self._link = LinkBackoff(
            f"Modbus {self._where}",
            settings.reconnect_initial_s,
            settings.reconnect_max_s,
            clock,
            _log,
        )
        self._block_faults: dict[tuple[str, int], int] = {}

    # ------------------------------------------------------------------ properties
    @property
    def settings(self) -> ModbusSettings:
        """The connection settings."""
        return self._settings

    @property
    def read_plan(self) -> tuple[ReadBlock, ...]:
        """The read requests of one cycle, in the order they are sent."""
        return tuple(b.info for b in self._blocks)

    @property
    def connected(self) -> bool:
        """Whether the TCP connection is up (as far as the adapter knows)."""
        client = self._client
        return client is not None and not self._link_lost and client.connected

    # ------------------------------------------------------------------ interface
    async def connect(self) -> None:
        """Open the connection: one attempt of at most ``timeout_s``.

        Raises
        ------
        NotConnectedError
            The server refused, could not be reached or did not accept in time; the
            backoff schedule of :meth:`read` / :meth:`write` starts from now.
        """
        with self._edge("connect"):
            async with self._lock:
                self._closed = False
                if not self.connected:
                    await self._open()

    async def read(self) -> Reading:
        """Read every read point (one request per block).

        Returns
        -------
        Reading
            A value for every read point, in engineering units, with its quality.

        Raises
        ------
        NotConnectedError
            No connection and none could be made now.
        FieldbusTimeout
            A request was not answered within ``timeout_s`` (the connection is reset).
        FieldbusError
            The connection was lost or the device answered incoherently.
        """
        with self._edge("read"):
            return await self._read()

    async def _read(self) -> Reading:
        async with self._lock:
            await self._ensure_link()
            started = self._clock()
            values: dict[str, SignalValue] = {}
            requests = 0
            queue = deque(self._blocks)
            while queue:
                block = queue.popleft()
                response = await self._execute(
                    _READ_METHOD[block.table], block.start, count=block.count
                )
                requests += 1
                if response.isError():
                    code = int(response.exception_code)
                    self.stats.exception_responses += 1
                    if code == _ILLEGAL_DATA_ADDRESS and block.gaps:
                        queue.extendleft(reversed(self._split(block)))
                        continue
                    self._block_exception(block, code)
                    bad = SignalValue(math.nan, Quality.BAD, exception_name(code))
                    for m in block.members:
                        values[m.point.name] = bad
                    continue
                self._check_function(response, _READ_FC[block.table], f"read {block.label}")
                self._block_ok(block)
                values.update(self._decode(block, response))
            finished = self._clock()
            self._recovered()
        ordered = {p.name: values[p.name] for p in self._reads}
        return Reading(ordered, started, finished, {"requests": float(requests)})

    async def write(self, commands: Mapping[str, float]) -> None:
        """Write commands (engineering units) by signal name.

        Every command is validated and encoded before anything is sent; adjacent
        signals of one table go out in one request (function 16 for registers, 5 or 15
        for coils). When the device refuses a request the others are still sent.

        Parameters
        ----------
        commands : Mapping[str, float]
            Value by write-point name. Coils take 0 or 1 (after scale and offset).

        Raises
        ------
        InvalidCommandError
            Unknown signal, value not finite or out of the range of its type; nothing
            was sent.
        ModbusWriteRefusedError
            The device answered with an exception response (names the signals and
            codes); the other signals were written.
        NotConnectedError, FieldbusTimeout, FieldbusError
            As for :meth:`read`; later requests of the call were not sent.
        """
        if not commands:
            return
        with self._edge("write"):
            await self._write(commands)

    async def _write(self, commands: Mapping[str, float]) -> None:
        groups = self._plan_writes(commands)
        async with self._lock:
            await self._ensure_link()
            refusals: dict[str, int] = {}
            for g in groups:
                label = f"write {g.table} {g.start}..{g.start + len(g.payload) - 1}"
                if g.table == "holding":
                    fc = 16
                    response = await self._execute("write_registers", g.start, list(g.payload))
                elif len(g.payload) == 1:
                    fc = 5
                    response = await self._execute("write_coil", g.start, g.payload[0])
                else:
                    fc = 15
                    response = await self._execute("write_coils", g.start, list(g.payload))
                if response.isError():
                    code = int(response.exception_code)
                    self.stats.exception_responses += 1
                    self.stats.last_error = f"{label}: {exception_name(code)}"
                    refusals.update(dict.fromkeys(g.names, code))
                    continue
                self._check_function(response, fc, label)
            self._recovered()
        if refusals:
            raise ModbusWriteRefusedError(refusals)

    async def close(self) -> None:
        """Close the connection (idempotent); a request in flight fails at once.

        :meth:`read` and :meth:`write` then raise :class:`NotConnectedError` until
        :meth:`connect` is called again.
        """
        self._closed = True
        self._abort_inflight()
        self._discard_client()

    # ------------------------------------------------------------------ connection
    async def _ensure_link(self) -> None:
        if self._closed:
            raise NotConnectedError(f"Modbus {self._where}: adapter closed")
        if self.connected:
            return
        if self._client is not None:  # the peer closed the connection while idle
            self._drop(self._protocol_error or "connection closed by the device")
        wait = self._link.wait()
        if wait > 0:
            raise NotConnectedError(
                f"Modbus {self._where}: not connected ({self.stats.last_error}); "
                f"next attempt in {wait:.3g} s"
            )
        await self._open()

    async def _open(self) -> None:
        """One connection attempt with a new client; raise NotConnectedError on failure."""
        self._discard_client()
        s = self._settings
        generation = self._generation

        def on_link(up: bool) -> None:
            self._on_link(generation, up)

        def on_pdu(sending: bool, pdu: ModbusPDU) -> ModbusPDU:
            if sending and generation == self._generation:
                count = pdu.count or len(pdu.registers) or len(pdu.bits)
                self._expected = _Expected(
                    pdu.transaction_id, pdu.dev_id, pdu.function_code, pdu.address, count
                )
            return pdu

        def on_packet(sending: bool, data: bytes) -> bytes:
            return data if sending else self._screen(generation, data)

        reason = "connection refused or host unreachable"
        ok = False
        try:
            client = AsyncModbusTcpClient(
                s.host,
                port=s.port,
                name=f"apc-gateway {s.host}:{s.port}",
                timeout=2 * s.timeout_s + 1.0,  # backstop only: our own timeouts fire first
                retries=0,  # we decide about retries (we reconnect instead)
                reconnect_delay=0,  # no pymodbus reconnect task: we reconnect ourselves
                reconnect_delay_max=0,
                trace_connect=on_link,
                trace_pdu=on_pdu,
                trace_packet=on_packet,
            )
        except Exception as exc:  # a library exception must not escape untranslated
            client = None
            reason = f"cannot create the client: {exc}"
        if client is not None:
            self._client = client
            try:
                async with asyncio.timeout(s.timeout_s):
                    ok = await client.connect()
            except TimeoutError:
                reason = f"no connection within {s.timeout_s:g} s"
            except asyncio.CancelledError as exc:
                if cancel_requested():
                    self._discard_client()
                    raise
                self.stats.stray_cancellations += 1
                reason = f"connect failed: stray cancellation inside pymodbus ({exc!r})"
            except Exception as exc:
                reason = f"connect failed: {exc}"
        if not (ok and client is not None and client.connected and not self._link_lost):
            self._discard_client()
            self.stats.connect_failures += 1
            self._fault(f"cannot connect: {reason}", attempt=True)
            raise NotConnectedError(f"Modbus {self._where}: {reason}")
        if self._ever_connected:
            self.stats.reconnects += 1
            _log.debug("Modbus %s: connected again", self._where)
        else:
            _log.info("Modbus %s: connected", self._where)
        self._ever_connected = True

    def _on_link(self, generation: int, up: bool) -> None:
        """Called by pymodbus (trace_connect) when the connection goes up or down."""
        if generation != self._generation or up:
            return
        self._link_lost = True
        self._abort_inflight()

    def _screen(self, generation: int, data: bytes) -> bytes:
        """Called by pymodbus with the receive buffer: pass it on, or refuse the reply."""
        if generation != self._generation:
            return b""  # a discarded client: nothing of it may be taken
        inflight = self._inflight
        if inflight is not None and inflight.expired():
            return b""  # too late: the request timed out (the connection is being reset)
        problem = _screen_reply(data, self._expected)
        if problem is None:
            return data
        if not self._protocol_error:
            self.stats.protocol_errors += 1
            self._protocol_error = problem
        self._link_lost = True  # the connection is unusable from now on
        self._abort_inflight()
        return b""  # pymodbus parses nothing of it (and logs nothing)

    def _abort_inflight(self) -> None:
        cm = self._inflight
        if cm is not None and not cm.expired():
            self._link_lost = True
            with contextlib.suppress(RuntimeError):  # RuntimeError: already expiring
                cm.reschedule(asyncio.get_running_loop().time())

    def _discard_client(self) -> None:
        """Close and forget the client; its late callbacks are ignored from now on."""
        self._generation += 1
        client, self._client = self._client, None
        self._link_lost = False
        self._expected = None
        self._protocol_error = ""
        if client is not None:
            try:
                client.close()
            except Exception as exc:  # never let cleanup raise
                _log.debug("Modbus %s: error while closing: %s", self._where, exc)

    def _drop(self, reason: str) -> None:
        """Give up the connection after a fault; schedule the reconnection."""
        self._discard_client()
        self.stats.last_error = reason
        self._link.dropped(reason)

    def _fault(self, reason: str, *, attempt: bool = False) -> None:
        self.stats.last_error = reason
        if attempt:
            self._link.failed_attempt(reason)
        else:
            self._link.fault(reason)

    def _recovered(self) -> None:
        self._link.recovered()

    # ------------------------------------------------------------------ requests
    @contextlib.contextmanager
    def _edge(self, what: str) -> Iterator[None]:
        """Translate whatever escapes ``what`` into the FieldbusError tree.

        A genuine cancellation of the calling task passes; a stray one and any exception
        that is not ours become a :class:`FieldbusError` and the connection is reset.
        """
        try:
            yield
        except (FieldbusError, InvalidCommandError):
            raise
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            self.stats.stray_cancellations += 1
            reason = f"{what} failed: stray cancellation ({type(exc).__name__})"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}") from None
        except Exception as exc:
            reason = f"{what} failed: {exc!r}"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}") from exc

    async def _execute(self, method: str, *args: Any, **kwargs: Any) -> Any:
        """Send one request and return its response PDU (possibly an exception response).

        Any failure closes the connection and raises a FieldbusError subclass.
        """
        client = self._client
        if self._closed:
            raise NotConnectedError(f"Modbus {self._where}: adapter closed")
        if client is None or not self.connected:
            self._drop("connection closed by the device")
            raise FieldbusError(f"Modbus {self._where}: connection closed by the device")
        call: Callable[..., Awaitable[Any]] = getattr(client, method)
        timeout_s = self._settings.timeout_s
        what = f"{method}({args[0]})"
        self.stats.requests += 1
        t0 = time.perf_counter()
        try:
            async with asyncio.timeout(timeout_s) as cm:
                self._inflight = cm
                try:
                    response = await call(*args, device_id=self._settings.device_id, **kwargs)
                finally:
                    self._inflight = None
        except TimeoutError:
            if self._closed:
                raise NotConnectedError(f"Modbus {self._where}: adapter closed") from None
            if self._protocol_error:
                reason = f"{what}: {self._protocol_error}"
                self._drop(reason)
                raise FieldbusError(f"Modbus {self._where}: {reason}") from None
            if self._link_lost:
                self._drop(f"connection lost during {what}")
                raise FieldbusError(
                    f"Modbus {self._where}: connection lost during {what}"
                ) from None
            self.stats.timeouts += 1
            self._drop(f"no reply to {what} within {timeout_s:g} s")
            raise FieldbusTimeout(
                f"Modbus {self._where}: no reply to {what} within {timeout_s:g} s"
            ) from None
        except asyncio.CancelledError as exc:
            if cancel_requested():
                # the caller gave up: the reply may still come, so this link is unusable
                self._discard_client()
                self._link.allow_now()
                raise
            self.stats.stray_cancellations += 1
            self._drop(f"{what} failed: stray cancellation inside pymodbus")
            raise FieldbusError(
                f"Modbus {self._where}: {what} failed: stray cancellation inside pymodbus "
                f"({type(exc).__name__})"
            ) from None
        except Exception as exc:  # pymodbus exceptions and anything else it may raise
            self._drop(f"{what} failed: {exc}")
            raise FieldbusError(f"Modbus {self._where}: {what} failed: {exc}") from exc
        self.stats.rtt_last_s = time.perf_counter() - t0
        self._expected = None  # from now on, any byte from the device is unsolicited
        if response is None:  # not expected with no_response_expected=False
            self._drop(f"no response object for {what}")
            raise FieldbusError(f"Modbus {self._where}: no response to {what}")
        return response

    def _check_function(self, response: Any, fc: int, label: str) -> None:
        if getattr(response, "function_code", None) != fc:
            got = getattr(response, "function_code", None)
            self._drop(f"{label}: answer with function code {got}, expected {fc}")
            raise FieldbusError(
                f"Modbus {self._where}: {label}: answer with function code {got}, expected {fc}"
            )

    # ------------------------------------------------------------------ decoding
    def _decode(self, block: _Block, response: Any) -> dict[str, SignalValue]:
        bits = _is_bit_table(block.table)
        data = list(response.bits if bits else response.registers)
        if len(data) < block.count:
            reason = f"read {block.label}: {len(data)} values in the answer, expected {block.count}"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}")
        out: dict[str, SignalValue] = {}
        for m in block.members:
            r = m.point.register
            if bits:
                raw = 1.0 if data[m.offset] else 0.0
            else:
                regs = data[m.offset : m.offset + m.width]
                wo = r.word_order or self._settings.word_order
                try:
                    raw = float(
                        cast(
                            float,
                            AsyncModbusTcpClient.convert_from_registers(
                                regs, _DATATYPES[r.type], word_order=wo
                            ),
                        )
                    )
                except Exception as exc:  # defensive: sizes are right by construction
                    out[m.point.name] = SignalValue(math.nan, Quality.BAD, f"cannot decode: {exc}")
                    continue
            value = raw * r.scale + r.offset
            if not math.isfinite(value):
                out[m.point.name] = SignalValue(
                    math.nan, Quality.BAD, f"not a finite number ({raw!r})"
                )
            else:
                out[m.point.name] = SignalValue(value)
        return out

    def _split(self, block: _Block) -> list[_Block]:
        subs = _split_at_gaps(block)
        i = self._blocks.index(block)
        self._blocks[i : i + 1] = subs
        _log.warning(
            "Modbus %s: read %s refused with %s: the device has holes in its map; "
            "reading it as %d contiguous blocks from now on",
            self._where,
            block.label,
            exception_name(_ILLEGAL_DATA_ADDRESS),
            len(subs),
        )
        return subs

    def _block_exception(self, block: _Block, code: int) -> None:
        key = (block.table, block.start)
        self.stats.last_error = f"read {block.label}: {exception_name(code)}"
        if self._block_faults.get(key) != code:
            self._block_faults[key] = code
            _log.warning(
                "Modbus %s: read %s answered %s; signals %s are BAD",
                self._where,
                block.label,
                exception_name(code),
                ", ".join(m.point.name for m in block.members),
            )

    def _block_ok(self, block: _Block) -> None:
        if self._block_faults.pop((block.table, block.start), None) is not None:
            _log.info("Modbus %s: read %s answers again", self._where, block.label)

    # ------------------------------------------------------------------ encoding
    def _encode(self, name: str, value: float) -> tuple[ModbusPoint, tuple[Any, ...]]:
        point = self._writes.get(name)
        if point is None:
            raise InvalidCommandError(name, "not a write signal of this adapter")
        r = point.register
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise InvalidCommandError(name, f"{value!r} is not a number") from None
        if not math.isfinite(v):
            raise InvalidCommandError(name, f"{v!r} is not a finite number")
        raw = (v - r.offset) / r.scale
        if r.type == "bool":
            if raw not in (0.0, 1.0):
                raise InvalidCommandError(name, f"{v!r} is neither 0 nor 1 for a coil")
            return point, (raw == 1.0,)
        wo = r.word_order or self._settings.word_order
        if r.type == "float32":
            if not abs(raw) <= _FLOAT32_MAX:
                raise InvalidCommandError(name, f"{v!r} does not fit a float32")
            regs = AsyncModbusTcpClient.convert_to_registers(raw, _DATATYPE.FLOAT32, word_order=wo)
            return point, tuple(regs)
        lo, hi = _INT_RANGES[r.type]
        if not math.isfinite(raw):
            raise InvalidCommandError(name, f"{v!r} does not fit {r.type}")
        n = round_half_away(raw)
        if not lo <= n <= hi:
            raise InvalidCommandError(name, f"{v!r} (raw {n}) does not fit {r.type} [{lo}, {hi}]")
        regs = AsyncModbusTcpClient.convert_to_registers(n, _DATATYPES[r.type], word_order=wo)
        return point, tuple(regs)

    def _plan_writes(self, commands: Mapping[str, float]) -> list[_WriteGroup]:
        encoded = [self._encode(name, value) for name, value in commands.items()]
        encoded.sort(key=lambda e: (_TABLE_ORDER.index(e[0].register.table), e[0].register.address))
        max_regs = min(_MAX_WRITE_REGISTERS, self._settings.max_block)
        max_bits = min(_MAX_WRITE_BITS, 16 * self._settings.max_block)
        groups: list[_WriteGroup] = []
        for point, payload in encoded:
            r = point.register
            if groups:
                g = groups[-1]
                limit = max_bits if _is_bit_table(r.table) else max_regs
                if (
                    g.table == r.table
                    and g.start + len(g.payload) == r.address
                    and len(g.payload) + len(payload) <= limit
                ):
                    groups[-1] = _WriteGroup(
                        g.table, g.start, g.payload + payload, (*g.names, point.name)
                    )
                    continue
            groups.append(_WriteGroup(r.table, r.address, payload, (point.name,)))
        return groups


def _check_names(points: Sequence[ModbusPoint], what: str) -> None:
    seen: set[str] = set()
    for p in points:
        if not p.name:
            raise ValueError(f"{what}: a point has an empty name")
        if p.name in seen:
            raise ValueError(f"{what}: signal {p.name!r} appears twice")
        seen.add(p.name)


def _check_no_overlap(points: Sequence[ModbusPoint]) -> None:
    spans = sorted(
        (p.register.table, p.register.address, p.register.address + p.register.width, p.name)
        for p in points
    )
    for a, b in itertools.pairwise(spans):
        if a[0] == b[0] and b[1] < a[2]:
            raise ValueError(f"write points {a[3]} and {b[3]} overlap ({a[0]} address {b[1]})")

"""The Modbus TCP adapter: block reads, grouped writes, quality, reconnection, FC23.

:class:`ModbusAdapter` implements :class:`~apc_gateway.fieldbus.base.FieldbusAdapter`.
Requests are pymodbus PDUs (:mod:`.lib`) sent over the adapter's own connection
(:mod:`.transport`: one outstanding transaction, one timer per request); what each
behaviour means is in the package docstring (:mod:`apc_gateway.fieldbus.modbus`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from ..base import (
    FieldbusError,
    FieldbusTimeout,
    InvalidCommandError,
    LinkBackoff,
    NotConnectedError,
    Quality,
    Reading,
    SignalValue,
    cancel_requested,
)
from . import lib
from .codec import BlockDecoder, encode_command
from .framing import MBAP, Expected
from .plan import (
    Block,
    ReadBlock,
    WriteGroup,
    check_names,
    check_no_overlap,
    group_writes,
    is_bit_table,
    plan_blocks,
    split_at_gaps,
)
from .settings import (
    MAX_WRITE_BITS,
    MAX_WRITE_READ_REGISTERS,
    MAX_WRITE_REGISTERS,
    ModbusPoint,
    ModbusSettings,
    ModbusStats,
    ModbusWriteRefusedError,
    exception_name,
)
from .transport import Connection, LinkLostError, ProtocolViolationError, RequestTimeoutError

__all__ = ["ModbusAdapter"]

_log = logging.getLogger("apc_gateway.fieldbus.modbus")

_READ_METHOD = {
    "coil": "read_coils",
    "discrete": "read_discrete_inputs",
    "holding": "read_holding_registers",
    "input": "read_input_registers",
}
_ILLEGAL_FUNCTION = 1
_ILLEGAL_DATA_ADDRESS = 2
_PDU = MBAP.size  # the reply PDU starts after the MBAP header


class _Cache:
    """The holding block as the last function 23 request read it (after its write)."""

    __slots__ = ("conn", "registers", "time")

    def __init__(self, registers: list[int], t: float, conn: Connection) -> None:
        self.registers = registers
        self.time = t
        self.conn = conn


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
        check_names(self._reads, "reads")
        check_names(tuple(writes), "writes")
        for p in writes:
            if not p.register.writable:
                raise ValueError(f"write point {p.name}: table {p.register.table!r} is read-only")
        check_no_overlap(tuple(writes))
        self._blocks = plan_blocks(self._reads, settings.max_block, settings.max_gap)
        self._payloads: dict[int, bytes] = {}  # id(block) -> encoded read request
        self._decoders: dict[int, BlockDecoder] = {}  # id(block) -> its value decoder
        # command names in call order -> the write groups' (table, start, names)
        self._write_layouts: dict[tuple[str, ...], list[tuple[Any, int, tuple[str, ...]]]] = {}
        self.stats = ModbusStats()
        self._where = f"{settings.host}:{settings.port} (unit {settings.device_id})"
        self._unit = settings.device_id
        self._lock = asyncio.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._conn: Connection | None = None
        self._tid = 0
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
        self._write_read = settings.write_read == "fc23"
        self._wr_block = self._write_read_block()
        self._cache: _Cache | None = None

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
    def write_read_block(self) -> ReadBlock | None:
        """The holding block that function 23 requests read (None: FC23 not in use)."""
        return self._wr_block.info if self._wr_block is not None else None

    @property
    def connected(self) -> bool:
        """Whether the TCP connection is up (as far as the adapter knows)."""
        conn = self._conn
        return conn is not None and conn.usable

    # ------------------------------------------------------------------ interface
    async def connect(self) -> None:
        """Open the connection: one attempt of at most ``timeout_s``.

        Raises
        ------
        NotConnectedError
            The server refused, could not be reached or did not accept in time; the
            backoff schedule of :meth:`read` / :meth:`write` starts from now.
        """
        try:
            async with self._lock:
                self._closed = False
                if not self.connected:
                    await self._open()
        except (FieldbusError, InvalidCommandError):
            raise
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            raise self._stray("connect", exc) from None
        except Exception as exc:
            raise self._unexpected("connect", exc) from exc

    async def read(self) -> Reading:
        """Read every read point (one request per block).

        Returns
        -------
        Reading
            A value for every read point, in engineering units, with its quality.
            ``started`` is when the oldest value was read (a block taken from the last
            function 23 request: that request's time).

        Raises
        ------
        NotConnectedError
            No connection and none could be made now.
        FieldbusTimeout
            A request was not answered within ``timeout_s`` (the connection is reset).
        FieldbusError
            The connection was lost or the device answered incoherently.
        """
        try:
            return await self._read()
        except (FieldbusError, InvalidCommandError):
            raise
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            raise self._stray("read", exc) from None
        except Exception as exc:
            raise self._unexpected("read", exc) from exc

    async def write(self, commands: Mapping[str, float]) -> None:
        """Write commands (engineering units) by signal name.

        Every command is validated and encoded before anything is sent; adjacent
        signals of one table go out in one request (function 16 for registers, 5 or 15
        for coils; with ``write_read = "fc23"`` one holding group goes out last as a
        function 23 request that also reads the holding block). When the device
        refuses a request the others are still sent.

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
        try:
            await self._write(commands)
        except (FieldbusError, InvalidCommandError):
            raise
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            raise self._stray("write", exc) from None
        except Exception as exc:
            raise self._unexpected("write", exc) from exc

    async def close(self) -> None:
        """Close the connection (idempotent); a request in flight fails at once.

        :meth:`read` and :meth:`write` then raise :class:`NotConnectedError` until
        :meth:`connect` is called again.
        """
        self._closed = True
        self._discard()

    # ------------------------------------------------------------------ reading
    async def _read(self) -> Reading:
        async with self._lock:
            await self._ensure_link()
            started = self._clock()
            cache, self._cache = self._cache, None
            if cache is not None and (
                cache.conn is not self._conn
                or started - cache.time > self._settings.write_read_max_age_s
            ):
                cache = None
            values: dict[str, SignalValue] = {}
            requests = 0
            finished = started
            queue = deque(self._blocks)
            while queue:
                block = queue.popleft()
                if cache is not None and block is self._wr_block:
                    values.update(self._decoder(block).decode(cache.registers))
                    self.stats.blocks_from_write_read += 1
                    started = min(started, cache.time)
                    continue
                reply = await self._request(
                    self._read_payload(block),
                    lib.READ_FC[block.table],
                    block.start,
                    block.count,
                    f"{_READ_METHOD[block.table]}({block.start})",
                )
                requests += 1
                finished = self._clock()
                response = lib.decode_reply(reply[_PDU:])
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
                data = response.bits if is_bit_table(block.table) else response.registers
                if len(data) < block.count:  # the framing check makes this impossible
                    reason = f"read {block.label}: {len(data)} values, expected {block.count}"
                    self._drop(reason)
                    raise FieldbusError(f"Modbus {self._where}: {reason}")
                self._block_ok(block)
                values.update(self._decoder(block).decode(data))
            if requests == 0 and cache is not None:
                finished = cache.time  # every value came from the function 23 reply
            self._link.recovered()
        ordered = {p.name: values[p.name] for p in self._reads}
        return Reading(ordered, started, finished, {"requests": float(requests)})

    def _read_payload(self, block: Block) -> bytes:
        payload = self._payloads.get(id(block))
        if payload is None:
            payload = lib.read_request(lib.READ_FC[block.table], block.start, block.count)
            self._payloads[id(block)] = payload
        return payload

    def _decoder(self, block: Block) -> BlockDecoder:
        decoder = self._decoders.get(id(block))
        if decoder is None:
            decoder = BlockDecoder(block, self._settings.word_order)
            self._decoders[id(block)] = decoder
        return decoder

    def _split(self, block: Block) -> list[Block]:
        subs = split_at_gaps(block)
        i = self._blocks.index(block)
        self._blocks[i : i + 1] = subs
        self._payloads.pop(id(block), None)
        self._decoders.pop(id(block), None)
        self._wr_block = self._write_read_block()
        _log.warning(
            "Modbus %s: read %s refused with %s: the device has holes in its map; "
            "reading it as %d contiguous blocks from now on",
            self._where,
            block.label,
            exception_name(_ILLEGAL_DATA_ADDRESS),
            len(subs),
        )
        return subs

    def _block_exception(self, block: Block, code: int) -> None:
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

    def _block_ok(self, block: Block) -> None:
        if self._block_faults and self._block_faults.pop((block.table, block.start), None):
            _log.info("Modbus %s: read %s answers again", self._where, block.label)

    # ------------------------------------------------------------------ writing
    async def _write(self, commands: Mapping[str, float]) -> None:
        groups = self._plan_writes(commands)
        carrier = self._carrier(groups)
        async with self._lock:
            await self._ensure_link()
            self._cache = None
            refusals: dict[str, int] = {}
            for g in groups:
                if g is not carrier:
                    await self._write_group(g, refusals)
            if carrier is not None:
                await self._write_and_read(carrier, refusals)
            self._link.recovered()
        if refusals:
            raise ModbusWriteRefusedError(refusals)

    def _plan_writes(self, commands: Mapping[str, float]) -> list[WriteGroup]:
        """Validate and encode every command, then group them (the layout is cached)."""
        encoded: dict[str, tuple[Any, ...]] = {}
        wo = self._settings.word_order
        for name, value in commands.items():
            point = self._writes.get(name)
            if point is None:
                raise InvalidCommandError(name, "not a write signal of this adapter")
            encoded[name] = encode_command(point, value, wo)
        key = tuple(encoded)
        layout = self._write_layouts.get(key)
        if layout is None:
            max_regs = min(MAX_WRITE_REGISTERS, self._settings.max_block)
            max_bits = min(MAX_WRITE_BITS, 16 * self._settings.max_block)
            groups = group_writes(
                [(self._writes[n], p) for n, p in encoded.items()], max_regs, max_bits
            )
            layout = [(g.table, g.start, g.names) for g in groups]
            if len(self._write_layouts) < 64:
                self._write_layouts[key] = layout
        out = []
        for table, start, names in layout:
            payload: tuple[Any, ...] = ()
            for n in names:
                payload += encoded[n]
            out.append(WriteGroup(table, start, payload, names))
        return out

    def _carrier(self, groups: list[WriteGroup]) -> WriteGroup | None:
        """The holding group a function 23 request carries (the largest), or None."""
        if not self._write_read or self._wr_block is None:
            return None
        fits = [
            g for g in groups if g.table == "holding" and len(g.payload) <= MAX_WRITE_READ_REGISTERS
        ]
        return max(fits, key=lambda g: len(g.payload), default=None)

    async def _write_group(self, g: WriteGroup, refusals: dict[str, int]) -> None:
        if g.table == "holding":
            fc, count = 16, len(g.payload)
            payload, method = lib.write_registers_request(g.start, g.payload), "write_registers"
        elif len(g.payload) == 1:
            fc, count = 5, 1
            payload, method = lib.write_coil_request(g.start, g.payload[0]), "write_coil"
        else:
            fc, count = 15, len(g.payload)
            payload, method = lib.write_coils_request(g.start, g.payload), "write_coils"
        reply = await self._request(payload, fc, g.start, count, f"{method}({g.start})")
        response = lib.decode_reply(reply[_PDU:])
        if response.isError():
            self._refused(g, int(response.exception_code), refusals)

    async def _write_and_read(self, g: WriteGroup, refusals: dict[str, int]) -> None:
        """Function 23: write the group, then read the holding block, in one request."""
        block = self._wr_block
        assert block is not None
        payload = lib.read_write_request(block.start, block.count, g.start, g.payload)
        self.stats.write_reads += 1
        reply = await self._request(
            payload, 23, g.start, block.count, f"readwrite_registers({g.start})"
        )
        response = lib.decode_reply(reply[_PDU:])
        if response.isError():
            code = int(response.exception_code)
            if code == _ILLEGAL_FUNCTION or (code == _ILLEGAL_DATA_ADDRESS and block.gaps):
                # no function 23 here (or its read part hits a hole): nothing was written
                if code == _ILLEGAL_FUNCTION:
                    self._write_read = False
                    _log.warning(
                        "Modbus %s: Read/Write Multiple Registers (function 23) refused with "
                        "%s: the device does not support it; writing and reading with "
                        "separate requests from now on",
                        self._where,
                        exception_name(code),
                    )
                self.stats.exception_responses += 1
                await self._write_group(g, refusals)
                return
            self._refused(g, code, refusals)
            return
        registers = list(response.registers)
        if len(registers) < block.count:  # the framing check makes this impossible
            reason = f"readwrite {block.label}: {len(registers)} values, expected {block.count}"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}")
        assert self._conn is not None
        self._cache = _Cache(registers[: block.count], self._clock(), self._conn)

    def _refused(self, g: WriteGroup, code: int, refusals: dict[str, int]) -> None:
        self.stats.exception_responses += 1
        self.stats.last_error = f"{g.label}: {exception_name(code)}"
        refusals.update(dict.fromkeys(g.names, code))

    def _write_read_block(self) -> Block | None:
        """The largest holding block: what function 23 requests read (None: off)."""
        if not self._write_read:
            return None
        holding = [b for b in self._blocks if b.table == "holding"]
        return max(holding, key=lambda b: b.count, default=None)

    # ------------------------------------------------------------------ requests
    async def _request(self, payload: bytes, fc: int, address: int, count: int, what: str) -> bytes:
        """Send one request; return its reply frame (checked; possibly an exception).

        Any failure closes the connection and raises a FieldbusError subclass.
        """
        if self._closed:
            raise NotConnectedError(f"Modbus {self._where}: adapter closed")
        conn = self._conn
        if conn is None or not conn.usable:
            reason = self._idle_fault(conn)
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}")
        tid = self._tid = self._tid % 0xFFFF + 1
        timeout_s = self._settings.timeout_s
        loop = self._loop
        assert loop is not None
        self.stats.requests += 1
        t0 = time.perf_counter()
        fut = conn.request(
            lib.frame(payload, self._unit, tid),
            Expected(tid, self._unit, fc, address, count),
            loop.time() + timeout_s,
        )
        try:
            reply = await fut
        except RequestTimeoutError:
            if self._closed:
                raise NotConnectedError(f"Modbus {self._where}: adapter closed") from None
            self.stats.timeouts += 1
            reason = f"no reply to {what} within {timeout_s:g} s"
            self._drop(reason)
            raise FieldbusTimeout(f"Modbus {self._where}: {reason}") from None
        except ProtocolViolationError as exc:
            self.stats.protocol_errors += 1
            reason = f"{what}: {exc}"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}") from None
        except LinkLostError:
            if self._closed:
                raise NotConnectedError(f"Modbus {self._where}: adapter closed") from None
            reason = f"connection lost during {what}"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}") from None
        except asyncio.CancelledError as exc:
            conn.forget()
            if cancel_requested():
                # the caller gave up: the reply may still come, so this link is unusable
                self._discard()
                self._link.allow_now()
                raise
            self.stats.stray_cancellations += 1
            reason = f"{what} failed: stray cancellation ({type(exc).__name__})"
            self._drop(reason)
            raise FieldbusError(f"Modbus {self._where}: {reason}") from None
        self.stats.rtt_last_s = time.perf_counter() - t0
        return reply

    # ------------------------------------------------------------------ connection
    def _idle_fault(self, conn: Connection | None) -> str:
        """Why an idle connection became unusable (a refused unsolicited reply counts)."""
        if conn is not None and conn.violation:
            self.stats.protocol_errors += 1
            return conn.violation
        return "connection closed by the device"

    async def _ensure_link(self) -> None:
        if self._closed:
            raise NotConnectedError(f"Modbus {self._where}: adapter closed")
        if self.connected:
            return
        if self._conn is not None:  # the peer closed the connection while idle
            self._drop(self._idle_fault(self._conn))
        wait = self._link.wait()
        if wait > 0:
            raise NotConnectedError(
                f"Modbus {self._where}: not connected ({self.stats.last_error}); "
                f"next attempt in {wait:.3g} s"
            )
        await self._open()

    async def _open(self) -> None:
        """One connection attempt; raise NotConnectedError on failure."""
        self._discard()
        s = self._settings
        loop = self._loop = asyncio.get_running_loop()
        conn = Connection(loop)
        reason = "connection refused or host unreachable"
        try:
            async with asyncio.timeout(s.timeout_s):
                await loop.create_connection(lambda: conn, s.host, s.port)
        except TimeoutError:
            reason = f"no connection within {s.timeout_s:g} s"
        except asyncio.CancelledError as exc:
            conn.abort("connect cancelled")
            if cancel_requested():
                raise
            self.stats.stray_cancellations += 1
            reason = f"connect failed: stray cancellation ({exc!r})"
        except Exception as exc:  # OSError (refused, unreachable, unknown host), ...
            reason = f"connect failed: {exc}"
        if not conn.usable:
            conn.abort(reason)
            self.stats.connect_failures += 1
            self.stats.last_error = f"cannot connect: {reason}"
            self._link.failed_attempt(f"cannot connect: {reason}")
            raise NotConnectedError(f"Modbus {self._where}: {reason}")
        self._conn = conn
        if self._ever_connected:
            self.stats.reconnects += 1
            _log.debug("Modbus %s: connected again", self._where)
        else:
            _log.info("Modbus %s: connected", self._where)
        self._ever_connected = True

    def _discard(self) -> None:
        """Close and forget the connection; whatever it still receives is ignored."""
        conn, self._conn = self._conn, None
        self._cache = None
        if conn is not None:
            conn.close("closed by the adapter")

    def _drop(self, reason: str) -> None:
        """Give up the connection after a fault; schedule the reconnection."""
        self._discard()
        self.stats.last_error = reason
        self._link.dropped(reason)

    # ------------------------------------------------------------------ escapes
    def _stray(self, what: str, exc: BaseException) -> FieldbusError:
        self.stats.stray_cancellations += 1
        reason = f"{what} failed: stray cancellation ({type(exc).__name__})"
        self._drop(reason)
        return FieldbusError(f"Modbus {self._where}: {reason}")

    def _unexpected(self, what: str, exc: Exception) -> FieldbusError:
        reason = f"{what} failed: {exc!r}"
        self._drop(reason)
        return FieldbusError(f"Modbus {self._where}: {reason}")

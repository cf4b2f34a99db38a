"""Modbus TCP server of a plant (the only module of the emulators importing pymodbus).

Built on pymodbus 3.16's non-deprecated server data model, `SimDevice` / `SimData`
(``ModbusDeviceContext`` and ``ModbusServerContext`` log "deprecated, removed in v4"
and are converted to a `SimDevice` internally anyway). The device's ``action`` hook runs
on every access after pymodbus' own address checks and can rewrite the registers in
place or answer with an exception code, which is all a PLC needs:

- reads refresh the addressed table from the `PlantRunner` (input registers, discrete
  inputs) or from the stored writable signals (holding registers, coils), so a value is
  never older than the last plant step and writes made over OPC UA show up here;
- writes are decoded with pymodbus' own codecs (``convert_from_registers`` with
  ``DATATYPE.FLOAT32`` and big-endian word order) and validated against the signal map
  before pymodbus stores them: a write that covers only one register of a float32, or
  a bit outside a coil signal, gets ILLEGAL_DATA_ADDRESS; a value out of range, NaN or
  infinite gets ILLEGAL_DATA_VALUE and the plant keeps its old input. A multi-register
  write is all or nothing.
- Addresses that belong to no signal of the table (gaps, beyond the end, or the
  addresses of read-only signals in the holding-register table) are refused by pymodbus
  with ILLEGAL_DATA_ADDRESS before the hook runs; input registers and discrete inputs
  cannot be written by any function code.
- A request for another unit id than the configured one is answered by a catch-all
  device with GATEWAY_TARGET_DEVICE_FAILED_TO_RESPOND (0x0B), as a Modbus gateway does.

Function codes: the data function codes above (1, 2, 3, 4, 5, 6, 15, 16, 22, 23),
diagnostics (8) sub-function 0 only (Return Query Data: the echo a PLC answers) and
43 / 14 (Read Device Identification). Everything else, e.g. the other diagnostic
sub-functions (counters, restart, *force listen only*), 7, 11, 12, 17, 20, 21, 24, other
MEI types or a function code of 0x80 and up, is answered ILLEGAL_FUNCTION (exception 01)
in the server's ``trace_pdu`` hook before pymodbus executes it (pymodbus' own diagnostic
handler raised ``KeyError`` for unknown sub-functions: a logged traceback and exception
04 per request). A request that cannot be decoded (a quantity out of range, a short or
inconsistent frame) gets ILLEGAL_DATA_VALUE (03) with its own function code. (One case
is left to pymodbus: a request whose function code is above 0x80 and that has no data
byte is answered ``0x80 01`` with a warning.)

Holding mirror (``holding_mirror=True``, ``plant-emulator --holding-mirror``): the
measurements and then the applied commands are also served, read-only, as float32 in the
holding registers from the first even address after the holding signals (quadtank:
112-119 = y1, y2, v1_applied, v2_applied; drone: 120-135), with one read-only padding
register (0) between, so that the whole loop is one contiguous holding block a
Read/Write Multiple Registers request (function 23) writes and reads in one request
(``configs/quadtank-modbus-1req.toml``, ``docs/performance.md``). Writes covering them get
ILLEGAL_DATA_ADDRESS.

Communication faults: ``exception:CODE`` and ``delay:MS`` act in the hook; ``silence``
drops the decoded request in the server's ``trace_pdu`` hook so that no reply is sent
while the TCP connection stays open; ``drop`` closes every client connection.
"""

from __future__ import annotations

import asyncio
import logging
import struct
from typing import Any, cast

from pymodbus.client.mixin import ModbusClientMixin
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ModbusException
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.device import ModbusDeviceIdentification
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType as SimType
from pymodbus.simulator import SimData, SimDevice

from .plant_runner import PlantRunner
from .signal_map import WORD_ORDER, DataType, Role, Signal, SignalError, Table

__all__ = ["ModbusPlantServer", "decode_signal", "encode_signal"]

_log = logging.getLogger(__name__)

_FC_TABLE = {
    1: Table.COIL,
    5: Table.COIL,
    15: Table.COIL,
    2: Table.DISCRETE_INPUT,
    3: Table.HOLDING_REGISTER,
    6: Table.HOLDING_REGISTER,
    16: Table.HOLDING_REGISTER,
    22: Table.HOLDING_REGISTER,
    23: Table.HOLDING_REGISTER,
    4: Table.INPUT_REGISTER,
}
#: Function codes answered besides the data function codes, with their sub-functions.
_OTHER_FUNCTIONS: dict[int, frozenset[int]] = {
    8: frozenset({0}),  # diagnostics: Return Query Data (echo)
    0x2B: frozenset({0x0E}),  # encapsulated interface: Read Device Identification
}
_DATATYPE = {
    DataType.FLOAT32: ModbusClientMixin.DATATYPE.FLOAT32,
    DataType.UINT16: ModbusClientMixin.DATATYPE.UINT16,
}
_SIMTYPE = {DataType.FLOAT32: SimType.FLOAT32, DataType.UINT16: SimType.UINT16}


def encode_signal(sig: Signal, value: float | int | bool) -> list[int]:
    """Registers of one value (float32: 2 registers, high word first; uint16: 1)."""
    if sig.dtype is DataType.FLOAT32:
        return ModbusClientMixin.convert_to_registers(
            float(value), _DATATYPE[sig.dtype], word_order=WORD_ORDER
        )
    return ModbusClientMixin.convert_to_registers(
        int(value) & 0xFFFF, _DATATYPE[sig.dtype], word_order=WORD_ORDER
    )


def decode_signal(sig: Signal, registers: list[int]) -> float | int:
    """Value of one signal from its registers (the inverse of `encode_signal`)."""
    return cast(
        float | int,
        ModbusClientMixin.convert_from_registers(
            registers, _DATATYPE[sig.dtype], word_order=WORD_ORDER
        ),
    )


class _Refusal(ModbusPDU):
    """Stands in for a request the emulator does not execute: answers one exception.

    Put in place of the decoded request by the server's ``trace_pdu`` hook; pymodbus'
    request handler calls `datastore_update` and sends what it returns.
    """

    def __init__(self, request: ModbusPDU, code: int, device_id: int) -> None:
        super().__init__(transaction_id=request.transaction_id, dev_id=request.dev_id)
        self.function_code = request.function_code & 0x7F
        self._code = code
        self._device_id = device_id

    def encode(self) -> bytes:
        """Never sent (a stand-in on the receive side)."""
        return b""

    def decode(self, data: bytes) -> None:
        """Never decoded (a stand-in on the receive side)."""

    async def datastore_update(self, context: Any, device_id: int) -> ModbusPDU:
        """The exception response (GATEWAY_NO_RESPONSE for another unit id)."""
        code = self._code if device_id == self._device_id else int(ExcCodes.GATEWAY_NO_RESPONSE)
        return ExceptionResponse(self.function_code, code, device_id, self.transaction_id)


class _AnyRequest(ModbusPDU):
    """A request with a function code pymodbus has no class for: decoded, then refused.

    Without it pymodbus answers such a request with function code 0x80 (not ``fc | 0x80``)
    and logs a warning per request.
    """

    def encode(self) -> bytes:
        """Never sent."""
        return b""

    def decode(self, data: bytes) -> None:
        """Accept any payload (the request is refused whole)."""


_DECODE_ERRORS = (ModbusException, ValueError, IndexError, struct.error)


def _tolerant(cls: type[ModbusPDU]) -> type[ModbusPDU]:
    """``cls`` whose ``decode`` marks a malformed request instead of raising."""

    def decode(self: ModbusPDU, data: bytes) -> None:
        try:
            cls.decode(self, data)
            # pymodbus decodes diagnostics and MEI requests again with the class of their
            # sub-function (a class-wide table): try that one here, where it may fail
            sub = DecodePDU.pdu_sub_table.get(self.function_code, {}).get(self.sub_function_code)
            if sub is not None:
                sub[0]().decode(data)
        except _DECODE_ERRORS as exc:
            self.malformed = str(exc) or type(exc).__name__  # type: ignore[attr-defined]
            self.sub_function_code = -1  # no second decoding

    return type(f"_Tolerant{cls.__name__}", (cls,), {"decode": decode, "malformed": ""})


def _request_classes() -> list[type[ModbusPDU]]:
    """The server's request decoders: pymodbus' own made tolerant, and one per unknown code.

    Without them pymodbus answers a request it cannot decode (an unknown function code,
    a quantity out of range, a short frame) with function code 0x80 instead of
    ``fc | 0x80`` and logs a warning per request.
    """
    decoder = DecodePDU(True)
    known = {fc: pair[0] for fc, pair in decoder.pdu_table.items()}
    classes = [_tolerant(cls) for cls in known.values()]
    classes += [
        type(f"_UnknownFunction{fc}", (_AnyRequest,), {"function_code": fc})
        for fc in range(0, 0x81)  # 0 and 0x80 are no function codes: refused too
        if fc not in known
    ]
    return classes


def implemented(pdu: ModbusPDU) -> bool:
    """Whether the emulator executes this request (see the module docstring)."""
    fc = pdu.function_code
    if fc in _FC_TABLE:
        return True
    subs = _OTHER_FUNCTIONS.get(fc)
    return subs is not None and getattr(pdu, "sub_function_code", -1) in subs


class ModbusPlantServer:
    """Serve a `PlantRunner` over Modbus TCP.

    Parameters
    ----------
    runner : PlantRunner
    host : str
        Address to bind (only this one).
    port : int
        TCP port; 0 picks a free one (see `address`).
    device_id : int, optional
        Unit id the plant answers to, 1-247.
    holding_mirror : bool, optional
        Also serve the measurements and applied commands in holding registers (see the
        module notes).
    """

    def __init__(
        self,
        runner: PlantRunner,
        host: str,
        port: int,
        *,
        device_id: int = 1,
        holding_mirror: bool = False,
    ) -> None:
        if not isinstance(device_id, int) or not 1 <= device_id <= 247:
            raise ValueError(f"device_id must be an integer in 1..247, got {device_id!r}")
        self.runner = runner
        self.host = host
        self.port = port
        self.device_id = device_id
        sm = runner.signal_map
        self._tables = {t: sm.by_table(t) for t in Table}
        self.mirror: list[tuple[int, Signal]] = []
        """``(holding address, signal)`` of each mirrored value (empty: no mirror)."""
        self._pad: int | None = None
        if holding_mirror:
            end = max(s.end for s in self._tables[Table.HOLDING_REGISTER])
            base = end + (end % 2)
            self._pad = end if base > end else None
            names = [s for s in sm if s.role in (Role.MEASUREMENT, Role.APPLIED_COMMAND)]
            names.sort(key=lambda s: (s.role is Role.APPLIED_COMMAND, s.address))
            self.mirror = [(base + 2 * k, sig) for k, sig in enumerate(names)]
        self._silence_logged = False
        self._server: ModbusTcpServer | None = None
        self.refused_functions = 0
        """Requests answered ILLEGAL_FUNCTION because the emulator does not implement them."""

    # ------------------------------------------------------------------ devices
    def _devices(self) -> list[SimDevice]:
        def regs(table: Table) -> list[SimData]:
            return [
                SimData(
                    sig.address,
                    values=0.0 if sig.dtype is DataType.FLOAT32 else 0,
                    datatype=_SIMTYPE[sig.dtype],
                    readonly=table is Table.INPUT_REGISTER,
                )
                for sig in self._tables[table]
            ]

        def bits(count: int) -> list[SimData]:
            return [SimData(0, count=count, values=False, datatype=SimType.BITS)]

        holding = regs(Table.HOLDING_REGISTER)
        if self._pad is not None:
            holding.append(SimData(self._pad, values=0, datatype=SimType.UINT16, readonly=True))
        for address, _ in self.mirror:
            holding.append(SimData(address, values=0.0, datatype=SimType.FLOAT32, readonly=True))
        n_coils = max((s.end for s in self._tables[Table.COIL]), default=1)
        plant = SimDevice(
            self.device_id,
            simdata=(
                bits(n_coils),
                bits(16),  # discrete inputs: the status word, bit by bit
                holding,
                regs(Table.INPUT_REGISTER),
            ),
            action=self._action,
        )
        others = SimDevice(
            0,  # pymodbus: id 0 = every unit id not defined elsewhere
            simdata=[SimData(0, count=65536, datatype=SimType.REGISTERS)],
            action=self._unknown_unit,
        )
        return [plant, others]

    async def _unknown_unit(self, *_: Any) -> ExcCodes:
        return ExcCodes.GATEWAY_NO_RESPONSE

    # ------------------------------------------------------------------- hooks
    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        comm = self.runner.comm_faults()
        if comm.delay > 0:
            await asyncio.sleep(comm.delay)
        if comm.exception_code is not None:
            return ExcCodes(comm.exception_code)
        table = _FC_TABLE.get(function_code)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION
        try:
            if set_values is None:
                self._refresh(table, start_address, registers)
                return None
            return self._write(table, address, list(set_values))
        except Exception:  # never let pymodbus log a traceback per request
            _log.exception("Modbus request fc=%d address=%d failed", function_code, address)
            return ExcCodes.DEVICE_FAILURE

    def _refresh(self, table: Table, start: int, registers: list[int]) -> None:
        runner = self.runner
        if table is Table.DISCRETE_INPUT:
            registers[0] = runner.status_word() & 0xFFFF
            return
        if table is Table.COIL:  # bits packed 16 per register, coil 0 = bit 0
            for i in range(len(registers)):
                registers[i] = 0
            for sig in self._tables[table]:
                if runner.read(sig.name):
                    registers[sig.address // 16] |= 1 << (sig.address % 16)
            return
        for sig in self._tables[table]:
            i = sig.address - start
            registers[i : i + sig.registers] = encode_signal(sig, runner.read(sig.name))
        if table is Table.HOLDING_REGISTER:
            for address, sig in self.mirror:
                i = address - start
                if 0 <= i < len(registers):
                    registers[i : i + 2] = encode_signal(sig, runner.read(sig.name))

    def _write(self, table: Table, address: int, values: list[Any]) -> ExcCodes | None:
        end = address + len(values)
        writes: dict[str, object] = {}
        if table is Table.COIL:
            coils = {s.address: s for s in self._tables[Table.COIL]}
            for i, bit in enumerate(values):
                sig = coils.get(address + i)
                if sig is None:
                    return ExcCodes.ILLEGAL_ADDRESS
                writes[sig.name] = bool(bit)
        elif table is Table.HOLDING_REGISTER:
            for sig in self._tables[table]:
                if sig.end <= address or sig.address >= end:
                    continue
                if sig.address < address or sig.end > end:
                    _log.debug("partial write of %s refused", sig.name)
                    return ExcCodes.ILLEGAL_ADDRESS
                i = sig.address - address
                writes[sig.name] = decode_signal(sig, values[i : i + sig.registers])
        else:
            return ExcCodes.ILLEGAL_ADDRESS  # input registers / discrete inputs
        try:
            self.runner.write_many(writes)
        except SignalError as exc:
            _log.debug("Modbus write refused: %s", exc)
            return ExcCodes.ILLEGAL_VALUE
        return None

    def _trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU | None:
        if sending:
            return pdu
        comm = self.runner.comm_faults()
        if comm.silent:
            if not self._silence_logged:
                _log.info("silence fault: Modbus requests dropped without reply")
                self._silence_logged = True
            return None  # the request handler then neither executes nor answers it
        self._silence_logged = False
        malformed = getattr(pdu, "malformed", "")
        if malformed:
            self.refused_functions += 1
            _log.debug(
                "malformed request fc=%d (%s): ILLEGAL_DATA_VALUE", pdu.function_code, malformed
            )
            return _Refusal(pdu, int(ExcCodes.ILLEGAL_VALUE), self.device_id)
        if not implemented(pdu):
            self.refused_functions += 1
            _log.debug(
                "function code %d sub-function %s not implemented: ILLEGAL_FUNCTION",
                pdu.function_code,
                getattr(pdu, "sub_function_code", None),
            )
            return _Refusal(pdu, int(ExcCodes.ILLEGAL_FUNCTION), self.device_id)
        if comm.exception_code is not None and pdu.function_code not in _FC_TABLE:
            return _Refusal(pdu, comm.exception_code, self.device_id)  # like the data codes
        return pdu

    # --------------------------------------------------------------- lifecycle
    @property
    def address(self) -> tuple[str, int]:
        """The bound ``(host, port)`` (the real port when 0 was requested)."""
        if self._server is not None and self._server.transport is not None:
            sock = self._server.transport.sockets[0]  # type: ignore[attr-defined]
            host, port = sock.getsockname()[:2]
            return host, port
        return self.host, self.port

    async def start(self) -> None:
        """Bind and start serving in the background.

        Raises
        ------
        OSError
            The address cannot be bound.
        """
        identity = ModbusDeviceIdentification(
            info_name={
                "VendorName": "apc-gateway",
                "ProductCode": "plant-emulator",
                "ProductName": f"plant-emulator {self.runner.plant.name}",
                "ModelName": self.runner.plant.name,
            }
        )
        self._server = ModbusTcpServer(
            self._devices(),
            address=(self.host, self.port),
            identity=identity,
            trace_pdu=self._trace_pdu,  # type: ignore[arg-type]
            custom_pdu=_request_classes(),
        )
        try:
            await self._server.serve_forever(background=True)
        except RuntimeError as exc:
            self._server = None
            raise OSError(
                f"Modbus: cannot listen on {self.host}:{self.port} (address in use or not "
                "available)"
            ) from exc
        self.runner.add_drop_listener(self.drop_connections)
        host, port = self.address
        _log.info("Modbus TCP server on %s:%d, unit id %d", host, port, self.device_id)

    def drop_connections(self) -> None:
        """Close every client connection (the listener stays open)."""
        if self._server is None:
            return
        conns = list(self._server.active_connections.values())
        for conn in conns:
            conn.close()
        _log.info("Modbus: dropped %d client connection(s)", len(conns))

    async def stop(self) -> None:
        """Close the listener and every connection."""
        self.runner.remove_drop_listener(self.drop_connections)
        if self._server is not None:
            server, self._server = self._server, None
            await server.shutdown()
            _log.info("Modbus TCP server stopped")

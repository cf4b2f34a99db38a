"""The pymodbus binding: the one module of :mod:`apc_gateway` that imports pymodbus (3.16).

The adapter keeps pymodbus as its protocol library: requests are pymodbus PDU objects,
encoded by their own ``encode`` and framed by pymodbus' socket framer (MBAP header);
replies are decoded by the response PDU classes; values by the client mixin's
``convert_from_registers`` / ``convert_to_registers``. What it does not use is the
client's transaction layer (a task, a ``wait_for`` and log calls per request): the
connection, the timer and the framing checks are the adapter's own
(:mod:`apc_gateway.fieldbus.modbus.transport`).

A read request does not change from cycle to cycle but for its transaction id, so its PDU
is encoded once (:func:`read_request`) and only framed per request (:func:`frame`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final, cast

import pymodbus
from pymodbus.client.mixin import ModbusClientMixin
from pymodbus.framer import FramerSocket
from pymodbus.pdu import DecodePDU, ExceptionResponse, ModbusPDU
from pymodbus.pdu.bit_message import (
    ReadCoilsRequest,
    ReadCoilsResponse,
    ReadDiscreteInputsRequest,
    ReadDiscreteInputsResponse,
    WriteMultipleCoilsRequest,
    WriteMultipleCoilsResponse,
    WriteSingleCoilRequest,
    WriteSingleCoilResponse,
)
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersRequest,
    ReadHoldingRegistersResponse,
    ReadInputRegistersRequest,
    ReadInputRegistersResponse,
    ReadWriteMultipleRegistersRequest,
    ReadWriteMultipleRegistersResponse,
    WriteMultipleRegistersRequest,
    WriteMultipleRegistersResponse,
)

__all__ = [
    "DATATYPES",
    "READ_FC",
    "ModbusPDU",
    "decode_reply",
    "frame",
    "from_registers",
    "read_request",
    "read_write_request",
    "to_registers",
    "write_coil_request",
    "write_coils_request",
    "write_registers_request",
]

if not callable(getattr(ModbusPDU, "encode", None)):  # 3.16.3 renamed it x_encode
    raise ImportError(
        f"pymodbus {pymodbus.__version__} is not supported: apc-gateway is validated against "
        "pymodbus 3.16.1 (pip install 'pymodbus==3.16.1')"
    )

_DATATYPE = ModbusClientMixin.DATATYPE
DATATYPES: Final = {
    "float32": _DATATYPE.FLOAT32,
    "int16": _DATATYPE.INT16,
    "uint16": _DATATYPE.UINT16,
    "int32": _DATATYPE.INT32,
    "uint32": _DATATYPE.UINT32,
}
"""Register data types of a loop file -> pymodbus' ``DATATYPE``."""

READ_FC: Final = {"coil": 1, "discrete": 2, "holding": 3, "input": 4}
"""Read function code of each table."""

_READ_REQUEST: Final[dict[int, type[ModbusPDU]]] = {
    1: ReadCoilsRequest,
    2: ReadDiscreteInputsRequest,
    3: ReadHoldingRegistersRequest,
    4: ReadInputRegistersRequest,
}
_RESPONSE: Final[dict[int, type[ModbusPDU]]] = {
    1: ReadCoilsResponse,
    2: ReadDiscreteInputsResponse,
    3: ReadHoldingRegistersResponse,
    4: ReadInputRegistersResponse,
    5: WriteSingleCoilResponse,
    15: WriteMultipleCoilsResponse,
    16: WriteMultipleRegistersResponse,
    23: ReadWriteMultipleRegistersResponse,
}

_FRAMER: Final = FramerSocket(DecodePDU(False))


def _payload(pdu: ModbusPDU) -> bytes:
    """Function code and data of a request (what the framer puts after the MBAP header)."""
    return pdu.function_code.to_bytes(1, "big") + pdu.encode()


def read_request(fc: int, address: int, count: int) -> bytes:
    """PDU of a read request (function 1-4), without the MBAP header.

    Raises
    ------
    ValueError
        Address or count out of the protocol's range (pymodbus' own checks).
    """
    return _payload(_READ_REQUEST[fc](address=address, count=count))


def write_registers_request(address: int, registers: Sequence[int]) -> bytes:
    """PDU of a Write Multiple Registers request (function 16)."""
    return _payload(WriteMultipleRegistersRequest(address=address, registers=list(registers)))


def write_coil_request(address: int, value: bool) -> bytes:
    """PDU of a Write Single Coil request (function 5)."""
    return _payload(WriteSingleCoilRequest(address=address, bits=[value]))


def write_coils_request(address: int, bits: Sequence[bool]) -> bytes:
    """PDU of a Write Multiple Coils request (function 15)."""
    return _payload(WriteMultipleCoilsRequest(address=address, bits=list(bits)))


def read_write_request(
    read_address: int, read_count: int, write_address: int, registers: Sequence[int]
) -> bytes:
    """PDU of a Read/Write Multiple Registers request (function 23: the write goes first)."""
    return _payload(
        ReadWriteMultipleRegistersRequest(
            read_address=read_address,
            read_count=read_count,
            write_address=write_address,
            write_registers=list(registers),
        )
    )


def frame(payload: bytes, device_id: int, tid: int) -> bytes:
    """The MBAP frame of a request PDU (pymodbus' socket framer)."""
    return _FRAMER.encode(payload, device_id, tid)


def decode_reply(pdu: bytes) -> ModbusPDU:
    """Decode a reply PDU (function code first) whose framing was checked already.

    Returns
    -------
    ModbusPDU
        The response object; an exception response has ``isError()`` true and its
        ``exception_code``.

    Raises
    ------
    KeyError
        A function code the adapter never asks for (the framing check refuses it first).
    """
    fc = pdu[0]
    if fc & 0x80:
        response: ModbusPDU = ExceptionResponse(fc & 0x7F)
    else:
        response = _RESPONSE[fc]()
    response.decode(pdu[1:])
    return response


def from_registers(registers: Sequence[int], datatype: str, word_order: str) -> float:
    """One value from its registers (pymodbus' ``convert_from_registers``)."""
    value = ModbusClientMixin.convert_from_registers(
        registers, DATATYPES[datatype], word_order=cast(Any, word_order)
    )
    return float(cast(float, value))


def to_registers(value: float | int, datatype: str, word_order: str) -> list[int]:
    """The registers of one value (pymodbus' ``convert_to_registers``)."""
    return ModbusClientMixin.convert_to_registers(
        value, DATATYPES[datatype], word_order=cast(Any, word_order)
    )

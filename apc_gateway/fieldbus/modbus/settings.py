"""Settings, points, counters and errors of the Modbus adapter (no I/O here)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from apc_gateway.config.models import ModbusPlant, Register

from ..base import WriteRefusedError

__all__ = [
    "MAX_READ_BITS",
    "MAX_READ_REGISTERS",
    "MAX_WRITE_BITS",
    "MAX_WRITE_READ_REGISTERS",
    "MAX_WRITE_REGISTERS",
    "ModbusPoint",
    "ModbusSettings",
    "ModbusStats",
    "ModbusWriteRefusedError",
    "Table",
    "WordOrder",
    "WriteRead",
    "exception_name",
]

Table = Literal["holding", "input", "coil", "discrete"]
WordOrder = Literal["big", "little"]
WriteRead = Literal["off", "fc23"]

#: Protocol limits per request (Modbus Application Protocol v1.1b3).
MAX_READ_REGISTERS = 125
MAX_READ_BITS = 2000
MAX_WRITE_REGISTERS = 123
MAX_WRITE_BITS = 1968
MAX_WRITE_READ_REGISTERS = 121  # the write part of function 23 (its read part: 125)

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
    write_read : {"off", "fc23"}
        ``"fc23"``: a write that includes holding registers also reads the holding
        register block in the same Read/Write Multiple Registers request (function 23,
        the write first), and the next :meth:`~ModbusAdapter.read` takes that block from
        it instead of asking again (see ``docs/performance.md``). ``"off"``: one request
        per block and per write group.
    write_read_max_age_s : float
        How old (s, by the adapter's clock) a block read by function 23 may be when the
        next read takes it; older, it is read again. About one and a half periods.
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
    write_read: WriteRead = "off"
    write_read_max_age_s: float = 1.5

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
        if not 1 <= self.max_block <= MAX_READ_REGISTERS:
            raise ValueError(f"max_block must be in 1..125, got {self.max_block}")
        if self.max_gap < 0:
            raise ValueError(f"max_gap must be >= 0, got {self.max_gap}")
        if self.write_read not in ("off", "fc23"):
            raise ValueError(f"write_read must be 'off' or 'fc23', got {self.write_read!r}")
        age = self.write_read_max_age_s
        if not (math.isfinite(age) and age > 0):
            raise ValueError(f"write_read_max_age_s must be a positive number, got {age}")

    @classmethod
    def from_config(
        cls, plant: ModbusPlant, *, max_gap: int = 4, wall_period_s: float = 1.0
    ) -> ModbusSettings:
        """Settings of the ``[plant]`` section of a loop file.

        Parameters
        ----------
        plant : ModbusPlant
        max_gap : int, optional
            See the class attributes (not part of the loop file yet).
        wall_period_s : float, optional
            The loop's wall period (s): a block read by function 23 serves the next
            read for at most 1.5 periods.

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
            write_read=plant.write_read,
            write_read_max_age_s=1.5 * wall_period_s,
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
    write_reads : int
        Read/Write Multiple Registers requests (function 23) sent.
    blocks_from_write_read : int
        Read blocks taken from the reply of the previous function 23 request.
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
    write_reads: int = 0
    blocks_from_write_read: int = 0

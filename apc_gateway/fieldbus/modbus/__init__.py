"""Modbus TCP client adapter (pymodbus 3.16 PDUs over the adapter's own connection).

:class:`ModbusAdapter` implements :class:`~apc_gateway.fieldbus.base.FieldbusAdapter`.
Its rooms: :mod:`.lib` (the one module importing pymodbus: PDU classes, the socket
framer, the value converters), :mod:`.transport` (one TCP connection, one outstanding
transaction, one timer per request), :mod:`.framing` (the reply check),
:mod:`.plan` (read blocks, write groups), :mod:`.codec` (values), :mod:`.settings`
and :mod:`.adapter`. What the adapter adds to the library:

Block reads
    The read points are grouped per table into blocks of at most ``max_block``
    registers (``16 * max_block``, at most 2000, bits for coils and discrete inputs),
    merging points separated by gaps of at most ``max_gap`` registers. One request per
    block per cycle. A device that refuses a gap with ILLEGAL_DATA_ADDRESS (exception 2)
    makes the adapter split that block at its gaps, at once and for good (logged once).
Codecs
    Values are decoded and encoded with pymodbus' ``convert_from_registers`` /
    ``convert_to_registers``; ``engineering = raw * scale + offset``. Commands are
    validated (finite, integer types rounded half away from zero and range-checked)
    before any byte goes out.
Quality
    A read block answered with a Modbus exception response makes each of its signals
    BAD (``"exception 4 (SLAVE_DEVICE_FAILURE)"``) and the cycle still returns a
    :class:`~apc_gateway.fieldbus.base.Reading`; a non-finite float is BAD. A timeout
    or a lost connection raises instead (no partial reading).
Timeouts and transaction ids
    Every request is bounded by ``timeout_s`` (one timer handle). After any timeout,
    protocol error or cancellation the connection is closed and the next request goes
    out on a new TCP connection, so a late reply can never be taken as the answer of a
    later request. Only a genuine cancellation of the calling task
    (``Task.cancelling() > 0``) leaves the adapter as a cancellation; any other
    exception becomes a ``FieldbusError``.
Reply framing
    Every received byte is checked before pymodbus parses it
    (:func:`~apc_gateway.fieldbus.modbus.framing.screen_reply`): protocol id 0, an MBAP
    length of 2..254, the transaction id and unit id of the request in flight, its
    function code (or the exception code of it), a byte count that matches both the
    data and the quantity asked for, the echo of a write, no bytes beyond the reply and
    none while nothing is asked. A reply that fails is a protocol error at once
    (:class:`~apc_gateway.fieldbus.base.FieldbusError`, the connection is reset), not a
    timeout later; pymodbus never sees it. Stale replies (an earlier transaction id)
    count as protocol errors: after a timeout the adapter reconnects, so a conforming
    device never sends one.
Reconnection
    ``connect()`` makes one attempt; ``read()`` and ``write()`` on a dead link make one
    attempt when the backoff interval has elapsed (exponential from
    ``reconnect_initial_s`` to ``reconnect_max_s``, reset after a successful request)
    and otherwise raise :class:`~apc_gateway.fieldbus.base.NotConnectedError` at once.
    The first attempt after the end of a healthy period is immediate. A connection
    closed by the peer is noticed at once, also in the middle of a request.
One request in flight
    ``read()`` and ``write()`` are serialised by an :class:`asyncio.Lock`.
Write and read in one request (``write_read = "fc23"``)
    A write that includes holding registers sends its largest holding group last, as
    a Read/Write Multiple Registers request (function 23) that also reads the holding
    block; the next ``read()`` takes that block from it (if it came over the same
    connection, at most ``write_read_max_age_s`` ago) instead of asking again. A device
    that answers function 23 with ILLEGAL_FUNCTION gets separate requests from then on
    (logged once). See ``docs/performance.md``.
Logging on the edge
    ERROR once when communication fails, DEBUG for each further failed attempt while
    it stays down, INFO once on recovery with the time it was down; per-block exception
    responses are logged (WARNING) when they start or change and (INFO) when they end.
    Nothing is logged per request.
"""

from ..base import InvalidCommandError
from .adapter import ModbusAdapter
from .plan import ReadBlock
from .settings import (
    ModbusPoint,
    ModbusSettings,
    ModbusStats,
    ModbusWriteRefusedError,
    exception_name,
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

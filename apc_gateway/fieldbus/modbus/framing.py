"""The framing check of a Modbus TCP reply, before anything parses it (pure).

:func:`screen_reply` looks at the receive buffer of the request in flight: protocol id
0, an MBAP length of 2..254, the transaction id and unit id of the request, its function
code (or the exception code of it), a byte count that matches both the data and the
quantity asked for, the echo of a write, no bytes beyond the reply and none while
nothing is asked. A reply that fails is a protocol error at once, not a timeout later.
"""

from __future__ import annotations

import struct

__all__ = ["MBAP", "Expected", "reply_length", "screen_reply"]


class Expected:
    """The request in flight, as the reply must match it (a plain slotted record)."""

    __slots__ = ("address", "count", "fc", "tid", "unit")

    def __init__(self, tid: int, unit: int, fc: int, address: int, count: int) -> None:
        self.tid = tid
        self.unit = unit
        self.fc = fc
        self.address = address
        self.count = count  # values read (function 23: registers read), or written (15, 16)

    def __repr__(self) -> str:
        return (
            f"Expected(tid={self.tid}, unit={self.unit}, fc={self.fc}, "
            f"address={self.address}, count={self.count})"
        )


MBAP = struct.Struct(">HHHB")
"""MBAP header: transaction id, protocol id, length, unit id."""
_MAX_MBAP_LENGTH = 254  # unit id + a PDU of at most 253 bytes


def screen_reply(data: bytes | memoryview, expected: Expected | None) -> str | None:
    """Why ``data`` (the receive buffer) cannot be the reply to ``expected``, or None.

    None also for a reply that is still incomplete but plausible so far.
    """
    if not data:
        return None
    if expected is None:
        return f"{len(data)} bytes from the device while no request was pending"
    if len(data) >= 4 and data[2:4] != b"\0\0":
        return f"reply with protocol id {int.from_bytes(data[2:4], 'big')}, not 0 (Modbus)"
    if len(data) < MBAP.size:
        return None
    tid, _, length, unit = MBAP.unpack_from(data)
    if not 2 <= length <= _MAX_MBAP_LENGTH:
        return f"reply with MBAP length {length} (2..{_MAX_MBAP_LENGTH})"
    if tid != expected.tid:
        return (
            f"reply with transaction id {tid}, expected {expected.tid} (a stale or foreign reply)"
        )
    if unit != expected.unit:
        return f"reply from unit id {unit}, expected {expected.unit}"
    pdu = data[MBAP.size : MBAP.size + length - 1]
    fc = pdu[0] if pdu else None
    if fc is not None and fc not in (expected.fc, expected.fc | 0x80):
        return f"reply with function code {fc}, expected {expected.fc}"
    if len(data) < 6 + length:
        return None  # the rest is on its way
    if len(data) > 6 + length:
        return f"{len(data) - 6 - length} bytes after the reply"
    if fc == expected.fc | 0x80:
        return None if len(pdu) == 2 else f"exception reply of {len(pdu)} bytes, expected 2"
    if expected.fc in (1, 2, 3, 4, 23):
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


def reply_length(data: bytes | bytearray | memoryview) -> int:
    """Bytes of the whole frame that starts ``data`` (0 while its header is incomplete)."""
    if len(data) < 6:
        return 0
    return 6 + ((data[4] << 8) | data[5])

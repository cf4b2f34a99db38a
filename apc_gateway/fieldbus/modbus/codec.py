"""Values <-> registers: ``engineering = raw * scale + offset``, pymodbus' converters.

Decoding gives every signal of a block a :class:`~apc_gateway.fieldbus.base.SignalValue`
(a non-finite value is BAD); encoding validates a command (finite, integer types rounded
half away from zero and range-checked) before any byte goes out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from ..base import InvalidCommandError, Quality, SignalValue, round_half_away
from . import lib
from .plan import Block, is_bit_table
from .settings import ModbusPoint, WordOrder

__all__ = ["FLOAT32_MAX", "INT_RANGES", "decode_block", "encode_command"]

FLOAT32_MAX = 3.4028234663852886e38
"""Largest finite float32."""

INT_RANGES = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}
"""Raw range of each integer register type."""


def decode_block(
    block: Block, data: Sequence[Any], word_order: WordOrder
) -> dict[str, SignalValue]:
    """The engineering values of a block's signals from its registers (bits).

    Parameters
    ----------
    block : Block
    data : sequence of int or bool
        The registers (bits) read, at least ``block.count``.
    word_order : {"big", "little"}
        Default word order of 32-bit values (a register's own ``word_order`` wins).

    Returns
    -------
    dict
        Signal name -> value, BAD for a non-finite one.
    """
    bits = is_bit_table(block.table)
    out: dict[str, SignalValue] = {}
    for m in block.members:
        r = m.point.register
        if bits:
            raw = 1.0 if data[m.offset] else 0.0
        else:
            regs = data[m.offset : m.offset + m.width]
            try:
                raw = lib.from_registers(regs, r.type, r.word_order or word_order)
            except Exception as exc:  # defensive: sizes are right by construction
                out[m.point.name] = SignalValue(math.nan, Quality.BAD, f"cannot decode: {exc}")
                continue
        value = raw * r.scale + r.offset
        if math.isfinite(value):
            out[m.point.name] = SignalValue(value)
        else:
            out[m.point.name] = SignalValue(math.nan, Quality.BAD, f"not a finite number ({raw!r})")
    return out


def encode_command(point: ModbusPoint, value: float, word_order: WordOrder) -> tuple[Any, ...]:
    """The registers (or the one bit) of a command in engineering units.

    Raises
    ------
    InvalidCommandError
        Not a number, not finite, or out of the range of its register type.
    """
    name = point.name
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
        return (raw == 1.0,)
    wo = r.word_order or word_order
    if r.type == "float32":
        if not abs(raw) <= FLOAT32_MAX:
            raise InvalidCommandError(name, f"{v!r} does not fit a float32")
        return tuple(lib.to_registers(raw, "float32", wo))
    lo, hi = INT_RANGES[r.type]
    if not math.isfinite(raw):
        raise InvalidCommandError(name, f"{v!r} does not fit {r.type}")
    n = round_half_away(raw)
    if not lo <= n <= hi:
        raise InvalidCommandError(name, f"{v!r} (raw {n}) does not fit {r.type} [{lo}, {hi}]")
    return tuple(lib.to_registers(n, r.type, wo))

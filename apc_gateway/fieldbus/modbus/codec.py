"""Values <-> registers: ``engineering = raw * scale + offset``, pymodbus' converters.

Decoding gives every signal of a block a :class:`~apc_gateway.fieldbus.base.SignalValue`
(a non-finite value is BAD); encoding validates a command (finite, integer types rounded
half away from zero and range-checked) before any byte goes out.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Any

from ..base import InvalidCommandError, Quality, SignalValue, round_half_away
from . import lib
from .plan import Block, is_bit_table
from .settings import ModbusPoint, WordOrder

__all__ = ["FLOAT32_MAX", "INT_RANGES", "BlockDecoder", "decode_block", "encode_command"]

FLOAT32_MAX = 3.4028234663852886e38
"""Largest finite float32."""

INT_RANGES = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}
"""Raw range of each integer register type."""


_CODE = {"float32": "f", "int16": "h", "uint16": "H", "int32": "i", "uint32": "I"}
_WORDS = struct.Struct(">HH")
_ENCODER = {t: struct.Struct(">" + c) for t, c in _CODE.items()}


class BlockDecoder:
    """Decode one block's signals from its registers with one precompiled ``struct``.

    The registers are packed big-endian (the words of a little-word-order value swapped
    first) and unpacked with one format that has a code per signal and pad bytes for
    the gaps: what pymodbus' ``convert_from_registers`` does value by value (a test
    pins the two to each other for every type and word order).

    Parameters
    ----------
    block : Block
    word_order : {"big", "little"}
        Default word order of 32-bit values (a register's own ``word_order`` wins).
    """

    def __init__(self, block: Block, word_order: WordOrder) -> None:
        self.block = block
        self.bits = is_bit_table(block.table)
        self._members = [
            (m.point.name, m.offset, m.point.register.scale, m.point.register.offset)
            for m in block.members
        ]
        self._pack = struct.Struct(f">{block.count}H")
        perm = list(range(block.count))
        fmt = ">"
        at = 0
        for m in sorted(block.members, key=lambda m: m.offset):
            r = m.point.register
            if self.bits or m.offset < at:  # bits, or overlapping reads: value by value
                fmt = ""
                break
            fmt += "x" * (2 * (m.offset - at)) + _CODE[r.type]
            if m.width == 2 and (r.word_order or word_order) == "little":
                perm[m.offset], perm[m.offset + 1] = m.offset + 1, m.offset
            at = m.offset + m.width
        self._perm = None if perm == list(range(block.count)) else perm
        self._unpack = struct.Struct(fmt + "x" * (2 * (block.count - at))) if fmt else None
        self._order = [m.point.name for m in sorted(block.members, key=lambda m: m.offset)]
        self._word_order = word_order

    def decode(self, data: Sequence[Any]) -> dict[str, SignalValue]:
        """Signal name -> engineering value (BAD when not finite) from the block's data.

        Parameters
        ----------
        data : sequence of int or bool
            The registers (bits) read, at least ``block.count``.
        """
        if self._unpack is None:
            return decode_block(self.block, data, self._word_order)
        regs = data if self._perm is None else [data[i] for i in self._perm]
        raws = dict(
            zip(
                self._order,
                self._unpack.unpack(self._pack.pack(*regs[: self.block.count])),
                strict=True,
            )
        )
        out: dict[str, SignalValue] = {}
        for name, _, scale, offset in self._members:
            raw = raws[name]
            value = raw * scale + offset
            if value - value == 0:  # finite (NaN and inf give NaN here)
                out[name] = SignalValue(value)
            else:
                out[name] = SignalValue(
                    math.nan, Quality.BAD, f"not a finite number ({float(raw)!r})"
                )
        return out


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
        return _words(_ENCODER["float32"].pack(raw), wo)
    lo, hi = INT_RANGES[r.type]
    if not math.isfinite(raw):
        raise InvalidCommandError(name, f"{v!r} does not fit {r.type}")
    n = round_half_away(raw)
    if not lo <= n <= hi:
        raise InvalidCommandError(name, f"{v!r} (raw {n}) does not fit {r.type} [{lo}, {hi}]")
    return _words(_ENCODER[r.type].pack(n), wo)


def _words(data: bytes, word_order: WordOrder) -> tuple[int, ...]:
    """The 16-bit registers of a big-endian value; 32-bit ones swapped for little."""
    if len(data) == 2:
        return ((data[0] << 8) | data[1],)
    hi, lo = _WORDS.unpack(data)
    return (lo, hi) if word_order == "little" else (hi, lo)

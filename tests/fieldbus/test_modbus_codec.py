"""The adapter's precompiled value codecs are pymodbus' converters, value for value."""

from __future__ import annotations

import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from apc_gateway.config.models import Register
from apc_gateway.fieldbus import InvalidCommandError, Quality
from apc_gateway.fieldbus.modbus import ModbusPoint, lib
from apc_gateway.fieldbus.modbus.codec import BlockDecoder, decode_block, encode_command
from apc_gateway.fieldbus.modbus.plan import plan_blocks

TYPES = ("float32", "int16", "uint16", "int32", "uint32")
WIDTH = {"float32": 2, "int16": 1, "uint16": 1, "int32": 2, "uint32": 2}

layouts = st.lists(
    st.tuples(
        st.sampled_from(TYPES),
        st.sampled_from([None, "big", "little"]),
        st.integers(0, 2),  # gap before the point
        st.sampled_from([1.0, 0.1, -2.5]),
        st.sampled_from([0.0, 3.0]),
    ),
    min_size=1,
    max_size=8,
)


def _points(layout: list[tuple[str, str | None, int, float, float]]) -> list[ModbusPoint]:
    points, address = [], 100
    for k, (typ, wo, gap, scale, offset) in enumerate(layout):
        address += gap
        reg = Register(
            table="holding", address=address, type=typ, word_order=wo, scale=scale, offset=offset
        )
        points.append(ModbusPoint(f"p{k}", reg))
        address += WIDTH[typ]
    return points


def _same(a, b) -> bool:
    if a.quality is Quality.GOOD and b.quality is Quality.GOOD:
        return a.value == b.value
    return a.quality == b.quality and math.isnan(a.value) and math.isnan(b.value)


@settings(max_examples=300, deadline=None)
@given(layouts, st.sampled_from(["big", "little"]), st.data())
def test_block_decoder_decodes_what_pymodbus_decodes(layout, default, data) -> None:
    points = _points(layout)
    for block in plan_blocks(points, 120, 4):
        regs = data.draw(
            st.lists(st.integers(0, 0xFFFF), min_size=block.count, max_size=block.count)
        )
        fast = BlockDecoder(block, default).decode(regs)
        slow = decode_block(block, regs, default)  # value by value, pymodbus' converter
        assert fast.keys() == slow.keys()
        for name in fast:
            assert _same(fast[name], slow[name]), (name, fast[name], slow[name])


def test_non_finite_floats_are_bad_in_both_decoders() -> None:
    points = _points([("float32", None, 0, 1.0, 0.0), ("float32", "little", 0, 1.0, 0.0)])
    (block,) = plan_blocks(points, 120, 4)
    nan = list(struct.unpack(">HH", struct.pack(">f", math.nan)))
    inf = list(struct.unpack(">HH", struct.pack(">f", math.inf)))
    regs = nan + inf[::-1]
    for decoded in (BlockDecoder(block, "big").decode(regs), decode_block(block, regs, "big")):
        assert {v.quality for v in decoded.values()} == {Quality.BAD}
        assert decoded["p0"].detail == "not a finite number (nan)"
        assert decoded["p1"].detail == "not a finite number (inf)"


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from(TYPES),
    st.sampled_from(["big", "little"]),
    st.floats(-5e9, 5e9, allow_nan=False, allow_infinity=False),
)
def test_encode_command_writes_what_pymodbus_encodes(typ, wo, value) -> None:
    point = ModbusPoint("w", Register(table="holding", address=0, type=typ))
    try:
        words = encode_command(point, value, wo)
    except InvalidCommandError:
        return  # out of the type's range: refused before pymodbus would see it
    if typ == "float32":
        expected = lib.to_registers(value, typ, wo)
    else:
        n = math.floor(abs(value) + 0.5) * (-1 if value < 0 else 1)
        expected = lib.to_registers(n, typ, wo)
    assert list(words) == expected

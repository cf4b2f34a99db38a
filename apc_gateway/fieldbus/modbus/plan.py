"""Which requests a cycle makes: read blocks and write groups (pure, no I/O).

The read points are grouped per table into blocks of at most ``max_block`` registers
(``16 * max_block``, at most 2000, bits for coils and discrete inputs), merging points
separated by gaps of at most ``max_gap`` registers (``16 * max_gap`` bits). Adjacent
write points of one table form one write group (one request).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .settings import MAX_READ_BITS, ModbusPoint, Table

__all__ = [
    "TABLE_ORDER",
    "Block",
    "Member",
    "ReadBlock",
    "WriteGroup",
    "check_names",
    "check_no_overlap",
    "group_writes",
    "is_bit_table",
    "plan_blocks",
    "split_at_gaps",
]

TABLE_ORDER: tuple[Table, ...] = ("coil", "discrete", "holding", "input")
"""Order in which a cycle's blocks are read and its writes are sent."""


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
class Member:
    """A point inside a block: its offset from the block start and width (registers/bits)."""

    point: ModbusPoint
    offset: int
    width: int


@dataclass(frozen=True)
class Block:
    """One read request: table, first address, count, the points decoded from it.

    ``gaps``: whether the block spans unused addresses (a device may refuse those).
    """

    table: Table
    start: int
    count: int
    members: tuple[Member, ...]
    gaps: bool

    @property
    def info(self) -> ReadBlock:
        """The public description of the block."""
        names = tuple(m.point.name for m in self.members)
        return ReadBlock(self.table, self.start, self.count, names)

    @property
    def label(self) -> str:
        """``"holding 100..110"``: for messages."""
        return f"{self.table} {self.start}..{self.start + self.count - 1}"


@dataclass(frozen=True)
class WriteGroup:
    """One write request: adjacent points of one table, their encoded payload."""

    table: Table
    start: int
    payload: tuple[Any, ...]  # registers (int) or bits (bool)
    names: tuple[str, ...]

    @property
    def label(self) -> str:
        """``"write holding 100..105"``: for messages."""
        return f"write {self.table} {self.start}..{self.start + len(self.payload) - 1}"


def is_bit_table(table: str) -> bool:
    """Coils and discrete inputs are bits; the other tables 16-bit registers."""
    return table in ("coil", "discrete")


def plan_blocks(points: Sequence[ModbusPoint], max_block: int, max_gap: int) -> list[Block]:
    """Group read points into blocks: per table, by address, greedily.

    A point joins the open block when the gap before it is at most ``max_gap``
    registers (``16 * max_gap`` bits) and the block then still spans at most
    ``max_block`` registers (``16 * max_block`` bits, at most 2000).
    """
    blocks: list[Block] = []
    for table in TABLE_ORDER:
        pts = sorted(
            (p for p in points if p.register.table == table),
            key=lambda p: (p.register.address, -p.register.width),
        )
        bits = is_bit_table(table)
        limit = min(MAX_READ_BITS, 16 * max_block) if bits else max_block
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
            block = _sub_block(table, [Member(p, 0, p.register.width) for p in members])
            blocks.append(Block(table, block.start, block.count, block.members, gaps))
    return blocks


def split_at_gaps(block: Block) -> list[Block]:
    """The contiguous sub-blocks of a block (for devices that refuse gap addresses)."""
    out: list[Block] = []
    group: list[Member] = []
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


def _sub_block(table: Table, members: list[Member]) -> Block:
    start = min(m.point.register.address for m in members)
    end = max(m.point.register.address + m.width for m in members)
    return Block(
        table,
        start,
        end - start,
        tuple(Member(m.point, m.point.register.address - start, m.width) for m in members),
        False,
    )


def group_writes(
    encoded: Sequence[tuple[ModbusPoint, tuple[Any, ...]]], max_registers: int, max_bits: int
) -> list[WriteGroup]:
    """Merge encoded commands into write groups: adjacent addresses of one table.

    Parameters
    ----------
    encoded : sequence of (point, payload)
        Each command's point and its registers (or its one bit).
    max_registers, max_bits : int
        Largest group of registers / bits (one request each).

    Returns
    -------
    list of WriteGroup
        In table order, then by address.
    """
    ordered = sorted(
        encoded, key=lambda e: (TABLE_ORDER.index(e[0].register.table), e[0].register.address)
    )
    groups: list[WriteGroup] = []
    for point, payload in ordered:
        r = point.register
        if groups:
            g = groups[-1]
            limit = max_bits if is_bit_table(r.table) else max_registers
            if (
                g.table == r.table
                and g.start + len(g.payload) == r.address
                and len(g.payload) + len(payload) <= limit
            ):
                groups[-1] = WriteGroup(
                    g.table, g.start, g.payload + payload, (*g.names, point.name)
                )
                continue
        groups.append(WriteGroup(r.table, r.address, payload, (point.name,)))
    return groups


def check_names(points: Sequence[ModbusPoint], what: str) -> None:
    """Refuse empty and duplicate signal names.

    Raises
    ------
    ValueError
    """
    seen: set[str] = set()
    for p in points:
        if not p.name:
            raise ValueError(f"{what}: a point has an empty name")
        if p.name in seen:
            raise ValueError(f"{what}: signal {p.name!r} appears twice")
        seen.add(p.name)


def check_no_overlap(points: Sequence[ModbusPoint]) -> None:
    """Refuse write points that share an address.

    Raises
    ------
    ValueError
    """
    spans = sorted(
        (p.register.table, p.register.address, p.register.address + p.register.width, p.name)
        for p in points
    )
    for a, b in itertools.pairwise(spans):
        if a[0] == b[0] and b[1] < a[2]:
            raise ValueError(f"write points {a[3]} and {b[3]} overlap ({a[0]} address {b[1]})")

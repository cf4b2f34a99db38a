"""Typed I/O of the OPC UA adapter: node ids, the per-session node table, value codecs.

Node ids
    ``ns=N;s=...`` (literal namespace index), ``nsu=URI;s=...`` (namespace URI, resolved
    from the server's NamespaceArray at every connect) or ``s=...`` with no namespace
    part: in ``plant.namespace_uri`` when that is set (resolved at connect, never assumed
    to be 2), else namespace 0. Identifiers ``i=``, ``s=``, ``g=``, ``b=``. Syntax is
    checked when the adapter is built; existence at connect.
One request per direction per cycle
    At connect the DataType (and, for write nodes, the value and UserAccessLevel) of every
    node is read once, in one Read (:func:`prepare`); write nodes get the built-in type of
    their variable (``Double``, ``Float``, ``UInt16``, ``Boolean``, ...).
Quality (:func:`decode`)
    Good -> GOOD, Uncertain -> UNCERTAIN (value kept), Bad -> BAD (NaN), the status name
    (e.g. ``BadDeviceFailure``) in ``detail``. A value that is not a finite number is BAD.
Writes (:func:`encode`)
    Finite, integers rounded half away from zero and range-checked for their type, 0 or
    1 for Boolean; anything else is an :class:`~.errors.OpcUaCommandError`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import urllib.parse
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from apc_gateway.config.models import OpcUaPlant

from ..base import FieldbusError, FieldbusTimeout, Quality, SignalValue, round_half_away
from .errors import OpcUaCommandError, OpcUaNodeError, Refuser
from .lib import Client, status_name, ua

__all__ = [
    "NodeRef",
    "OpcUaPoint",
    "Session",
    "check_names",
    "decode",
    "encode",
    "parse_node",
    "prepare",
    "variant_type",
]

_log = logging.getLogger("apc_gateway.fieldbus.opcua")

_VT = ua.VariantType
_INT_RANGES: dict[ua.VariantType, tuple[int, int]] = {
    _VT.SByte: (-(2**7), 2**7 - 1),
    _VT.Byte: (0, 2**8 - 1),
    _VT.Int16: (-(2**15), 2**15 - 1),
    _VT.UInt16: (0, 2**16 - 1),
    _VT.Int32: (-(2**31), 2**31 - 1),
    _VT.UInt32: (0, 2**32 - 1),
    _VT.Int64: (-(2**63), 2**63 - 1),
    _VT.UInt64: (0, 2**64 - 1),
}
WRITABLE_TYPES = frozenset({_VT.Boolean, _VT.Float, _VT.Double, *_INT_RANGES})
FLOAT32_MAX = 3.4028234663852886e38
NODE_RE = re.compile(r"^(?:ns=(?P<ns>\d+);|nsu=(?P<nsu>[^;]+);)?(?P<id>[isgb]=.+)$", re.DOTALL)


@dataclass(frozen=True)
class OpcUaPoint:
    """One signal at one OPC UA variable node.

    Attributes
    ----------
    name : str
        Signal name (unique among the adapter's reads, and among its writes).
    node_id : str
        ``ns=N;s=...``, ``nsu=URI;s=...`` or ``s=...`` (see the module docstring).
    """

    name: str
    node_id: str


@dataclass(frozen=True)
class NodeRef:
    """A parsed node id: namespace index or URI (or neither) and the identifier."""

    text: str
    ns: int | None
    nsu: str | None
    ident: str  # "s=quadtank.y1", "i=2258", ...


def parse_node(text: str, where: str) -> NodeRef:
    """Parse ``[ns=N;|nsu=URI;](i|s|g|b)=ID``; ValueError naming ``where`` otherwise."""
    m = NODE_RE.match(text.strip())
    if m is None:
        raise ValueError(
            f"{where}: node id {text!r} is not of the form [ns=N;|nsu=URI;](i|s|g|b)=ID"
        )
    ns = int(m["ns"]) if m["ns"] is not None else None
    if ns is not None and ns > 65535:
        raise ValueError(f"{where}: node id {text!r}: namespace index {ns} > 65535")
    ident = m["id"]
    try:
        probe = ua.NodeId.from_string(ident)
    except Exception as exc:  # UaStringParsingError, ValueError
        raise ValueError(f"{where}: node id {text!r}: {exc}") from None
    if ident.startswith("i=") and not 0 <= int(probe.Identifier) <= 2**32 - 1:
        raise ValueError(f"{where}: node id {text!r}: numeric identifier out of range")
    nsu = urllib.parse.unquote(m["nsu"]) if m["nsu"] is not None else None
    return NodeRef(text, ns, nsu, ident)


def check_names(points: Sequence[OpcUaPoint], what: str) -> None:
    """Refuse empty and duplicate signal names (ValueError)."""
    seen: set[str] = set()
    for p in points:
        if not p.name:
            raise ValueError(f"{what}: a point has an empty name")
        if p.name in seen:
            raise ValueError(f"{what}: signal {p.name!r} appears twice")
        seen.add(p.name)


@dataclass
class Session:
    """One open session: its client and what each cycle's requests need, built once."""

    client: Client
    read_names: tuple[str, ...]
    read_params: Any  # ua.ReadParameters, built once
    write_nodes: dict[str, ua.NodeId]
    write_types: dict[str, ua.VariantType]
    namespace_index: int | None = None
    security: str = ""


async def prepare(
    client: Client,
    plant: OpcUaPlant,
    refs: Mapping[tuple[str, str], NodeRef],
    read_names: Sequence[str],
    write_names: Sequence[str],
    timeout_s: float,
    refuse: Refuser,
) -> Session:
    """Resolve the node ids and read each node's type once (one Read service call).

    Parameters
    ----------
    client : Client
        Connected, with an activated session.
    plant : OpcUaPlant
    refs : Mapping[tuple[str, str], NodeRef]
        ``("r" | "w", name)`` -> parsed node id of every read and write signal.
    read_names, write_names : Sequence[str]
        Signals in the order of :meth:`read` / accepted by :meth:`write`.
    timeout_s : float
        Bound of the Read (s).
    refuse : Refuser

    Raises
    ------
    Refused
        Carrying an :class:`OpcUaNodeError` (missing namespace or node, unusable type),
        a :class:`FieldbusTimeout` or a :class:`FieldbusError`.
    """
    need_array = plant.namespace_uri is not None or any(r.nsu for r in refs.values())
    namespaces: list[str] = []
    try:
        if need_array:
            namespaces = list(await client.get_namespace_array())
    except Exception as exc:
        raise refuse(FieldbusError, f"cannot read the NamespaceArray: {exc!r}") from None
    default_ns = 0
    namespace_index = None
    if plant.namespace_uri is not None:
        if plant.namespace_uri not in namespaces:
            raise refuse(
                OpcUaNodeError,
                f"namespace {plant.namespace_uri!r} is not on the server "
                f"(its namespaces: {', '.join(namespaces)})",
            )
        default_ns = namespaces.index(plant.namespace_uri)
        namespace_index = default_ns
    nodes: dict[tuple[str, str], ua.NodeId] = {}
    for key, ref in refs.items():
        if ref.ns is not None:
            index = ref.ns
        elif ref.nsu is not None:
            if ref.nsu not in namespaces:
                raise refuse(
                    OpcUaNodeError,
                    f"{key[1]} ({ref.text}): namespace {ref.nsu!r} is not on the server",
                )
            index = namespaces.index(ref.nsu)
        else:
            index = default_ns
        nodes[key] = ua.NodeId.from_string(f"ns={index};{ref.ident}")
    # one Read: DataType of every node; Value and UserAccessLevel of the write nodes
    probe: list[tuple[tuple[str, str], ua.AttributeIds]] = []
    for key in nodes:
        probe.append((key, ua.AttributeIds.DataType))
        if key[0] == "w":
            probe.append((key, ua.AttributeIds.Value))
            probe.append((key, ua.AttributeIds.UserAccessLevel))
    params = ua.ReadParameters(
        TimestampsToReturn=ua.TimestampsToReturn.Neither,
        NodesToRead=[ua.ReadValueId(NodeId=nodes[k], AttributeId=a) for k, a in probe],
    )
    try:
        async with asyncio.timeout(timeout_s):
            results = await client.uaclient.read(params)
    except TimeoutError:
        raise refuse(FieldbusTimeout, "no answer to the node type read") from None
    except Exception as exc:
        raise refuse(FieldbusError, f"cannot read the node types: {exc!r}") from None
    got = {(k, a): dv for (k, a), dv in zip(probe, results, strict=False)}
    bad: list[str] = []
    write_types: dict[str, ua.VariantType] = {}
    not_writable: list[str] = []
    for key in nodes:
        kind, name = key
        dtype = got.get((key, ua.AttributeIds.DataType))
        if dtype is None or not dtype.StatusCode.is_good():
            code = status_name(dtype.StatusCode.value) if dtype is not None else "no answer"
            bad.append(f"{name} ({refs[key].text}): {code}")
            continue
        if kind != "w":
            continue
        vtype = variant_type(dtype.Value.Value, got.get((key, ua.AttributeIds.Value)))
        if vtype is None:
            bad.append(
                f"{name} ({refs[key].text}): data type {dtype.Value.Value} cannot take a number"
            )
            continue
        write_types[name] = vtype
        access = got.get((key, ua.AttributeIds.UserAccessLevel))
        if (
            access is not None
            and access.StatusCode.is_good()
            and isinstance(access.Value.Value, int)
            and not access.Value.Value & ua.AccessLevel.CurrentWrite
        ):
            not_writable.append(f"{name} ({refs[key].text})")
    if bad:
        raise refuse(OpcUaNodeError, f"nodes not usable: {'; '.join(bad)}")
    if not_writable:
        _log.warning(
            "OPC UA %s: not writable for this session (UserAccessLevel): %s; "
            "writes to them will be refused",
            refuse.where,
            ", ".join(not_writable),
        )
    read_names = tuple(read_names)
    read_params = ua.ReadParameters(
        TimestampsToReturn=ua.TimestampsToReturn.Neither,
        NodesToRead=[
            ua.ReadValueId(NodeId=nodes[("r", n)], AttributeId=ua.AttributeIds.Value)
            for n in read_names
        ],
    )
    return Session(
        client=client,
        read_names=read_names,
        read_params=read_params,
        write_nodes={n: nodes[("w", n)] for n in write_names},
        write_types=write_types,
        namespace_index=namespace_index,
    )


def variant_type(dtype: Any, value: ua.DataValue | None) -> ua.VariantType | None:
    """Built-in type to write a node with: from its DataType, else from its value."""
    if (
        isinstance(dtype, ua.NodeId)
        and dtype.NamespaceIndex == 0
        and isinstance(dtype.Identifier, int)
        and 1 <= dtype.Identifier <= 11
    ):
        return ua.VariantType(dtype.Identifier)
    if value is not None and value.Value is not None:
        vt = value.Value.VariantType
        if vt in WRITABLE_TYPES and not value.Value.is_array:
            return vt
    return None


def encode(name: str, v: float, vtype: ua.VariantType) -> ua.Variant:
    """A typed Variant of command ``v`` for a node of built-in type ``vtype``."""
    if vtype is _VT.Double:
        return ua.Variant(v, vtype)
    if vtype is _VT.Float:
        if not abs(v) <= FLOAT32_MAX:
            raise OpcUaCommandError(name, f"{v!r} does not fit a Float")
        return ua.Variant(v, vtype)
    if vtype is _VT.Boolean:
        if v not in (0.0, 1.0):
            raise OpcUaCommandError(name, f"{v!r} is neither 0 nor 1 for a Boolean")
        return ua.Variant(v == 1.0, vtype)
    lo, hi = _INT_RANGES[vtype]
    n = round_half_away(v)
    if not lo <= n <= hi:
        raise OpcUaCommandError(name, f"{v!r} (as {n}) does not fit {vtype.name} [{lo}, {hi}]")
    return ua.Variant(n, vtype)


def decode(dv: ua.DataValue) -> SignalValue:
    """A read DataValue as a value with its quality (see the module docstring)."""
    status = dv.StatusCode
    code = status.value if status is not None else 0
    if status is not None and status.is_bad():
        return SignalValue(math.nan, Quality.BAD, status_name(code))
    variant = dv.Value
    raw = variant.Value if variant is not None else None
    if variant is None or raw is None:
        return SignalValue(math.nan, Quality.BAD, "no value")
    if variant.is_array or isinstance(raw, list | tuple):
        return SignalValue(
            math.nan, Quality.BAD, f"not a scalar ({variant.VariantType.name} array)"
        )
    if isinstance(raw, bool):
        value = 1.0 if raw else 0.0
    elif isinstance(raw, int | float):
        value = float(raw)
    else:
        return SignalValue(math.nan, Quality.BAD, f"not a number ({variant.VariantType.name})")
    if not math.isfinite(value):
        return SignalValue(math.nan, Quality.BAD, f"not a finite number ({raw!r})")
    if status is not None and status.is_uncertain():
        return SignalValue(value, Quality.UNCERTAIN, status_name(code))
    return SignalValue(value)

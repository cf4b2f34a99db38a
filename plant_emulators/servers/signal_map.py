"""One signal map per plant: the single definition both protocol servers serve.

Every signal has a name, a role, a unit, an engineering range, a Modbus location (table,
zero-based protocol address, data type) and an OPC UA node (a string node id in the
plant's own namespace). The Modbus server, the OPC UA server, the control socket, the
CLI's ``--print-map`` and ``docs/emulators.md`` all derive from the objects built here.

Layout rules shared by both plants (see ``docs/emulators.md`` for the tables):

- Modbus addresses are zero-based protocol addresses (the number in the request PDU).
  Read-only data lives at 0-99, writable data at 100-199, in every table, so an address
  never means a read-only signal in one table and a writable one in another.
- ``float32`` occupies two registers in **big-endian word order** (high word first) and
  big-endian byte order inside each register (IEEE 754 "ABCD"), i.e.
  ``convert_to_registers(x, DATATYPE.FLOAT32, word_order="big")`` in pymodbus.
- ``uint16`` occupies one register; ``bool`` one coil or discrete input.
- Input registers: 0 status word, 1 scheduler overruns, 2-3 plant time, then the
  measurements, the commands the plant really applies, and plant diagnostics.
- Holding registers: 100 mode request, 101 heartbeat, 102... commands, then setpoints, then
  the gateway acknowledge register.
- Discrete inputs 0-15 mirror the bits of the status word; coil 0 is the alarm reset.
- OPC UA node ids are ``ns=<idx>;s=<plant>.<signal>`` in the namespace
  ``urn:apc-gateway:plant-emulator:<plant>`` (index 2 on this server; resolve it from the
  URI rather than hard-coding it).
"""

from __future__ import annotations

import enum
import math
import numbers
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "NAMESPACE_URI_TEMPLATE",
    "OPCUA_NAMESPACE_INDEX",
    "PLANTS",
    "WORD_ORDER",
    "DataType",
    "Mode",
    "ReadOnlySignalError",
    "Role",
    "Signal",
    "SignalError",
    "SignalMap",
    "SignalValueError",
    "StatusBit",
    "Table",
    "UnknownSignalError",
    "arx_signal_map",
    "drone_signal_map",
    "quadtank_signal_map",
]

PLANTS = ("quadtank", "drone", "arx")
"""Names of the plants the emulator serves."""

WORD_ORDER = "big"
"""Word order of 32-bit values: high word in the lower register address."""

NAMESPACE_URI_TEMPLATE = "urn:apc-gateway:plant-emulator:{plant}"
"""OPC UA namespace URI of a plant's variables."""

OPCUA_NAMESPACE_INDEX = 2
"""Index the emulator's OPC UA server gives the plant namespace (0 = OPC UA, 1 = server)."""


class SignalError(ValueError):
    """A signal was addressed or written in a way the plant refuses."""


class UnknownSignalError(SignalError):
    """No signal of that name exists in the map."""


class ReadOnlySignalError(SignalError):
    """The signal is published by the plant and cannot be written."""


class SignalValueError(SignalError):
    """The value is not of the signal's type, not finite, or outside its range."""


class Role(enum.StrEnum):
    """What a signal means to the gateway."""

    MEASUREMENT = "measurement"
    """A controlled output the gateway reads every cycle."""
    COMMAND = "command"
    """A manipulated input the gateway writes."""
    APPLIED_COMMAND = "applied_command"
    """The input the plant really receives (safe output in fallback, clamped)."""
    SETPOINT = "setpoint"
    """Written by an HMI, read by the gateway."""
    MODE_REQUEST = "mode_request"
    """Written by an HMI, read by the gateway (see `Mode`)."""
    HEARTBEAT = "heartbeat"
    """Incremented by the gateway every cycle; the plant watches it."""
    STATUS = "status"
    """Bit flags, see `StatusBit`."""
    TIME = "time"
    """Plant time in seconds."""
    DIAGNOSTIC = "diagnostic"
    """Extra plant or emulator state, not needed for control."""
    ALARM_RESET = "alarm_reset"
    """Momentary command: clears the latched alarm bit."""
    ACKNOWLEDGE = "acknowledge"
    """Written non-zero by an HMI to acknowledge the gateway's latched measurements; the
    gateway writes it back to 0 (stored only, like the mode request)."""


class Table(enum.StrEnum):
    """The four Modbus data tables."""

    INPUT_REGISTER = "input_register"
    HOLDING_REGISTER = "holding_register"
    COIL = "coil"
    DISCRETE_INPUT = "discrete_input"


class DataType(enum.StrEnum):
    """Wire type of a signal: Modbus encoding and OPC UA built-in type."""

    FLOAT32 = "float32"
    """Two registers, big-endian word order; OPC UA ``Double``."""
    UINT16 = "uint16"
    """One register; OPC UA ``UInt16``."""
    BOOL = "bool"
    """One coil or discrete input; OPC UA ``Boolean``."""

    @property
    def registers(self) -> int:
        """Number of 16-bit registers (or bits, for ``bool``) the type occupies."""
        return 2 if self is DataType.FLOAT32 else 1


class Mode(enum.IntEnum):
    """Values of the ``mode_request`` holding register (written by an HMI).

    The emulator only stores the request; the gateway acts on it.
    """

    MONITOR = 0
    """Read only, no writes to the plant (power-up value)."""
    MANUAL = 1
    """The operator's manual commands are applied; the controller tracks."""
    AUTO = 2
    """The controller drives the plant towards the setpoints."""
    HOLD = 3
    """The configured safe output is applied."""
    TEST = 4
    """A step test (``apc-gateway steptest``) drives the plant: like AUTO, the gateway's
    commands apply while its heartbeat lives."""


class StatusBit(enum.IntFlag):
    """Bits of the ``status`` word (input register 0); also discrete inputs 0-15.

    Bits 0-7 mean the same for every plant; bits 8-15 are plant specific
    (`SignalMap.status_bits` names them).
    """

    FALLBACK_ACTIVE = 1 << 0
    """The heartbeat stopped changing for ``heartbeat_timeout``: safe output applied."""
    HEARTBEAT_ARMED = 1 << 1
    """The heartbeat was written at least once, so the watchdog is running."""
    SENSOR_FAULT = 1 << 2
    """A sensor fault (nan, freeze, noise) is injected."""
    COMM_FAULT = 1 << 3
    """A communication fault (silence, exception, delay) is injected."""
    SATURATED = 1 << 4
    """At least one command was clamped to its range in the last step."""
    OVERFLOW = 1 << 5
    """At least one tank is at its rim (quadruple tank only)."""
    ALARM_LATCHED = 1 << 6
    """Fallback or overflow happened since the last alarm reset."""
    LAGGING = 1 << 7
    """The scheduler could not keep up and slipped plant time (latched until restart)."""


@dataclass(frozen=True)
class Signal:
    """One process value, as both protocols expose it.

    Attributes
    ----------
    name : str
        Unique within the plant, e.g. ``"y1"``.
    role : Role
    unit : str
        Engineering unit (``""`` for dimensionless words).
    low, high : float
        Engineering range. Writes outside it are refused; for published values it is the
        nominal range (not enforced).
    table : Table
        Modbus table.
    address : int
        Zero-based Modbus protocol address of the first register / bit.
    dtype : DataType
    node : str
        OPC UA string identifier, ``"<plant>.<name>"``.
    description : str
    """

    name: str
    role: Role
    unit: str
    low: float
    high: float
    table: Table
    address: int
    dtype: DataType
    node: str
    description: str

    @property
    def writable(self) -> bool:
        """True for holding registers and coils, the tables a client can write."""
        return self.table in (Table.HOLDING_REGISTER, Table.COIL)

    @property
    def registers(self) -> int:
        """Number of registers (bits for ``bool``) occupied, from ``address`` on."""
        return self.dtype.registers

    @property
    def end(self) -> int:
        """First address after the signal."""
        return self.address + self.registers

    def validate(self, value: object) -> float | int | bool:
        """Check a value for this signal and return it in its canonical Python type.

        A value within a relative 1e-6 of a range limit (float32 rounding) is clipped to
        the limit.

        Parameters
        ----------
        value : object
            A real number for ``float32``; an integer (or integral float) for ``uint16``;
            a bool (or 0/1) for ``bool``.

        Returns
        -------
        float, int or bool

        Raises
        ------
        SignalValueError
            Wrong type, NaN or infinite, not integral, or outside ``[low, high]``.
        """
        if self.dtype is DataType.BOOL:
            if isinstance(value, bool):
                return value
            if isinstance(value, int) and value in (0, 1):
                return bool(value)
            raise SignalValueError(f"{self.name}: expected a bool, got {value!r}")
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise SignalValueError(
                f"{self.name}: expected a number, got {type(value).__name__} {value!r}"
            )
        x = float(value)
        if not math.isfinite(x):
            raise SignalValueError(f"{self.name}: value must be finite, got {x!r}")
        tol_lo = 1e-6 * max(1.0, abs(self.low))
        tol_hi = 1e-6 * max(1.0, abs(self.high))
        if x < self.low - tol_lo or x > self.high + tol_hi:
            unit = f" {self.unit}" if self.unit else ""
            raise SignalValueError(
                f"{self.name}: {x!r}{unit} is outside [{self.low:g}, {self.high:g}]"
            )
        x = min(max(x, self.low), self.high)
        if self.dtype is DataType.UINT16:
            if not x.is_integer():
                raise SignalValueError(f"{self.name}: expected an integer, got {value!r}")
            return int(x)
        return x

    def node_id(self, ns_index: int = OPCUA_NAMESPACE_INDEX) -> str:
        """OPC UA node id string, ``ns=<ns_index>;s=<node>``."""
        return f"ns={ns_index};s={self.node}"

    def to_dict(self, namespace_uri: str, ns_index: int = OPCUA_NAMESPACE_INDEX) -> dict[str, Any]:
        """Plain-data description (the ``--print-map --json`` entry)."""
        return {
            "name": self.name,
            "role": str(self.role),
            "unit": self.unit,
            "low": self.low if math.isfinite(self.low) else None,
            "high": self.high if math.isfinite(self.high) else None,
            "writable": self.writable,
            "modbus_table": str(self.table),
            "modbus_address": self.address,
            "modbus_type": str(self.dtype),
            "modbus_registers": self.registers,
            "opcua_node_id": self.node_id(ns_index),
            "opcua_namespace_uri": namespace_uri,
            "opcua_identifier": self.node,
            "opcua_type": _OPCUA_TYPE[self.dtype],
            "description": self.description,
        }


_OPCUA_TYPE = {DataType.FLOAT32: "Double", DataType.UINT16: "UInt16", DataType.BOOL: "Boolean"}


@dataclass(frozen=True)
class SignalMap:
    """All signals of one plant.

    Attributes
    ----------
    plant : str
    signals : tuple of Signal
        In Modbus address order per table.
    status_bits : mapping of int to (str, str)
        Bit number -> (name, description) for every defined bit of the status word.
    """

    plant: str
    signals: tuple[Signal, ...]
    status_bits: Mapping[int, tuple[str, str]]
    _by_name: dict[str, Signal] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name: dict[str, Signal] = {}
        for sig in self.signals:
            if sig.name in by_name:
                raise ValueError(f"duplicate signal name {sig.name!r}")
            by_name[sig.name] = sig
        for table in Table:
            taken: dict[int, str] = {}
            for sig in self.signals:
                if sig.table is not table:
                    continue
                for a in range(sig.address, sig.end):
                    if a in taken:
                        raise ValueError(
                            f"{table} address {a} used by {taken[a]!r} and {sig.name!r}"
                        )
                    taken[a] = sig.name
        object.__setattr__(self, "_by_name", by_name)

    @property
    def namespace_uri(self) -> str:
        """OPC UA namespace URI of the plant's variables."""
        return NAMESPACE_URI_TEMPLATE.format(plant=self.plant)

    @property
    def names(self) -> tuple[str, ...]:
        """Signal names in map order."""
        return tuple(s.name for s in self.signals)

    def __getitem__(self, name: str) -> Signal:
        try:
            return self._by_name[name]
        except KeyError:
            raise UnknownSignalError(
                f"{self.plant} has no signal {name!r} (signals: {', '.join(self.names)})"
            ) from None

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __iter__(self) -> Iterator[Signal]:
        return iter(self.signals)

    def __len__(self) -> int:
        return len(self.signals)

    def by_role(self, role: Role) -> tuple[Signal, ...]:
        """Signals of one role, in map order."""
        return tuple(s for s in self.signals if s.role is role)

    def by_table(self, table: Table) -> tuple[Signal, ...]:
        """Signals of one Modbus table, by address."""
        return tuple(sorted((s for s in self.signals if s.table is table), key=lambda s: s.address))

    def status_bit_names(self, word: int) -> list[str]:
        """Names of the bits set in a status word."""
        return [name for bit, (name, _) in sorted(self.status_bits.items()) if word >> bit & 1]

    def to_dict(self, ns_index: int = OPCUA_NAMESPACE_INDEX) -> dict[str, Any]:
        """Plain-data description of the whole map (the ``--print-map --json`` output)."""
        return {
            "plant": self.plant,
            "modbus": {
                "addressing": "zero-based protocol addresses",
                "float32_word_order": WORD_ORDER,
                "float32_byte_order": "big",
                "discrete_inputs": "0-15 mirror the status word bits",
            },
            "opcua": {"namespace_uri": self.namespace_uri, "namespace_index": ns_index},
            "mode_enum": {m.name: int(m) for m in Mode},
            "status_bits": [
                {"bit": bit, "name": name, "description": desc}
                for bit, (name, desc) in sorted(self.status_bits.items())
            ],
            "signals": [s.to_dict(self.namespace_uri, ns_index) for s in self.signals],
        }


# --------------------------------------------------------------------------- builders

_COMMON_BITS: dict[int, tuple[str, str]] = {
    0: ("fallback_active", "heartbeat lost in AUTO/HOLD: safe output applied"),
    1: ("heartbeat_armed", "heartbeat written at least once, watchdog running"),
    2: ("sensor_fault", "sensor fault injected (nan, freeze, noise)"),
    3: ("comm_fault", "communication fault injected (silence, exception, delay)"),
    4: ("saturated", "a command was clamped to its range"),
    5: ("overflow", "a tank is at its rim"),
    6: ("alarm_latched", "fallback or overflow since the last alarm reset"),
    7: ("lagging", "scheduler slipped plant time (latched)"),
}


_Row = tuple[str, str, float, float, str]  # name, unit, low, high, description


def _build(
    plant: str,
    measurements: Sequence[_Row],
    commands: Sequence[_Row],
    setpoints: Sequence[_Row],
    diagnostics: Sequence[_Row],
    plant_bits: Mapping[int, tuple[str, str]],
) -> SignalMap:
    sigs: list[Signal] = []
    next_address = {Table.INPUT_REGISTER: 0, Table.HOLDING_REGISTER: 100, Table.COIL: 0}
    f32, u16 = DataType.FLOAT32, DataType.UINT16
    ir, hr = Table.INPUT_REGISTER, Table.HOLDING_REGISTER

    def add(role: Role, table: Table, dtype: DataType, row: _Row) -> None:
        name, unit, low, high, desc = row
        address = next_address[table]
        sigs.append(
            Signal(name, role, unit, low, high, table, address, dtype, f"{plant}.{name}", desc)
        )
        next_address[table] = address + dtype.registers

    modes = ", ".join(f"{m.name}={int(m)}" for m in Mode)
    add(Role.STATUS, ir, u16, ("status", "", 0, 65535, "status bit flags, see status_bits"))
    add(Role.DIAGNOSTIC, ir, u16, ("overruns", "", 0, 65535, "missed deadlines (wraps)"))
    add(Role.TIME, ir, f32, ("plant_time", "s", 0.0, math.inf, "plant time since start"))
    for row in measurements:
        add(Role.MEASUREMENT, ir, f32, row)
    for name, unit, lo, hi, desc in commands:
        applied = f"{desc} as applied (safe output in fallback)"
        add(Role.APPLIED_COMMAND, ir, f32, (f"{name}_applied", unit, lo, hi, applied))
    for row in diagnostics:
        add(Role.DIAGNOSTIC, ir, f32, row)
    add(
        Role.MODE_REQUEST, hr, u16, ("mode_request", "", 0, max(Mode), f"HMI mode request: {modes}")
    )
    add(Role.HEARTBEAT, hr, u16, ("heartbeat", "", 0, 65535, "changed by the gateway every cycle"))
    for row in commands:
        add(Role.COMMAND, hr, f32, row)
    for row in setpoints:
        add(Role.SETPOINT, hr, f32, row)
    ack = ("gateway_ack", "", 0, 65535, "HMI: non-zero acknowledges the gateway's latches")
    add(Role.ACKNOWLEDGE, hr, u16, ack)
    reset = ("alarm_reset", "", 0, 1, "write 1 to clear the latched alarm")
    add(Role.ALARM_RESET, Table.COIL, DataType.BOOL, reset)
    bits = dict(_COMMON_BITS)
    bits.update(plant_bits)
    return SignalMap(plant=plant, signals=tuple(sigs), status_bits=bits)


def quadtank_signal_map(*, kc: float = 0.5, h_max: float = 20.0, v_max: float = 10.0) -> SignalMap:
    """Signal map of the quadruple-tank process.

    Parameters
    ----------
    kc : float
        Level sensor gain, V/cm: the output range is ``[0, kc * h_max]`` V.
    h_max : float
        Tank height, cm.
    v_max : float
        Pump voltage range ``[0, v_max]``, V.

    Returns
    -------
    SignalMap
    """
    y_hi = kc * h_max
    return _build(
        "quadtank",
        measurements=[
            ("y1", "V", 0.0, y_hi, "level sensor of tank 1 (kc * h1)"),
            ("y2", "V", 0.0, y_hi, "level sensor of tank 2 (kc * h2)"),
        ],
        commands=[
            ("v1", "V", 0.0, v_max, "pump 1 voltage"),
            ("v2", "V", 0.0, v_max, "pump 2 voltage"),
        ],
        setpoints=[
            ("y1_sp", "V", 0.0, y_hi, "setpoint of y1"),
            ("y2_sp", "V", 0.0, y_hi, "setpoint of y2"),
        ],
        diagnostics=[(f"h{i}", "cm", 0.0, h_max, f"level of tank {i}") for i in range(1, 5)],
        plant_bits={
            **{7 + i: (f"overflow_h{i}", f"tank {i} at its rim") for i in range(1, 5)},
            12: ("saturated_v1", "v1 clamped to its range"),
            13: ("saturated_v2", "v2 clamped to its range"),
        },
    )


def arx_signal_map(
    outputs: Sequence[tuple[str, str, float, float]],
    inputs: Sequence[tuple[str, str, float, float]],
) -> SignalMap:
    """Signal map of a linear ARX plant (``plant-emulator arx --model``).

    Parameters
    ----------
    outputs, inputs : sequence of (name, unit, low, high)
        The model file's signals, in its order: measurements from input register 4, their
        read-back commands after them; commands from holding register 102, then one
        setpoint ``<output>_sp`` per output, then the acknowledge register.

    Returns
    -------
    SignalMap
    """
    return _build(
        "arx",
        measurements=[(n, u, lo, hi, f"output {n}") for n, u, lo, hi in outputs],
        commands=[(n, u, lo, hi, f"input {n}") for n, u, lo, hi in inputs],
        setpoints=[(f"{n}_sp", u, lo, hi, f"setpoint of {n}") for n, u, lo, hi in outputs],
        diagnostics=[],
        plant_bits={
            8 + i: (f"saturated_{n}", f"{n} clamped to its range")
            for i, (n, *_) in enumerate(inputs[:8])
        },
    )


def drone_signal_map() -> SignalMap:
    """Signal map of the quadrotor drone (eqs. 39-42 of the paper).

    Returns
    -------
    SignalMap
    """
    axes = (
        ("x", "m", -20.0, 20.0),
        ("y", "m", -20.0, 20.0),
        ("z", "m", 0.0, 5.0),
        ("yaw", "rad", -math.pi, math.pi),
    )
    return _build(
        "drone",
        measurements=[
            (n, u, lo, hi, f"position {n}" if u == "m" else "heading") for n, u, lo, hi in axes
        ],
        commands=[(f"u_{n}", "", -1.0, 1.0, f"normalised {n} command") for n, *_ in axes],
        setpoints=[(f"{n}_sp", u, lo, hi, f"setpoint of {n}") for n, u, lo, hi in axes],
        diagnostics=[],
        plant_bits={
            8 + i: (f"saturated_u_{n}", f"u_{n} clamped to [-1, 1]")
            for i, (n, *_) in enumerate(axes)
        },
    )

"""Expose a plant model as a Modbus TCP server and an OPC UA server.

Modules: `signal_map` (the one definition of every plant's signals), `plants` (model
adapters), `plant_runner` (clock, heartbeat watchdog, faults; protocol agnostic),
`faults` (fault specs), `modbus_server` (pymodbus), `opcua_server` (asyncua, imported on
demand), `control_socket` (JSON control socket), `certs` (self-signed certificates),
`emulator` (all of it together). See ``docs/emulators.md``.
"""

from .emulator import PlantEmulator
from .faults import Fault, FaultKind, FaultSpecError, parse_fault
from .plant_runner import PlantRunner
from .plants import DronePlant, Plant, QuadTankPlant, UnsupportedOperationError, make_plant
from .signal_map import (
    PLANTS,
    WORD_ORDER,
    DataType,
    Mode,
    ReadOnlySignalError,
    Role,
    Signal,
    SignalError,
    SignalMap,
    SignalValueError,
    StatusBit,
    Table,
    UnknownSignalError,
    drone_signal_map,
    quadtank_signal_map,
)

__all__ = [
    "PLANTS",
    "WORD_ORDER",
    "DataType",
    "DronePlant",
    "Fault",
    "FaultKind",
    "FaultSpecError",
    "Mode",
    "Plant",
    "PlantEmulator",
    "PlantRunner",
    "QuadTankPlant",
    "ReadOnlySignalError",
    "Role",
    "Signal",
    "SignalError",
    "SignalMap",
    "SignalValueError",
    "StatusBit",
    "Table",
    "UnknownSignalError",
    "UnsupportedOperationError",
    "drone_signal_map",
    "make_plant",
    "parse_fault",
    "quadtank_signal_map",
]

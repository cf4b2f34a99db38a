"""Fieldbus adapters behind one small interface (:mod:`apc_gateway.fieldbus.base`)."""

from typing import TYPE_CHECKING

from .base import (
    FieldbusAdapter,
    FieldbusError,
    FieldbusTimeout,
    InvalidCommandError,
    NotConnectedError,
    Quality,
    Reading,
    SignalValue,
    WriteRefusedError,
)

__all__ = [
    "FieldbusAdapter",
    "FieldbusError",
    "FieldbusTimeout",
    "InvalidCommandError",
    "NotConnectedError",
    "Quality",
    "Reading",
    "SignalValue",
    "WriteRefusedError",
]

# The Modbus adapter is exported lazily: importing this package (e.g. for `base`) must not
# pull in pymodbus (about 90 ms of imports) for code that never talks Modbus.
_MODBUS_EXPORTS = frozenset(
    {
        "ModbusAdapter",
        "ModbusPoint",
        "ModbusSettings",
        "ModbusStats",
        "ModbusWriteRefusedError",
        "ReadBlock",
    }
)
__all__ += sorted(_MODBUS_EXPORTS)

if TYPE_CHECKING:
    from .modbus import ModbusAdapter as ModbusAdapter
    from .modbus import ModbusPoint as ModbusPoint
    from .modbus import ModbusSettings as ModbusSettings
    from .modbus import ModbusStats as ModbusStats
    from .modbus import ModbusWriteRefusedError as ModbusWriteRefusedError
    from .modbus import ReadBlock as ReadBlock

# Likewise the OPC UA adapter (asyncua: about 0.7 s of imports).
_OPCUA_EXPORTS = frozenset(
    {
        "OpcUaAdapter",
        "OpcUaCommandError",
        "OpcUaNodeError",
        "OpcUaPoint",
        "OpcUaSecurityError",
        "OpcUaStats",
        "OpcUaWriteRefusedError",
    }
)
__all__ += sorted(_OPCUA_EXPORTS)

if TYPE_CHECKING:
    from .opcua import OpcUaAdapter as OpcUaAdapter
    from .opcua import OpcUaCommandError as OpcUaCommandError
    from .opcua import OpcUaNodeError as OpcUaNodeError
    from .opcua import OpcUaPoint as OpcUaPoint
    from .opcua import OpcUaSecurityError as OpcUaSecurityError
    from .opcua import OpcUaStats as OpcUaStats
    from .opcua import OpcUaWriteRefusedError as OpcUaWriteRefusedError


def __getattr__(name: str) -> object:
    """Import :mod:`.modbus` or :mod:`.opcua` on first use of one of its exports."""
    if name in _MODBUS_EXPORTS:
        from . import modbus

        return getattr(modbus, name)
    if name in _OPCUA_EXPORTS:
        from . import opcua

        return getattr(opcua, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

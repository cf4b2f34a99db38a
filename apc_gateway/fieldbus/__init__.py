"""Fieldbus adapters behind one small interface (:mod:`apc_gateway.fieldbus.base`)."""

from .base import (
    FieldbusAdapter,
    FieldbusError,
    FieldbusTimeout,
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
    "NotConnectedError",
    "Quality",
    "Reading",
    "SignalValue",
    "WriteRefusedError",
]

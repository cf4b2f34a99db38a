"""Exceptions raised by the control core. Each subclasses the built-in it refines."""

from __future__ import annotations

__all__ = ["ControlError", "DimensionError", "MeasurementError", "ParameterError", "StateError"]


class ControlError(Exception):
    """Base class of every error raised by :mod:`apc_gateway.control`."""


class DimensionError(ControlError, ValueError):
    """An array has the wrong shape for the model it is used with."""


class ParameterError(ControlError, ValueError):
    """A setting is outside its valid range (e.g. a horizon < 1 or a forgetting factor > 1)."""


class MeasurementError(ControlError, ValueError):
    """A measurement or setpoint is not a finite number; the controller state is unchanged."""


class StateError(ControlError, ValueError):
    """A stored state cannot be restored (damaged, hostile or of another structure)."""

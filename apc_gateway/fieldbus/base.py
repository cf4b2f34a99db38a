"""The one small interface every fieldbus adapter offers to the control loop.

The loop sees only this module: a :class:`FieldbusAdapter` reads the loop's input signals
(with a quality per signal) and writes its output signals. Library exceptions never cross
this interface; they are translated at the adapter edge into :class:`FieldbusError`
subclasses (communication) or a per-signal :class:`Quality` (a device that answered, but
not with a usable value).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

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
    "round_half_away",
]


class Quality(enum.IntEnum):
    """OPC-style quality of one value."""

    GOOD = 0
    UNCERTAIN = 1
    BAD = 2


@dataclass(frozen=True)
class SignalValue:
    """One value read from the field, in engineering units.

    Attributes
    ----------
    value : float
        Engineering value (NaN when the device gave none).
    quality : Quality
    detail : str
        Why the quality is not GOOD (e.g. ``"exception 4 (SLAVE_DEVICE_FAILURE)"``).
    """

    value: float
    quality: Quality = Quality.GOOD
    detail: str = ""


@dataclass(frozen=True)
class Reading:
    """The result of one read cycle.

    Attributes
    ----------
    values : Mapping[str, SignalValue]
        By signal name; every requested signal is present.
    started, finished : float
        Monotonic clock (s) when the read was issued and when its last answer arrived.
    """

    values: Mapping[str, SignalValue]
    started: float
    finished: float
    meta: Mapping[str, float] = field(default_factory=dict)


class FieldbusError(ConnectionError):
    """Communication with the device failed (the cycle has no usable data)."""


class FieldbusTimeout(FieldbusError, TimeoutError):  # noqa: N818 (reads as the condition)
    """The device did not answer within the configured timeout."""


class NotConnectedError(FieldbusError):
    """No connection; the adapter retries on its own with capped backoff."""


class WriteRefusedError(FieldbusError):
    """The device answered a write with a refusal (e.g. a Modbus exception response)."""


class InvalidCommandError(ValueError):
    """A command that cannot be written (unknown signal, not finite, out of range).

    Raised by an adapter's ``write`` before anything is sent.

    Attributes
    ----------
    signal : str
        Name of the offending signal.
    """

    def __init__(self, signal: str, message: str) -> None:
        super().__init__(f"{signal}: {message}")
        self.signal = signal


def round_half_away(x: float) -> int:
    """Round to the nearest integer, halves away from zero (how PLC integers are written)."""
    n = math.floor(abs(x) + 0.5)
    return -n if x < 0 else n


@runtime_checkable
class FieldbusAdapter(Protocol):
    """What the control loop needs from a protocol adapter.

    ``read`` and ``write`` never block longer than the adapter's configured timeout, and
    raise only :class:`FieldbusError` subclasses. When disconnected they try to reconnect
    (at most once per backoff interval) and otherwise raise :class:`NotConnectedError`
    at once, so a dead device never stalls the loop.
    """

    @property
    def connected(self) -> bool:
        """Whether the adapter believes the connection is up."""
        ...

    async def connect(self) -> None:
        """Open the connection (one attempt); raise :class:`FieldbusError` on failure."""
        ...

    async def read(self) -> Reading:
        """Read every input signal of the loop."""
        ...

    async def write(self, commands: Mapping[str, float]) -> None:
        """Write output signals (engineering units) by name."""
        ...

    async def close(self) -> None:
        """Close the connection; idempotent."""
        ...

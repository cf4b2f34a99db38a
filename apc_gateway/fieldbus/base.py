"""The one small interface every fieldbus adapter offers to the control loop.

The loop sees only this module: a :class:`FieldbusAdapter` reads the loop's input signals
(with a quality per signal) and writes its output signals. Library exceptions never cross
this interface; they are translated at the adapter edge into :class:`FieldbusError`
subclasses (communication) or a per-signal :class:`Quality` (a device that answered, but
not with a usable value).
"""

from __future__ import annotations

import asyncio
import enum
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

__all__ = [
    "FieldbusAdapter",
    "FieldbusError",
    "FieldbusTimeout",
    "InvalidCommandError",
    "LinkBackoff",
    "NotConnectedError",
    "Quality",
    "Reading",
    "SignalValue",
    "WriteRefusedError",
    "cancel_requested",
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

    def get(self, name: str) -> SignalValue:
        """The value of signal ``name``; BAD when the adapter left it out (a defect)."""
        sample = self.values.get(name)
        if sample is None:
            return SignalValue(math.nan, Quality.BAD, f"{name}: missing from the reading")
        return sample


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


class LinkBackoff:
    """Reconnection schedule and edge-logged link faults, shared by the adapters.

    The first attempt after a healthy period is immediate; each further failure doubles
    the interval from ``initial_s`` up to ``max_s``; success resets it. A fault is logged
    at ERROR when it starts (or when its ``kind`` changes, e.g. from "refused" to "wrong
    password"), at DEBUG while it lasts and at INFO on recovery, with how long it lasted.

    Parameters
    ----------
    label : str
        Prefix of the log lines, e.g. ``"Modbus 10.0.0.5:502 (unit 1)"``.
    initial_s, max_s : float
        First and largest interval between attempts (s).
    clock : callable
        Monotonic clock (s).
    logger : logging.Logger
        The adapter's logger.
    """

    def __init__(
        self,
        label: str,
        initial_s: float,
        max_s: float,
        clock: Callable[[], float],
        logger: logging.Logger,
    ) -> None:
        self.label = label
        self.initial_s = initial_s
        self.max_s = max_s
        self._clock = clock
        self._log = logger
        self.next_attempt = -math.inf
        self.delay = initial_s
        self.fault_since: float | None = None
        self.fault_kind = ""

    def wait(self) -> float:
        """Seconds until the next attempt is due (<= 0: now)."""
        return self.next_attempt - self._clock()

    def allow_now(self) -> None:
        """Let the next call try at once (e.g. after a cancelled request)."""
        self.next_attempt = self._clock()

    def fault(self, reason: str, kind: str = "") -> None:
        """Record a fault (logged on the edge)."""
        if self.fault_since is None or (kind and kind != self.fault_kind):
            if self.fault_since is None:
                self.fault_since = self._clock()
            self.fault_kind = kind
            self._log.error(
                "%s: %s; reconnecting with backoff %g..%g s",
                self.label,
                reason,
                self.initial_s,
                self.max_s,
            )
        else:
            self._log.debug("%s still down: %s", self.label, reason)

    def failed_attempt(self, reason: str, kind: str = "") -> None:
        """A connection attempt failed: record it and back off."""
        self.fault(reason, kind)
        self._back_off()

    def dropped(self, reason: str) -> None:
        """A working link failed: retry at once the first time, then back off."""
        first = self.fault_since is None
        self.fault(reason)
        if first:
            self.next_attempt = self._clock()
        else:
            self._back_off()

    def _back_off(self) -> None:
        self.next_attempt = self._clock() + self.delay
        self.delay = min(2 * self.delay, self.max_s)

    def recovered(self) -> None:
        """The link works: reset the interval; log the recovery once."""
        self.delay = self.initial_s
        if self.fault_since is not None:
            down = self._clock() - self.fault_since
            self.fault_since = None
            self.fault_kind = ""
            self._log.info("%s: communication restored after %.3f s", self.label, down)


def cancel_requested() -> bool:
    """Whether the running task has a pending cancellation request (a genuine cancel).

    A library can raise :class:`asyncio.CancelledError` (or a subclass of it, such as
    asyncua 2.1's ``wait_for2.CancelledWithResultError`` when a reply races a timeout)
    although nobody asked the calling task to stop; Python 3.11's ``asyncio.timeout``
    turns only the exact class into :class:`TimeoutError`. An adapter lets a cancellation
    through only when this returns True (``Task.cancelling() > 0``) and translates any
    other into a :class:`FieldbusError`.

    Returns
    -------
    bool
        False outside a task.
    """
    task = asyncio.current_task()
    return task is not None and task.cancelling() > 0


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

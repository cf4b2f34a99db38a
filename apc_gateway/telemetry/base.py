"""The telemetry interface the control loop publishes through.

Publishing must never block or slow the loop: a sink queues records in a bounded queue,
drops (and counts) what does not fit, and does its I/O elsewhere.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

__all__ = ["CommandCallback", "CycleRecord", "NullSink", "StateProvider", "TelemetrySink"]

StateProvider = Callable[[], Mapping[str, Any]]
"""Returns the current state and model of a loop (answer of the state query)."""

CommandCallback = Callable[[str, bytes, str], None]
"""``on_command(name, payload, source)``: an operator command arrived for a loop.

`name` is the key below ``apc/<site>/<loop>/cmd/`` (``"mode"``, ``"setpoint"``, ... or
anything else a client sent: validation is the receiver's job), `payload` the raw bytes
and `source` who sent it if the transport says so (a Zenoh session id, self-declared by
the sender and not authenticated), else ``""``. Called on the asyncio loop that was running
when the loop was registered.
"""


class CycleRecord(dict[str, Any]):
    """The cycle part of a telemetry record as the control loop builds it.

    A plain ``dict`` whose values are already what the schema
    (``apc-gateway/telemetry/1``) allows: ``str`` mode and quality names, ``int``
    counters, ``float`` or ``None`` numbers (never NaN or inf), flat ``dict`` of those
    by signal name. A sink may encode it without validating it again; any other mapping
    it validates first.
    """

    __slots__ = ()


@runtime_checkable
class TelemetrySink(Protocol):
    """Where loops publish telemetry and events."""

    def register_loop(
        self, loop: str, state: StateProvider, on_command: CommandCallback | None = None
    ) -> None:
        """Announce a loop (liveliness) and serve its state; with `on_command`, take commands.

        Without `on_command` nothing may subscribe to the loop's command keys.
        """
        ...

    def unregister_loop(self, loop: str) -> None:
        """Withdraw a loop's liveliness and state."""
        ...

    def publish_telemetry(self, loop: str, record: Mapping[str, Any]) -> None:
        """Queue one per-cycle record; never blocks."""
        ...

    def publish_event(self, loop: str, event: Mapping[str, Any]) -> None:
        """Queue one event (mode change, covariance reset, fault, recovery); never blocks."""
        ...

    @property
    def dropped(self) -> int:
        """Records dropped because the queue was full or the transport refused them."""
        ...

    def close(self) -> None:
        """Flush what can be flushed quickly and release the transport."""
        ...


class NullSink:
    """A sink that publishes nothing (telemetry disabled)."""

    dropped = 0

    def register_loop(
        self, loop: str, state: StateProvider, on_command: CommandCallback | None = None
    ) -> None:
        """Do nothing (no commands arrive either)."""

    def unregister_loop(self, loop: str) -> None:
        """Do nothing."""

    def publish_telemetry(self, loop: str, record: Mapping[str, Any]) -> None:
        """Do nothing."""

    def publish_event(self, loop: str, event: Mapping[str, Any]) -> None:
        """Do nothing."""

    def close(self) -> None:
        """Do nothing."""

"""Time sources for the control loop: the real monotonic clock and a manual test clock."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Protocol

__all__ = ["Clock", "ManualClock", "MonotonicClock"]


class Clock(Protocol):
    """A monotonic time source the loop schedules against (seconds)."""

    def now(self) -> float:
        """Current monotonic time in seconds."""
        ...

    async def sleep_until(self, deadline: float, stop: asyncio.Event | None = None) -> None:
        """Return at (or as soon as possible after) ``deadline``, or when ``stop`` is set."""
        ...

    def wall(self) -> float:
        """Unix time in seconds (for telemetry timestamps only)."""
        ...


class MonotonicClock:
    """``time.monotonic`` with asyncio sleeps."""

    def now(self) -> float:
        """Current monotonic time in seconds."""
        return time.monotonic()

    async def sleep_until(self, deadline: float, stop: asyncio.Event | None = None) -> None:
        """Sleep until ``deadline`` (no-op when it has passed) or until ``stop`` is set."""
        delay = deadline - time.monotonic()
        if delay <= 0:
            return
        if stop is None:
            await asyncio.sleep(delay)
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=delay)

    def wall(self) -> float:
        """Unix time in seconds."""
        return time.time()


class ManualClock:
    """A clock that only moves when told to: ``sleep_until`` jumps to the deadline.

    Tests drive whole control loops with it without waiting for time to pass; ``cost``
    simulates how long the work of each wake-up takes (added on every ``now`` read after a
    sleep) so overrun handling can be exercised deterministically.
    """

    def __init__(self, start: float = 1000.0, wall_offset: float = 1.7e9) -> None:
        self.time = float(start)
        self._wall_offset = wall_offset

    def now(self) -> float:
        """Current manual time in seconds."""
        return self.time

    def advance(self, seconds: float) -> None:
        """Move time forward by ``seconds`` (work that took that long)."""
        self.time += seconds

    async def sleep_until(self, deadline: float, stop: asyncio.Event | None = None) -> None:
        """Jump to ``deadline`` if it is in the future, then yield to the event loop."""
        if deadline > self.time:
            self.time = deadline
        await asyncio.sleep(0)

    def wall(self) -> float:
        """Unix time corresponding to the manual time."""
        return self._wall_offset + self.time

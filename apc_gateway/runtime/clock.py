"""Time sources for the control loop (real and manual) and the stop-aware sleep.

The loop sleeps to each deadline with a plain sleep; a stop request interrupts that sleep
by cancelling it (:class:`StopWaker`), so no cycle pays for ``wait_for`` on the stop
event (about 2.4x the cost of the sleep itself).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Protocol

__all__ = ["Clock", "ManualClock", "MonotonicClock", "StopWaker"]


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
        """Sleep until ``deadline`` (no-op when it has passed) or until ``stop`` is set.

        Without ``stop`` this is one plain sleep; with it, a ``wait_for`` on the event
        (the control loop uses :class:`StopWaker` instead).
        """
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


class StopWaker:
    """Sleep with a plain sleep; a stop request cancels the sleep in progress.

    One watcher task waits for ``stop`` for the whole life of the waker; when the event
    is set while the guarded task sleeps in :meth:`sleep_until`, it cancels that task,
    and :meth:`sleep_until` turns its own cancellation into a normal return. A
    cancellation from anyone else still propagates (``Task.uncancel`` counts them).

    Parameters
    ----------
    stop : asyncio.Event
        The stop request.
    clock : Clock
        What sleeps (``clock.sleep_until(deadline)`` without a stop event).

    Notes
    -----
    Create it in the task that sleeps (it guards ``asyncio.current_task()``); call
    :meth:`close` when done.
    """

    def __init__(self, stop: asyncio.Event, clock: Clock) -> None:
        task = asyncio.current_task()
        if task is None:
            raise RuntimeError("StopWaker needs a running task")
        self._task = task
        self._clock = clock
        self._stop = stop
        self._sleeping = False
        self._cancelled = False
        self._watcher = asyncio.ensure_future(self._watch())

    async def _watch(self) -> None:
        await self._stop.wait()
        if self._sleeping and not self._cancelled:
            self._cancelled = True
            self._task.cancel()

    async def sleep_until(self, deadline: float) -> None:
        """Return at ``deadline``, or as soon as ``stop`` is set (at once if it is)."""
        if self._stop.is_set():
            return
        self._sleeping = True
        try:
            await self._clock.sleep_until(deadline)
        except asyncio.CancelledError:
            if self._cancelled:
                self._cancelled = False
                if self._task.uncancel() == 0:
                    return  # our own wake-up call: stop was set
            raise
        finally:
            self._sleeping = False

    def close(self) -> None:
        """Stop watching (idempotent)."""
        self._watcher.cancel()

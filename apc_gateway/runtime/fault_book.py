"""Edge-triggered fault bookkeeping of a loop: log and emit once on start and on clear."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["FaultBook"]

EventFn = Callable[[str, str, str, Mapping[str, Any]], None]


class FaultBook:
    """Active faults by key, each logged at ERROR when it starts and INFO when it clears.

    Parameters
    ----------
    name : str
        Loop name (prefix of the log lines).
    now : callable
        Monotonic clock (s).
    event : callable
        ``event(kind, severity, message, data)`` of the loop.
    logger : logging.Logger
    """

    def __init__(
        self, name: str, now: Callable[[], float], event: EventFn, logger: logging.Logger
    ) -> None:
        self._name = name
        self._now = now
        self._event = event
        self._log = logger
        self.active: dict[str, tuple[str, float]] = {}

    def raise_(self, key: str, message: str) -> None:
        """Record fault ``key``; log and emit only when it starts."""
        if key in self.active:
            self._log.debug("%s: %s (still)", self._name, message)
            self.active[key] = (message, self.active[key][1])
            return
        self.active[key] = (message, self._now())
        self._log.error("%s: %s", self._name, message)
        self._event("fault", "error", message, {"fault": key})

    def clear(self, key: str) -> None:
        """Clear fault ``key``; log and emit the recovery once, with its duration."""
        entry = self.active.pop(key, None)
        if entry is None:
            return
        message, since = entry
        took = self._now() - since
        text = f"recovered from: {message} (after {took:.2f} s)"
        self._log.info("%s: %s", self._name, text)
        self._event("recovery", "info", text, {"fault": key, "duration_s": took})

    def clear_prefix(self, prefix: str, keep: set[str]) -> None:
        """Clear every fault whose key starts with ``prefix`` and is not in ``keep``."""
        for key in [k for k in self.active if k.startswith(prefix) and k not in keep]:
            self.clear(key)

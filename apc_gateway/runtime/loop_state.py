"""A loop's persisted controller state: periodic saves, the final save, warm start.

Saves run in a worker thread and never queue up; a save that fails for any reason is a
fault of the loop (an event, logged on the edge), never a silent stop. A state file
that cannot be used (missing, truncated, corrupt, hostile, of another structure) is
ignored with one warning and the loop starts cold.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from apc_gateway.control import MimoApc

from .persistence import load_state, remove_stale_temp_files, save_state

if TYPE_CHECKING:
    from .loop import ControlLoop

__all__ = ["LoopPersistence"]

_log = logging.getLogger(__name__)


class LoopPersistence:
    """Persistence of one loop's controller.

    Parameters
    ----------
    loop : ControlLoop
        The owner (its name, config, controller, status, faults and events).
    path : Path, optional
        The state file; None disables persistence.
    """

    def __init__(self, loop: ControlLoop, path: Path | None) -> None:
        self._loop = loop
        self.path = path
        self._task: asyncio.Task[None] | None = None

    def prepare(self) -> None:
        """Create the state directory (mode 0700) if needed; delete leftover temporaries.

        Temporaries are what saves interrupted by a crash left behind (logged once each).
        """
        if self.path is None:
            return
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            self._loop.faults.raise_(
                "persist", f"cannot create the state directory {self.path.parent}: {exc}"
            )
            return
        for tmp in remove_stale_temp_files(self.path):
            _log.warning("%s: removed %s left by an interrupted save", self._loop.name, tmp)

    def _doc(self) -> dict[str, Any] | None:
        loop = self._loop
        if loop.controller is None:
            return None
        return {
            "controller": dict(loop.controller.state()),
            "mode": loop.status.mode.name,
            "saved_at": time.time(),
        }

    def maybe_save(self, cycles: int) -> None:
        """Start a save every ``persistence.every_cycles`` cycles (skipped while one runs)."""
        if self.path is None or cycles % self._loop.config.persistence.every_cycles:
            return
        if self._task is not None and not self._task.done():
            return  # the previous save is still running: skip, never queue up
        doc = self._doc()
        if doc is not None:
            self._task = asyncio.get_running_loop().create_task(self._save(doc))

    async def _save(self, doc: dict[str, Any]) -> bool:
        assert self.path is not None
        faults = self._loop.faults
        try:
            await asyncio.to_thread(save_state, self.path, self._loop.name, doc)
        except Exception as exc:  # any failure (disk, permissions, unencodable data)
            faults.raise_("persist", f"cannot save state to {self.path}: {exc!r}"[:300])
            return False
        faults.clear("persist")
        return True

    async def final_save(self) -> None:
        """Wait for a running save, then save once more (at shutdown)."""
        if self._task is not None:
            with contextlib.suppress(Exception):
                await self._task
        doc = self._doc()
        if doc is not None and self.path is not None:
            await self._save(doc)

    def warm_start(self, fresh: Callable[[], MimoApc], y: Any, u_now: Any) -> MimoApc:
        """Return a controller restored from the state file, or ``fresh()`` when it cannot be.

        Parameters
        ----------
        fresh : callable
            Builds a cold controller at the operating point.
        y : ndarray, shape (r,)
        u_now : ndarray, shape (s,)
        """
        loop = self._loop
        controller = fresh()
        if self.path is None:
            return controller
        try:
            doc = load_state(self.path, loop.name)
            controller.restore(doc.get("controller"))  # none: the one StateError
            controller.reset_history(y, u_now)
        except FileNotFoundError:
            _log.info("%s: no saved state at %s: cold start", loop.name, self.path)
            return controller
        except Exception as exc:  # every way a state file can be unusable
            reason = str(exc)[:300]
            _log.warning("%s: ignoring saved state (%s): cold start", loop.name, reason)
            loop.event("state_ignored", "warning", f"saved state ignored: {reason}", {})
            return fresh()
        loop.status.warm_started = True
        _log.info("%s: warm start from %s", loop.name, self.path)
        loop.event("warm_start", "info", f"warm start from {self.path}", {})
        return controller

"""The faceplates' history: the historian's store when the HMI is given one.

``apc-gateway hmi --db FILE`` (the historian's SQLite file) or ``--postgres DSN`` opens
the store read-mostly (:class:`apc_gateway.historian.sqlite_store.SqliteStore`,
:class:`~apc_gateway.historian.postgres_store.PostgresStore`): a trend opens with the
loop's telemetry of the chosen window, the event list and the audit log with the stored
events. Without a store the trend starts from the gateway's replay buffer (the last 300
records; :meth:`apc_gateway.hmi.fleet.FleetHub.replay_telemetry`).

Queries run in a thread, one at a time (the store's connection is not shared).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from pathlib import Path
from typing import Any, Final

from apc_gateway.historian.store import SqlStore, StoreError

__all__ = ["MAX_POINTS", "History", "HistoryError", "thin", "trend_point"]

_log = logging.getLogger(__name__)

MAX_POINTS: Final = 3000
"""Most trend points sent to a browser for one window (every n-th record beyond)."""


class HistoryError(RuntimeError):
    """The history store cannot be opened or queried."""


def trend_point(record: dict[str, Any]) -> dict[str, Any]:
    """The fields of a telemetry record a trend draws."""
    return {
        "time": record.get("time"),
        "mode": record.get("mode"),
        "y": record.get("y") or {},
        "ysp": record.get("ysp") or {},
        "u": record.get("u") or {},
        "prediction_error": record.get("prediction_error") or {},
        "noise_std": record.get("noise_std") or {},
        "trace_p": record.get("trace_p"),
        "resets": record.get("resets"),
    }


def thin(records: list[dict[str, Any]], most: int = MAX_POINTS) -> list[dict[str, Any]]:
    """Every n-th record so that at most `most` remain (the last one always kept)."""
    if len(records) <= most:
        return records
    step = -(-len(records) // most)
    out = records[::step]
    if out[-1] is not records[-1]:
        out.append(records[-1])
    return out


class History:
    """The historian's store, or nothing.

    Parameters
    ----------
    db : Path, optional
        The historian's SQLite file (must exist: the HMI does not create one).
    postgres : str, optional
        A PostgreSQL connection string.

    Raises
    ------
    HistoryError
        If the store cannot be opened.
    """

    def __init__(self, db: Path | None = None, postgres: str | None = None) -> None:
        self._lock = threading.Lock()
        self.store: SqlStore | None = None
        self.where = "none"
        try:
            if db is not None:
                if not Path(db).is_file():
                    raise HistoryError(
                        f"--db {db}: no such file (the historian's database: "
                        "apc-gateway historian --db FILE)"
                    )
                from apc_gateway.historian.sqlite_store import SqliteStore

                self.store, self.where = SqliteStore(db), f"historian {db}"
            elif postgres is not None:
                from apc_gateway.historian.postgres_store import PostgresStore

                store = PostgresStore(postgres)
                self.store, self.where = store, f"historian {store.where}"
        except (StoreError, ImportError) as exc:
            raise HistoryError(str(exc)) from None

    @property
    def available(self) -> bool:
        """Whether a store is open."""
        return self.store is not None

    def close(self) -> None:
        """Close the store."""
        if self.store is not None:
            with self._lock:
                self.store.close()

    def _call(self, name: str, *args: Any) -> Any:
        if self.store is None:
            return []
        with self._lock:
            try:
                return getattr(self.store, name)(*args)
            except StoreError as exc:
                raise HistoryError(str(exc)) from None

    async def telemetry(self, site: str, loop: str, start: float, end: float) -> list[Any]:
        """Trend points of one loop in ``[start, end)``, thinned to :data:`MAX_POINTS`."""
        records = await asyncio.to_thread(self._call, "telemetry", site, loop, start, end)
        return [trend_point(r) for r in thin(records)]

    async def events(
        self, site: str | None, loop: str | None, start: float, end: float
    ) -> list[dict[str, Any]]:
        """Stored events (of a loop, a site, or all) in ``[start, end)``, oldest first."""
        return await asyncio.to_thread(self._call, "events", site, loop, start, end)

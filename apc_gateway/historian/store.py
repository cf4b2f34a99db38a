"""The historian's store: one schema, SQLite (default) and PostgreSQL behind one class.

Tables (the same on both engines; ``docs/historian.md``):

==============  ======================================================================
``telemetry``   one row per telemetry record: site, loop, epoch, seq, time, mode and the
                record's JSON; primary key (site, loop, epoch, seq), index (site, loop,
                time)
``events``      one row per event: site, loop, epoch, seq, time, kind, severity, JSON;
                same keys
``gaps``        sequence numbers of a stream the historian never got: stream, epoch,
                first/last seq (``-1``: unknown), when detected, why
``streams``     per (site, loop, stream): the current epoch, the next expected seq, the
                last record's time and the gateway sink's start time (restart detection)
``loops``       per loop: units and limits from its state (the export's header)
``meta``        key/value (the down-sampling watermark, the schema version)
==============  ======================================================================

``epoch`` counts the restarts of a gateway's stream as the historian saw them (``seq``
restarts at 0 with the gateway), so (site, loop, epoch, seq) names a record once. Writes
are idempotent (``ON CONFLICT DO NOTHING``): a replayed record already stored is ignored.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Final, Protocol

__all__ = [
    "SCHEMA_VERSION",
    "Gap",
    "Row",
    "SqlStore",
    "Store",
    "StoreError",
    "StreamState",
]

_log = logging.getLogger(__name__)

SCHEMA_VERSION: Final = 1

_DDL: Final = (
    """CREATE TABLE IF NOT EXISTS telemetry (
        site TEXT NOT NULL, loop TEXT NOT NULL, epoch INTEGER NOT NULL, seq BIGINT NOT NULL,
        time DOUBLE PRECISION NOT NULL, mode TEXT NOT NULL, record TEXT NOT NULL,
        PRIMARY KEY (site, loop, epoch, seq))""",
    "CREATE INDEX IF NOT EXISTS telemetry_by_time ON telemetry (site, loop, time)",
    """CREATE TABLE IF NOT EXISTS events (
        site TEXT NOT NULL, loop TEXT NOT NULL, epoch INTEGER NOT NULL, seq BIGINT NOT NULL,
        time DOUBLE PRECISION NOT NULL, kind TEXT NOT NULL, severity TEXT NOT NULL,
        record TEXT NOT NULL, PRIMARY KEY (site, loop, epoch, seq))""",
    "CREATE INDEX IF NOT EXISTS events_by_time ON events (site, loop, time)",
    """CREATE TABLE IF NOT EXISTS gaps (
        site TEXT NOT NULL, loop TEXT NOT NULL, stream TEXT NOT NULL, epoch INTEGER NOT NULL,
        first_seq BIGINT NOT NULL, last_seq BIGINT NOT NULL, detected DOUBLE PRECISION NOT NULL,
        reason TEXT NOT NULL, PRIMARY KEY (site, loop, stream, epoch, first_seq))""",
    """CREATE TABLE IF NOT EXISTS streams (
        site TEXT NOT NULL, loop TEXT NOT NULL, stream TEXT NOT NULL, epoch INTEGER NOT NULL,
        next_seq BIGINT NOT NULL, last_time DOUBLE PRECISION NOT NULL,
        started DOUBLE PRECISION, PRIMARY KEY (site, loop, stream))""",
    """CREATE TABLE IF NOT EXISTS loops (
        site TEXT NOT NULL, loop TEXT NOT NULL, info TEXT NOT NULL,
        updated DOUBLE PRECISION NOT NULL, PRIMARY KEY (site, loop))""",
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
)


class StoreError(RuntimeError):
    """The database could not be opened, created or written (the message says which)."""


@dataclass(frozen=True)
class Row:
    """One record to store (``stream`` is ``"telemetry"`` or ``"events"``)."""

    stream: str
    site: str
    loop: str
    epoch: int
    record: dict[str, Any]


@dataclass
class StreamState:
    """What the historian knows of one stream (persisted in ``streams``).

    Attributes
    ----------
    epoch : int
        Restarts of the gateway's stream seen so far.
    next_seq : int
        The ``seq`` expected next.
    last_time : float
        Time of the newest record stored (unix s).
    started : float or None
        The gateway sink's start time, from its last replay document.
    """

    epoch: int
    next_seq: int
    last_time: float
    started: float | None = None


@dataclass(frozen=True)
class Gap:
    """Sequence numbers ``first_seq..last_seq`` of a stream that were never stored."""

    site: str
    loop: str
    stream: str
    epoch: int
    first_seq: int
    last_seq: int
    detected: float
    reason: str


class Store(Protocol):
    """What the historian writes through and the console/HMI reads through."""

    def write(
        self,
        rows: Sequence[Row],
        streams: dict[tuple[str, str, str], StreamState],
        gaps: Sequence[Gap] = (),
    ) -> None:
        """Store rows, stream states and gaps in one transaction."""
        ...

    def streams(self) -> dict[tuple[str, str, str], StreamState]:
        """Every stream's state."""
        ...

    def telemetry(
        self, site: str, loop: str, start: float, end: float, *, limit: int | None = None
    ) -> list[dict[str, Any]]:
        """Telemetry records of a loop with ``start <= time < end``, by time."""
        ...

    def events(
        self, site: str | None, loop: str | None, start: float, end: float
    ) -> list[dict[str, Any]]:
        """Events with ``start <= time < end``, by time."""
        ...

    def close(self) -> None:
        """Close the connection."""
        ...


class SqlStore:
    """The store on a DB-API connection (the engines differ in connect and placeholders).

    Subclasses set :attr:`placeholder` and open :attr:`conn`; see
    :class:`~apc_gateway.historian.sqlite_store.SqliteStore` and
    :class:`~apc_gateway.historian.postgres_store.PostgresStore`.
    """

    placeholder = "?"
    engine = "sql"

    def __init__(self, conn: Any, where: str) -> None:
        self.conn = conn
        self.where = where
        self._create()

    def _q(self, sql: str) -> str:
        return sql if self.placeholder == "?" else sql.replace("?", self.placeholder)

    def _create(self) -> None:
        try:
            cur = self.conn.cursor()
            for ddl in _DDL:
                cur.execute(ddl)
            cur.execute(self._q("SELECT value FROM meta WHERE key = ?"), ("schema_version",))
            row = cur.fetchone()
            if row is None:
                cur.execute(
                    self._q("INSERT INTO meta (key, value) VALUES (?, ?)"),
                    ("schema_version", str(SCHEMA_VERSION)),
                )
            elif int(row[0]) != SCHEMA_VERSION:
                raise StoreError(
                    f"{self.where}: schema version {row[0]}, this historian writes {SCHEMA_VERSION}"
                )
            self.conn.commit()
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(f"{self.where}: cannot create the tables: {exc}") from exc

    # ------------------------------------------------------------------- writes
    def write(
        self,
        rows: Sequence[Row],
        streams: dict[tuple[str, str, str], StreamState],
        gaps: Sequence[Gap] = (),
    ) -> None:
        """Store rows, the stream states and gaps in one transaction (idempotent rows)."""
        tele, ev = [], []
        for r in rows:
            rec = r.record
            text = json.dumps(rec, separators=(",", ":"), ensure_ascii=False)
            if r.stream == "telemetry":
                tele.append((r.site, r.loop, r.epoch, rec["seq"], rec["time"], rec["mode"], text))
            else:
                ev.append(
                    (
                        r.site,
                        r.loop,
                        r.epoch,
                        rec["seq"],
                        rec["time"],
                        rec["kind"],
                        rec["severity"],
                        text,
                    )
                )
        try:
            cur = self.conn.cursor()
            if tele:
                cur.executemany(
                    self._q(
                        "INSERT INTO telemetry (site, loop, epoch, seq, time, mode, record) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING"
                    ),
                    tele,
                )
            if ev:
                cur.executemany(
                    self._q(
                        "INSERT INTO events (site, loop, epoch, seq, time, kind, severity, "
                        "record) VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT DO NOTHING"
                    ),
                    ev,
                )
            if gaps:
                cur.executemany(
                    self._q(
                        "INSERT INTO gaps (site, loop, stream, epoch, first_seq, last_seq, "
                        "detected, reason) VALUES (?, ?, ?, ?, ?, ?, ?, ?) "
                        "ON CONFLICT DO NOTHING"
                    ),
                    [
                        (
                            g.site,
                            g.loop,
                            g.stream,
                            g.epoch,
                            g.first_seq,
                            g.last_seq,
                            g.detected,
                            g.reason,
                        )
                        for g in gaps
                    ],
                )
            if streams:
                cur.executemany(
                    self._q(
                        "INSERT INTO streams (site, loop, stream, epoch, next_seq, last_time, "
                        "started) VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (site, loop, stream) "
                        "DO UPDATE SET epoch = excluded.epoch, next_seq = excluded.next_seq, "
                        "last_time = excluded.last_time, started = excluded.started"
                    ),
                    [
                        (s, lp, st, v.epoch, v.next_seq, v.last_time, v.started)
                        for (s, lp, st), v in streams.items()
                    ],
                )
            self.conn.commit()
        except Exception as exc:
            self._rollback()
            raise StoreError(f"{self.where}: write failed: {exc}") from exc

    def set_loop_info(self, site: str, loop: str, info: dict[str, Any], now: float) -> None:
        """Keep a loop's units and limits (from its state) for exports."""
        try:
            cur = self.conn.cursor()
            cur.execute(
                self._q(
                    "INSERT INTO loops (site, loop, info, updated) VALUES (?, ?, ?, ?) "
                    "ON CONFLICT (site, loop) DO UPDATE SET info = excluded.info, "
                    "updated = excluded.updated"
                ),
                (site, loop, json.dumps(info), now),
            )
            self.conn.commit()
        except Exception as exc:
            self._rollback()
            raise StoreError(f"{self.where}: write failed: {exc}") from exc

    def _rollback(self) -> None:
        try:
            self.conn.rollback()
        except Exception:  # the connection may be gone
            _log.debug("rollback failed", exc_info=True)

    # -------------------------------------------------------------------- reads
    def _rows(self, sql: str, params: Iterable[Any]) -> list[tuple[Any, ...]]:
        try:
            cur = self.conn.cursor()
            cur.execute(self._q(sql), tuple(params))
            rows = list(cur.fetchall())
            self.conn.commit()  # end the read transaction (PostgreSQL)
            return rows
        except Exception as exc:
            self._rollback()
            raise StoreError(f"{self.where}: query failed: {exc}") from exc

    def streams(self) -> dict[tuple[str, str, str], StreamState]:
        """Every stream's state."""
        rows = self._rows(
            "SELECT site, loop, stream, epoch, next_seq, last_time, started FROM streams", ()
        )
        return {(r[0], r[1], r[2]): StreamState(r[3], r[4], r[5], r[6]) for r in rows}

    def telemetry(
        self, site: str, loop: str, start: float, end: float, *, limit: int | None = None
    ) -> list[dict[str, Any]]:
        """Telemetry records of one loop with ``start <= time < end``, oldest first."""
        sql = (
            "SELECT record FROM telemetry WHERE site = ? AND loop = ? AND time >= ? AND "
            "time < ? ORDER BY time, epoch, seq"
        )
        params: list[Any] = [site, loop, start, end]
        if limit is not None:
            sql += " LIMIT ?"
            params.append(int(limit))
        return [json.loads(r[0]) for r in self._rows(sql, params)]

    def events(
        self, site: str | None, loop: str | None, start: float, end: float
    ) -> list[dict[str, Any]]:
        """Events (of a loop, a site, or all) with ``start <= time < end``, oldest first."""
        sql = "SELECT record FROM events WHERE time >= ? AND time < ?"
        params: list[Any] = [start, end]
        if site is not None:
            sql += " AND site = ?"
            params.append(site)
        if loop is not None:
            sql += " AND loop = ?"
            params.append(loop)
        return [json.loads(r[0]) for r in self._rows(sql + " ORDER BY time, seq", params)]

    def stored_seqs(self, stream: str, site: str, loop: str, epoch: int) -> list[int]:
        """Sequence numbers stored for one stream epoch, ascending (tests, checks)."""
        table = {"telemetry": "telemetry", "events": "events"}[stream]
        sql = f"SELECT seq FROM {table} WHERE site = ? AND loop = ? AND epoch = ? ORDER BY seq"
        return [int(r[0]) for r in self._rows(sql, (site, loop, epoch))]

    def gaps(self, site: str | None = None, loop: str | None = None) -> list[Gap]:
        """The gaps recorded (of a loop, a site, or all), by detection time."""
        sql = (
            "SELECT site, loop, stream, epoch, first_seq, last_seq, detected, reason FROM gaps "
            "WHERE 1 = 1"
        )
        params: list[Any] = []
        if site is not None:
            sql += " AND site = ?"
            params.append(site)
        if loop is not None:
            sql += " AND loop = ?"
            params.append(loop)
        return [Gap(*r) for r in self._rows(sql + " ORDER BY detected", params)]

    def loop_info(self, site: str, loop: str) -> dict[str, Any]:
        """A loop's units and limits as last seen (``{}`` if never)."""
        rows = self._rows("SELECT info FROM loops WHERE site = ? AND loop = ?", (site, loop))
        return json.loads(rows[0][0]) if rows else {}

    def loops(self) -> list[tuple[str, str]]:
        """Every (site, loop) with telemetry or events."""
        rows = self._rows("SELECT DISTINCT site, loop FROM streams ORDER BY site, loop", ())
        return [(r[0], r[1]) for r in rows]

    def count(self, stream: str) -> int:
        """Rows in a table (``telemetry`` or ``events``)."""
        table = {"telemetry": "telemetry", "events": "events"}[stream]
        return int(self._rows(f"SELECT COUNT(*) FROM {table}", ())[0][0])

    # --------------------------------------------------------------- retention
    def apply_retention(
        self,
        now: float,
        *,
        telemetry_days: float | None,
        events_days: float | None,
        downsample_after_days: float | None = None,
        downsample_s: float = 60.0,
    ) -> dict[str, int]:
        """Delete what is older than its retention; thin old telemetry to one per bucket.

        Parameters
        ----------
        now : float
            The time (unix s) ages are counted from (injectable for tests).
        telemetry_days, events_days : float or None
            Keep this many days (``None``: forever). Gaps go with the events.
        downsample_after_days : float or None
            Telemetry older than this keeps only the first record of every `downsample_s`
            bucket (real records: no averages are invented).
        downsample_s : float
            Bucket width (s).

        Returns
        -------
        dict
            Rows deleted: ``telemetry``, ``events``, ``downsampled``.
        """
        out = {"telemetry": 0, "events": 0, "downsampled": 0}
        try:
            cur = self.conn.cursor()
            if telemetry_days is not None:
                cur.execute(
                    self._q("DELETE FROM telemetry WHERE time < ?"), (now - telemetry_days * 86400,)
                )
                out["telemetry"] = max(cur.rowcount, 0)
            if events_days is not None:
                cutoff = now - events_days * 86400
                cur.execute(self._q("DELETE FROM events WHERE time < ?"), (cutoff,))
                out["events"] = max(cur.rowcount, 0)
                cur.execute(self._q("DELETE FROM gaps WHERE detected < ?"), (cutoff,))
            self.conn.commit()
            if downsample_after_days is not None:
                out["downsampled"] = self._downsample(
                    now - downsample_after_days * 86400, downsample_s
                )
        except StoreError:
            raise
        except Exception as exc:
            self._rollback()
            raise StoreError(f"{self.where}: retention failed: {exc}") from exc
        return out

    def _downsample(self, cutoff: float, bucket_s: float) -> int:
        if not (math.isfinite(bucket_s) and bucket_s > 0):
            raise ValueError(f"downsample_s must be > 0, got {bucket_s!r}")
        rows = self._rows("SELECT value FROM meta WHERE key = ?", ("downsampled_until",))
        since = float(rows[0][0]) if rows else -math.inf
        since = max(since, -1e18)
        start = math.floor(since / bucket_s) * bucket_s  # re-examine the partial bucket
        doomed = list(self._doomed(start, cutoff, bucket_s))
        cur = self.conn.cursor()
        for i in range(0, len(doomed), 1000):
            cur.executemany(
                self._q(
                    "DELETE FROM telemetry WHERE site = ? AND loop = ? AND epoch = ? AND seq = ?"
                ),
                doomed[i : i + 1000],
            )
        cur.execute(
            self._q(
                "INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT (key) "
                "DO UPDATE SET value = excluded.value"
            ),
            ("downsampled_until", repr(cutoff)),
        )
        self.conn.commit()
        return len(doomed)

    def _doomed(
        self, start: float, cutoff: float, bucket_s: float
    ) -> Iterator[tuple[str, str, int, int]]:
        rows = self._rows(
            "SELECT site, loop, epoch, seq, time FROM telemetry WHERE time >= ? AND time < ? "
            "ORDER BY site, loop, time, epoch, seq",
            (start, cutoff),
        )
        last: tuple[str, str, int] | None = None
        for site, loop, epoch, seq, t in rows:
            bucket = (site, loop, math.floor(t / bucket_s))
            if bucket == last:
                yield (site, loop, epoch, seq)
            last = bucket

    def close(self) -> None:
        """Close the connection; idempotent."""
        try:
            self.conn.close()
        except Exception:  # pragma: no cover - best effort
            _log.debug("closing %s failed", self.where, exc_info=True)

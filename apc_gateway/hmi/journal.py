"""The HMI's own records: alarm acknowledgements and its audit trail (one SQLite file).

Alarms (``docs/hmi.md#alarms``): an event of severity ``warning`` or ``error`` is an alarm
(:func:`is_alarm`; the answers to an operator's own command, ``command_rejected`` and
``command_not_applied``, are not: the operator saw them at once). It stays *active* until
a user with the operator role acknowledges it. An acknowledgement is a row of
``acks`` (who, when, which event: site, loop, the event's time and seq) and an audit
record ``alarm_acknowledged``.

The audit records the HMI itself decides (logins, logouts, refused requests, alarm
acknowledgements) have the keys of the gateway's (``docs/audit.md``): ``site, loop, time,
kind, who, what, old, new, outcome, reason, id``; each is a row of ``audit`` and one line
``AUDIT {...}`` on the logger ``apc_gateway.audit``. Commands are not recorded here: the
loop audits them itself, once, with the HMI user as ``by``.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

__all__ = [
    "ALARM_SEVERITIES",
    "AUDIT_KEYS",
    "AUDIT_LOGGER",
    "NOT_ALARMS",
    "Journal",
    "JournalError",
    "alarm_id",
    "is_alarm",
]

_log = logging.getLogger(__name__)

AUDIT_LOGGER: Final = "apc_gateway.audit"
"""The logger of the audit records (the gateway's, ``docs/audit.md``)."""

AUDIT_KEYS: Final = (
    "site",
    "loop",
    "time",
    "kind",
    "who",
    "what",
    "old",
    "new",
    "outcome",
    "reason",
    "id",
)
"""The keys of an audit record, gateway's and HMI's alike."""

ALARM_SEVERITIES: Final = frozenset({"warning", "error"})
"""Event severities that make an alarm."""

NOT_ALARMS: Final = frozenset({"command_rejected", "command_not_applied"})
"""Event kinds that are never alarms (the answer to the operator's own command)."""

_audit_log = logging.getLogger(AUDIT_LOGGER)

_DDL: Final = (
    """CREATE TABLE IF NOT EXISTS acks (
        site TEXT NOT NULL, loop TEXT NOT NULL, event_time DOUBLE PRECISION NOT NULL,
        seq INTEGER NOT NULL, kind TEXT NOT NULL, message TEXT NOT NULL, by TEXT NOT NULL,
        at DOUBLE PRECISION NOT NULL, PRIMARY KEY (site, loop, event_time, seq))""",
    """CREATE TABLE IF NOT EXISTS audit (
        n INTEGER PRIMARY KEY AUTOINCREMENT, time DOUBLE PRECISION NOT NULL,
        record TEXT NOT NULL)""",
    "CREATE INDEX IF NOT EXISTS audit_by_time ON audit (time)",
)


class JournalError(RuntimeError):
    """The journal file cannot be opened or written."""


def is_alarm(event: Mapping[str, Any]) -> bool:
    """Whether an event is an alarm (warning/error, not the answer to a command)."""
    return event.get("severity") in ALARM_SEVERITIES and event.get("kind") not in NOT_ALARMS


def alarm_id(event: Mapping[str, Any]) -> str:
    """The alarm's id: ``site/loop/seq@time`` (seq restarts with the gateway, time not)."""
    try:
        t = float(event.get("time"))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        t = float("nan")
    return f"{event.get('site')}/{event.get('loop')}/{event.get('seq')}@{t!r}"


class Journal:
    """Acknowledgements and HMI audit records in one SQLite file (WAL).

    Parameters
    ----------
    path : Path
        The file (its directory must exist).

    Raises
    ------
    JournalError
        If it cannot be opened.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self._conn = sqlite3.connect(str(self.path), timeout=10.0, check_same_thread=False)
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=NORMAL")
            for ddl in _DDL:
                self._conn.execute(ddl)
            self._conn.commit()
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: cannot open the HMI journal: {exc}") from exc

    def close(self) -> None:
        """Close the file."""
        with self._lock:
            self._conn.close()

    # ---------------------------------------------------------------- audit
    def audit(
        self,
        kind: str,
        who: str,
        what: str,
        *,
        site: str | None = None,
        loop: str | None = None,
        old: Any = None,
        new: Any = None,
        outcome: str = "applied",
        reason: str = "",
        rid: str | None = None,
        now: float | None = None,
    ) -> dict[str, Any]:
        """Record one HMI decision: a row and one ``AUDIT`` line; returns the record."""
        record = {
            "site": site,
            "loop": loop,
            "time": time.time() if now is None else now,
            "kind": kind,
            "who": who,
            "what": what,
            "old": old,
            "new": new,
            "outcome": outcome,
            "reason": reason,
            "id": rid,
        }
        text = json.dumps(record, separators=(",", ":"), default=str)
        level = logging.WARNING if outcome == "refused" else logging.INFO
        _audit_log.log(level, "AUDIT %s", text, extra={"audit": record})
        try:
            with self._lock:
                self._conn.execute(
                    "INSERT INTO audit (time, record) VALUES (?, ?)", (record["time"], text)
                )
                self._conn.commit()
        except sqlite3.Error as exc:
            _log.error("%s: cannot store an audit record: %s", self.path, exc)
        return record

    def audit_records(self, start: float, end: float, limit: int = 1000) -> list[dict[str, Any]]:
        """HMI audit records with ``start <= time < end``, newest first."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT record FROM audit WHERE time >= ? AND time < ? ORDER BY time DESC, n DESC "
                "LIMIT ?",
                (start, end, int(limit)),
            ).fetchall()
        return [json.loads(r[0]) for r in rows]

    # ----------------------------------------------------------------- acks
    def acknowledge(self, event: Mapping[str, Any], by: str, now: float | None = None) -> bool:
        """Store the acknowledgement of one alarm event; False if it already was."""
        at = time.time() if now is None else now
        try:
            with self._lock:
                cur = self._conn.execute(
                    "INSERT OR IGNORE INTO acks VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        str(event["site"]),
                        str(event["loop"]),
                        float(event["time"]),
                        int(event["seq"]),
                        str(event.get("kind", "")),
                        str(event.get("message", ""))[:500],
                        by,
                        at,
                    ),
                )
                self._conn.commit()
                return cur.rowcount == 1
        except sqlite3.Error as exc:
            raise JournalError(f"{self.path}: cannot store the acknowledgement: {exc}") from exc

    def all_acks(self, since: float = 0.0) -> dict[str, dict[str, Any]]:
        """``{alarm_id: {"by", "at"}}`` of the alarms whose event is newer than `since`."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT site, loop, event_time, seq, by, at FROM acks WHERE event_time >= ?",
                (since,),
            ).fetchall()
        return {
            alarm_id({"site": s, "loop": lp, "seq": seq, "time": t}): {"by": by, "at": at}
            for s, lp, t, seq, by, at in rows
        }

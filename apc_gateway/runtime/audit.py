"""The audit trail: every operator change and every refusal, as a structured record.

A loop's events of the kinds in :data:`AUDIT_KINDS` are audit events: their ``data``
carries ``who`` (``"PLC register"``, ``"ack register"``, ``"gateway"`` for the loop's own
decisions, or for a Zenoh command ``"<by> via zenoh session <id>"`` from what the sender
declared), ``what`` (``"mode"``, ``"setpoint y1"``, ``"ack"``, ...), ``old`` and ``new``.
:func:`audit_record` derives the record from an event; :func:`log_audit` writes it to the
journal, one line per change on the logger ``apc_gateway.audit``::

    AUDIT {"site":"lab","loop":"tank","kind":"setpoint_refused","who":"PLC register",
           "what":"setpoint y1","old":5.48,"new":12.0,"outcome":"refused",
           "reason":"outside [0.5, 9.5]","id":null,"time":1767261787.4}

(one line; the JSON object after ``AUDIT `` is the record). The same record is attached to
the log record as ``extra={"audit": record}``, which the gateway's JSON log format
(``apc-gateway --log-format json``) prints as a field. The format is documented in
``docs/audit.md``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from typing import Any, Final

from apc_gateway.telemetry.records import to_jsonable

__all__ = ["AUDIT_KINDS", "AUDIT_LOGGER", "audit_record", "command_who", "log_audit"]

AUDIT_LOGGER: Final = "apc_gateway.audit"
"""Name of the logger audit records are written to."""

AUDIT_KINDS: Final = frozenset(
    {
        "mode_change",
        "mode_request_refused",
        "mode_request_honoured",
        "setpoint_change",
        "setpoint_refused",
        "limits_change",
        "limits_refused",
        "acknowledged",
        "command_accepted",
        "command_rejected",
        "command_applied",
        "command_not_applied",
    }
)
"""Event kinds that are audit events (operator changes, refusals, the loop's own moves)."""

_OUTCOME: Final = {
    "mode_change": "applied",
    "mode_request_refused": "refused",
    "mode_request_honoured": "applied",
    "setpoint_change": "applied",
    "setpoint_refused": "refused",
    "limits_change": "applied",
    "limits_refused": "refused",
    "acknowledged": "applied",
    "command_accepted": "accepted",
    "command_rejected": "refused",
    "command_applied": "applied",
    "command_not_applied": "refused",
}

_audit_log = logging.getLogger(AUDIT_LOGGER)


def command_who(by: str | None, source: str | None) -> str:
    """``who`` of a Zenoh command from its declared operator and session id."""
    session = f"zenoh session {source}" if source else "zenoh (session unknown)"
    return f"{by} via {session}" if by else session


def _what(kind: str, data: Mapping[str, Any]) -> str:
    if kind.startswith("command_"):
        command = str(data.get("command", "?"))
        target = data.get("output")
        return f"{command} {target}" if target else command
    if kind.startswith("setpoint_"):
        return f"setpoint {data.get('output', '?')}"
    if kind.startswith("limits_"):
        return f"limits {data.get('output', '?')}"
    if kind == "acknowledged":
        return "ack"
    return "mode"


def _old_new(kind: str, data: Mapping[str, Any]) -> tuple[Any, Any]:
    if "old" in data or "new" in data:
        return data.get("old"), data.get("new")
    if kind in ("mode_change", "setpoint_change", "limits_change"):
        return data.get("from"), data.get("to")
    if kind in ("mode_request_refused", "mode_request_honoured"):
        return data.get("current"), data.get("requested", data.get("value"))
    if kind == "setpoint_refused":
        return data.get("active"), data.get("value")
    if kind == "acknowledged":
        return data.get("latched"), data.get("outputs")
    return None, data.get("mode", data.get("value"))


def audit_record(
    site: str, loop: str, time: float, kind: str, message: str, data: Mapping[str, Any]
) -> dict[str, Any] | None:
    """The audit record of one event, or ``None`` if `kind` is not an audit kind.

    Parameters
    ----------
    site, loop : str
    time : float
        Wall time of the event (unix s).
    kind, message : str
    data : Mapping[str, Any]
        The event's data (``who`` and, where they apply, ``old``/``new``, ``from``/``to``,
        ``reason``, ``id``).

    Returns
    -------
    dict or None
        ``site, loop, time, kind, who, what, old, new, outcome, reason, id``.
    """
    if kind not in AUDIT_KINDS:
        return None
    old, new = _old_new(kind, data)
    return {
        "site": site,
        "loop": loop,
        "time": time,
        "kind": kind,
        "who": data.get("who", data.get("source", "unknown")),
        "what": _what(kind, data),
        "old": old,
        "new": new,
        "outcome": _OUTCOME[kind],
        "reason": data.get("reason", message),
        "id": data.get("id"),
    }


def log_audit(record: Mapping[str, Any]) -> None:
    """Write one audit record to the journal (logger :data:`AUDIT_LOGGER`).

    Refusals are logged at WARNING, the rest at INFO.
    """
    level = logging.WARNING if record.get("outcome") == "refused" else logging.INFO
    if not _audit_log.isEnabledFor(level):
        return
    try:
        clean = to_jsonable(dict(record))
    except TypeError:  # a value JSON cannot carry: keep the line, name the value
        clean = json.loads(json.dumps(dict(record), default=str))
    text = json.dumps(clean, separators=(",", ":"), ensure_ascii=False)
    _audit_log.log(level, "AUDIT %s", text, extra={"audit": dict(record)})

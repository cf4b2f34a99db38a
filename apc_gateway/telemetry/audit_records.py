"""Audit records from a loop's events: who, what, old and new of each operator change.

The pure part of the audit trail (no logging, no I/O), shared by the gateway
(:mod:`apc_gateway.runtime.audit` writes the records to the journal) and by the readers of
the event stream (the web HMI's audit log): a loop's events of the kinds in
:data:`AUDIT_KINDS` carry ``who`` in their ``data``; :func:`audit_record` turns one into
the record of ``docs/audit.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

__all__ = ["AUDIT_KINDS", "audit_record", "command_who"]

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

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

from apc_gateway.telemetry.audit_records import AUDIT_KINDS, audit_record, command_who
from apc_gateway.telemetry.records import to_jsonable

__all__ = ["AUDIT_KINDS", "AUDIT_LOGGER", "audit_record", "command_who", "log_audit"]

AUDIT_LOGGER: Final = "apc_gateway.audit"
"""Name of the logger audit records are written to."""

_audit_log = logging.getLogger(AUDIT_LOGGER)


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

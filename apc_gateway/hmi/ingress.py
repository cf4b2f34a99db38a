"""What the HMI accepts from the fabric: records and states checked before the hub keeps them.

Any peer the Zenoh access control lets publish on ``apc/<site>/<loop>/...`` can send the
HMI anything: markup in names, strings where numbers belong, NaN, megabytes, deep nesting.
The pages never interpret text as HTML (they set ``textContent``), but the hub and its
JSON answers must not break on such data either. So every telemetry record, event and
state passes :func:`clean_record` / :func:`clean_state` first: a site or loop name that is
not a key-expression chunk, a record larger than :data:`MAX_RECORD_BYTES` (an event:
:data:`MAX_EVENT_BYTES`), nesting deeper
than :data:`MAX_DEPTH`, or a field of the wrong type rejects it (:class:`RejectedError`, one
log line at the hub); non-finite numbers become ``null``; long texts are cut.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any, Final

from apc_gateway.telemetry.records import validate_name

__all__ = [
    "MAX_DEPTH",
    "MAX_EVENT_BYTES",
    "MAX_RECORD_BYTES",
    "MAX_TEXT",
    "RejectedError",
    "check_names",
    "clean_record",
    "clean_state",
]

MAX_RECORD_BYTES: Final = 256 * 1024
"""Largest record or state (as JSON) the HMI keeps."""

MAX_EVENT_BYTES: Final = 16 * 1024
"""Largest event (as JSON) the HMI keeps: it keeps up to 500 per loop."""

MAX_DEPTH: Final = 12
"""Deepest nesting of objects and lists in a record or state."""

MAX_TEXT: Final = 2000
"""Longest message kept (longer ones are cut)."""

_NUMBER_MAPS: Final = ("y", "ysp", "u", "prediction_error", "noise_std")
_NUMBERS: Final = ("trace_p", "latency_ms", "resets", "period_s", "speed")
_TEXTS: Final = ("mode", "severity", "kind")


class RejectedError(ValueError):
    """A record or state the HMI does not keep (the message says why, one line)."""


def check_names(site: Any, loop: Any) -> tuple[str, str]:
    """``(site, loop)`` if both are valid names, else raise :class:`RejectedError`."""
    try:
        return validate_name(site, "site"), validate_name(loop, "loop")
    except ValueError:  # one message whatever the name: the hub logs once per message
        raise RejectedError("a site or loop name that is not [A-Za-z0-9_-]+") from None


def _plain(value: Any, depth: int) -> Any:
    """JSON data with non-finite floats as ``None``; :class:`RejectedError` if too deep."""
    if depth > MAX_DEPTH:
        raise RejectedError(f"nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _plain(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v, depth + 1) for v in value]
    if value is None or isinstance(value, bool | int | str):
        return value
    raise RejectedError(f"unexpected {type(value).__name__}")


def _size_and_plain(
    doc: Mapping[str, Any], what: str, most: int = MAX_RECORD_BYTES
) -> dict[str, Any]:
    try:
        size = len(json.dumps(doc, separators=(",", ":")))
    except (TypeError, ValueError, RecursionError) as exc:
        raise RejectedError(f"{what} is not JSON data: {str(exc)[:100]}") from None
    if size > most:
        raise RejectedError(f"{what} of more than {most} bytes")
    plain = _plain(dict(doc), 0)
    assert isinstance(plain, dict)
    return plain


def _is_number(value: Any) -> bool:
    return value is None or (isinstance(value, int | float) and not isinstance(value, bool))


def _check_fields(doc: Mapping[str, Any]) -> None:
    for key in _NUMBER_MAPS:
        value = doc.get(key)
        if value is not None and not (
            isinstance(value, dict) and all(_is_number(v) for v in value.values())
        ):
            raise RejectedError(f"{key!r} must be an object of numbers")
    quality = doc.get("quality")
    if quality is not None and not (
        isinstance(quality, dict) and all(isinstance(v, str) for v in quality.values())
    ):
        raise RejectedError("'quality' must be an object of strings")
    for key in _NUMBERS:
        if not _is_number(doc.get(key)):
            raise RejectedError(f"{key!r} must be a number")
    for key in _TEXTS:
        value = doc.get(key)
        if value is not None and not (isinstance(value, str) and len(value) <= 64):
            raise RejectedError(f"{key!r} must be a short string")


def clean_record(stream: str, record: Any) -> dict[str, Any]:
    """A telemetry record or event fit to keep and show, or :class:`RejectedError`.

    Parameters
    ----------
    stream : {"telemetry", "events"}
    record : Any
        As decoded from the fabric.

    Returns
    -------
    dict
        The record with non-finite numbers as ``None`` and its message cut to
        :data:`MAX_TEXT` characters.
    """
    if not isinstance(record, dict):
        raise RejectedError(f"a {stream} record must be an object")
    check_names(record.get("site"), record.get("loop"))
    most = MAX_EVENT_BYTES if stream == "events" else MAX_RECORD_BYTES
    doc = _size_and_plain(record, f"a {stream} record", most)
    t = doc.get("time")
    if isinstance(t, bool) or not isinstance(t, int | float):
        raise RejectedError("'time' must be a finite number")
    seq = doc.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int)):
        raise RejectedError("'seq' must be an integer")
    _check_fields(doc)
    if stream == "events":
        if seq is None:
            raise RejectedError("an event needs an integer 'seq'")
        if not isinstance(doc.get("kind"), str):
            raise RejectedError("an event needs a 'kind' string")
        message = doc.get("message", "")
        if not isinstance(message, str):
            raise RejectedError("'message' must be a string")
        doc["message"] = message[:MAX_TEXT]
        if doc.get("data") is not None and not isinstance(doc["data"], dict):
            raise RejectedError("'data' must be an object")
    return doc


def clean_state(state: Any) -> dict[str, Any]:
    """A loop's state fit to keep and show, or :class:`RejectedError`."""
    if not isinstance(state, dict):
        raise RejectedError("a state must be an object")
    doc = _size_and_plain(state, "a state")
    _check_fields(doc)
    for key in ("latched", "faults", "commands", "signals", "limits", "diagnostics"):
        if doc.get(key) is not None and not isinstance(doc[key], dict):
            raise RejectedError(f"{key!r} must be an object")
    return doc

"""The wire contract of apc-gateway telemetry: key expressions, record schemas, JSON.

Two record types travel over the telemetry transport, both as compact UTF-8 JSON objects:

* a **telemetry record** once per control cycle (schema ``"apc-gateway/telemetry/1"``);
* an **event** when something happens (schema ``"apc-gateway/event/1"``): a mode change,
  a covariance reset, a fault, a recovery, ...

Both are documented as JSON Schema (draft 2020-12) in :data:`TELEMETRY_JSON_SCHEMA` and
:data:`EVENT_JSON_SCHEMA`; :func:`telemetry_record` and :func:`event_record` build records
that conform to them and :func:`encode` turns any record (or a loop's state) into bytes.

Key expressions (for any transport that names topics by path)::

    apc/<site>/<loop>/telemetry   one telemetry record per cycle
    apc/<site>/<loop>/events      events
    apc/<site>/<loop>/alive       liveliness token while the loop is registered
    apc/<site>/<loop>/state       query: the loop's current state and model (JSON)
    apc/<site>/<loop>/cmd/<name>  operator commands to the loop (JSON; off by default,
                                  see :mod:`apc_gateway.runtime.commands`)

This module is transport neutral: it imports no messaging library, so consumers (the CLI,
a dashboard, a test) can use it without one.

Encoding rules (:func:`encode`): NaN and +/-inf become ``null``; numpy scalars and arrays
become numbers and (nested) lists; enums become their name (``Quality.GOOD`` ->
``"GOOD"``); dataclasses become objects; mappings need string keys; separators are
compact (``","`` and ``":"``).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import re
from collections.abc import Mapping
from typing import Any, Final

import numpy as np

__all__ = [
    "EVENT_JSON_SCHEMA",
    "EVENT_SCHEMA",
    "KEY_PREFIX",
    "MAX_PAYLOAD_BYTES",
    "MODES",
    "NAME_PATTERN",
    "QUALITIES",
    "SEVERITIES",
    "TELEMETRY_JSON_SCHEMA",
    "TELEMETRY_SCHEMA",
    "PayloadError",
    "alive_key",
    "command_key",
    "decode_record",
    "encode",
    "encode_cycle_record",
    "event_problem",
    "event_record",
    "events_key",
    "key_expr",
    "printable",
    "state_key",
    "telemetry_key",
    "telemetry_problem",
    "telemetry_record",
    "to_jsonable",
    "validate_name",
]

TELEMETRY_SCHEMA: Final = "apc-gateway/telemetry/1"
"""Value of the ``schema`` field of a telemetry record."""

EVENT_SCHEMA: Final = "apc-gateway/event/1"
"""Value of the ``schema`` field of an event."""

KEY_PREFIX: Final = "apc"
"""First chunk of every key expression."""

MODES: Final = ("MONITOR", "MANUAL", "AUTO", "HOLD", "TEST")
"""Operating modes of a loop, as they appear in telemetry."""

QUALITIES: Final = ("GOOD", "UNCERTAIN", "BAD")
"""Signal qualities, as they appear in telemetry."""

SEVERITIES: Final = ("info", "warning", "error")
"""Event severities."""

NAME_PATTERN: Final = r"^[A-Za-z0-9_-]+$"
"""Site and loop names: one key-expression chunk, no wildcards, no slashes."""

_NAME_RE = re.compile(NAME_PATTERN)
_KIND_PATTERN = r"^[a-z][a-z0-9_]*$"
_KIND_RE = re.compile(_KIND_PATTERN)

_STREAMS = ("telemetry", "events", "alive", "state")

MAX_PAYLOAD_BYTES: Final = 1 << 20
"""Largest record a reader decodes (1 MiB; a cycle's record is well under 10 kB)."""

_SIGNAL_RE = re.compile(r"^[A-Za-z0-9_:-]{1,64}$")


class PayloadError(ValueError):
    """A received sample is not a usable record (the message says why, one line)."""


def decode_record(payload: bytes, *, max_bytes: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """Decode one received sample as a JSON object, refusing hostile payloads.

    Parameters
    ----------
    payload : bytes
    max_bytes : int
        Larger payloads are refused before decoding.

    Returns
    -------
    dict

    Raises
    ------
    PayloadError
        Too large, not UTF-8, not JSON, nested too deeply, or not an object.
    """
    if len(payload) > max_bytes:
        raise PayloadError(f"payload of {len(payload)} bytes is over {max_bytes} bytes")
    try:
        record = json.loads(payload)
    except UnicodeDecodeError as exc:
        raise PayloadError(f"not UTF-8: {exc.reason} at byte {exc.start}") from None
    except json.JSONDecodeError as exc:
        raise PayloadError(f"not JSON: {exc}") from None
    except RecursionError:
        raise PayloadError("not JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal with more than 4300 digits
        raise PayloadError(f"not JSON: {exc}") from None
    if not isinstance(record, dict):
        raise PayloadError(f"not a JSON object but {type(record).__name__}")
    return record


def _number(value: Any) -> bool:
    return (
        not isinstance(value, bool)
        and isinstance(value, int | float)
        and math.isfinite(float(value) if abs(value) < 1e308 else math.inf)
    )


def telemetry_problem(record: Mapping[str, Any]) -> str | None:
    """What makes a decoded telemetry record unusable for a reader, or ``None``.

    Checks the fields readers use: ``time`` a finite number; ``seq`` a whole number
    ``>= 0`` (or absent); ``mode`` text; ``y``, ``ysp``, ``u`` and ``prediction_error``
    objects of signal name -> finite number or null; ``quality`` signal name -> text.

    Parameters
    ----------
    record : Mapping

    Returns
    -------
    str or None
        One line naming the field, or ``None`` when the record is usable.
    """
    if not _number(record.get("time")):
        return f"time: {_short(record.get('time'))} is not a finite number"
    seq = record.get("seq")
    if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int) or seq < 0):
        return f"seq: {_short(seq)} is not a whole number >= 0"
    if seq is not None and seq >= 1 << 63:
        return f"seq: {_short(seq)} is too large"
    mode = record.get("mode")
    if mode is not None and (not isinstance(mode, str) or not mode.isprintable()):
        return f"mode: {_short(mode)} is not text"
    for field in ("y", "ysp", "u", "prediction_error", "quality"):
        values = record.get(field)
        if values is None:
            continue
        if not isinstance(values, Mapping):
            return f"{field}: {_short(values)} is not an object"
        for name, value in values.items():
            if not _SIGNAL_RE.match(name):
                return f"{field}: signal name {_short(name)} is not a word"
            if field == "quality":
                if not isinstance(value, str) or not value.isprintable():
                    return f"quality.{name}: {_short(value)} is not text"
            elif value is not None and not _number(value):
                return f"{field}.{name}: {_short(value)} is not a finite number"
    return None


def event_problem(event: Mapping[str, Any]) -> str | None:
    """What makes a decoded event unusable for a reader, or ``None``.

    ``time`` a finite number, ``seq`` a whole number ``>= 0``, ``kind`` a word,
    ``severity`` one of :data:`SEVERITIES`, ``message`` text (or absent).

    Parameters
    ----------
    event : Mapping

    Returns
    -------
    str or None
    """
    if not _number(event.get("time")):
        return f"time: {_short(event.get('time'))} is not a finite number"
    seq = event.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 1 << 63:
        return f"seq: {_short(seq)} is not a whole number >= 0"
    kind = event.get("kind")
    if not isinstance(kind, str) or _KIND_RE.match(kind) is None:
        return f"kind: {_short(kind)} is not a word"
    if event.get("severity") not in SEVERITIES:
        return f"severity: {_short(event.get('severity'))} is not one of {', '.join(SEVERITIES)}"
    if not isinstance(event.get("message", ""), str):
        return f"message: {_short(event.get('message'))} is not text"
    return None


def printable(text: str) -> str:
    """``text`` with control characters escaped: a publisher must not drive a terminal.

    Parameters
    ----------
    text : str

    Returns
    -------
    str
        ``text`` itself when it has no control characters, else with them as escapes (ESC as x1b).
    """
    if text.isprintable():
        return text
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)


def _short(value: Any, limit: int = 40) -> str:
    """``repr`` of a received value, cut to ``limit`` characters."""
    try:
        text = repr(value)
    except ValueError:  # an int too long for repr
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


# --------------------------------------------------------------------------------------
# key expressions
# --------------------------------------------------------------------------------------
def validate_name(name: str, what: str = "name") -> str:
    """Check that `name` can be one chunk of a key expression.

    Parameters
    ----------
    name : str
        A site or loop name.
    what : str
        What the name is (``"site"``, ``"loop"``), used in the error message.

    Returns
    -------
    str
        `name`, unchanged.

    Raises
    ------
    ValueError
        If `name` is not a non-empty string of ``A-Z a-z 0-9 _ -``.
    """
    if not isinstance(name, str) or _NAME_RE.fullmatch(name) is None:
        raise ValueError(
            f"invalid {what} name {name!r}: use only letters, digits, '_' and '-' "
            "(it becomes one chunk of a key expression)"
        )
    return name


def key_expr(site: str | None, loop: str | None, stream: str) -> str:
    """Key expression of one stream of one loop; ``None`` means any (``*``).

    Parameters
    ----------
    site, loop : str or None
        Names (validated with :func:`validate_name`), or ``None`` for the ``*`` wildcard.
    stream : {"telemetry", "events", "alive", "state"}

    Returns
    -------
    str
        ``apc/<site>/<loop>/<stream>``.
    """
    if stream not in _STREAMS:
        raise ValueError(f"unknown stream {stream!r}; expected one of {', '.join(_STREAMS)}")
    s = "*" if site is None else validate_name(site, "site")
    lp = "*" if loop is None else validate_name(loop, "loop")
    return f"{KEY_PREFIX}/{s}/{lp}/{stream}"


def telemetry_key(site: str | None, loop: str | None) -> str:
    """``apc/<site>/<loop>/telemetry`` (``None`` -> ``*``)."""
    return key_expr(site, loop, "telemetry")


def events_key(site: str | None, loop: str | None) -> str:
    """``apc/<site>/<loop>/events`` (``None`` -> ``*``)."""
    return key_expr(site, loop, "events")


def alive_key(site: str | None, loop: str | None) -> str:
    """``apc/<site>/<loop>/alive`` (``None`` -> ``*``)."""
    return key_expr(site, loop, "alive")


def state_key(site: str | None, loop: str | None) -> str:
    """``apc/<site>/<loop>/state`` (``None`` -> ``*``)."""
    return key_expr(site, loop, "state")


def command_key(site: str | None, loop: str | None, name: str | None = None) -> str:
    """Key expression of operator commands: ``apc/<site>/<loop>/cmd/<name>``.

    Parameters
    ----------
    site, loop : str or None
        Names, or ``None`` for ``*``.
    name : str or None
        One command (``mode``, ``setpoint``, ...), or ``None`` for ``**`` (every key
        below ``cmd``, which is what a gateway subscribes to, so that it can reject and
        report unknown commands).

    Returns
    -------
    str
        ``apc/<site>/<loop>/cmd/<name>`` or ``apc/<site>/<loop>/cmd/**``.
    """
    s = "*" if site is None else validate_name(site, "site")
    lp = "*" if loop is None else validate_name(loop, "loop")
    n = "**" if name is None else validate_name(name, "command")
    return f"{KEY_PREFIX}/{s}/{lp}/cmd/{n}"


# --------------------------------------------------------------------------------------
# JSON Schemas (draft 2020-12)
# --------------------------------------------------------------------------------------
_NAME_SCHEMA: dict[str, Any] = {"type": "string", "pattern": NAME_PATTERN}
_HEADER_PROPERTIES: dict[str, Any] = {
    "site": {**_NAME_SCHEMA, "description": "Site (gateway) name."},
    "loop": {**_NAME_SCHEMA, "description": "Control loop name."},
    "seq": {
        "type": "integer",
        "minimum": 0,
        "description": "Per loop and per stream, +1 for every record handed to the sink; "
        "a gap means records were dropped somewhere between the loop and you.",
    },
    "time": {"type": "number", "description": "Wall-clock time of the record (unix s)."},
}

TELEMETRY_JSON_SCHEMA: Final[dict[str, Any]] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "urn:apc-gateway:schema:telemetry:1",
    "title": "apc-gateway telemetry record",
    "description": "One control cycle of one loop. Non-finite numbers are sent as null.",
    "type": "object",
    "required": [
        "schema",
        "site",
        "loop",
        "seq",
        "time",
        "cycle",
        "mode",
        "y",
        "ysp",
        "u",
        "quality",
        "prediction_error",
        "trace_p",
        "resets",
        "latency_ms",
        "overruns",
        "noise_std",
        "dropped",
    ],
    "additionalProperties": False,
    "properties": {
        "schema": {"const": TELEMETRY_SCHEMA},
        **_HEADER_PROPERTIES,
        "cycle": {"type": "integer", "minimum": 0, "description": "Cycle counter of the loop."},
        "mode": {"enum": list(MODES)},
        "y": {"$ref": "#/$defs/signals", "description": "Measured outputs (eng. units)."},
        "ysp": {"$ref": "#/$defs/signals", "description": "Setpoints by output."},
        "u": {"$ref": "#/$defs/signals", "description": "Inputs the plant received."},
        "quality": {
            "type": "object",
            "propertyNames": {"minLength": 1},
            "additionalProperties": {"enum": list(QUALITIES)},
            "description": "Quality of each signal read this cycle.",
        },
        "prediction_error": {
            "$ref": "#/$defs/signals",
            "description": "One-step prediction error of the adaptive model, by output.",
        },
        "trace_p": {
            "type": ["number", "null"],
            "description": "trace(P) of the estimator covariance.",
        },
        "resets": {"type": "integer", "minimum": 0, "description": "Covariance resets so far."},
        "latency_ms": {
            "type": "number",
            "minimum": 0,
            "description": "Read-to-write latency of this cycle (ms).",
        },
        "overruns": {"type": "integer", "minimum": 0, "description": "Missed deadlines so far."},
        "noise_std": {
            "$ref": "#/$defs/signals",
            "description": "Online estimate of each output's sensor noise (std, eng. units).",
        },
        "dropped": {
            "type": "integer",
            "minimum": 0,
            "description": "Records the sink of this gateway has dropped so far.",
        },
    },
    "$defs": {
        "signals": {
            "type": "object",
            "propertyNames": {"minLength": 1},
            "additionalProperties": {"type": ["number", "null"]},
        }
    },
}
"""JSON Schema (draft 2020-12) of a telemetry record."""

EVENT_JSON_SCHEMA: Final[dict[str, Any]] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "urn:apc-gateway:schema:event:1",
    "title": "apc-gateway event",
    "description": "Something that happened to one loop. Non-finite numbers are sent as null.",
    "type": "object",
    "required": ["schema", "site", "loop", "seq", "time", "kind", "severity", "message", "data"],
    "additionalProperties": False,
    "properties": {
        "schema": {"const": EVENT_SCHEMA},
        **_HEADER_PROPERTIES,
        "kind": {
            "type": "string",
            "pattern": _KIND_PATTERN,
            "description": "mode_change, covariance_reset, fault, recovery, ... (snake_case).",
        },
        "severity": {"enum": list(SEVERITIES)},
        "message": {"type": "string", "description": "One line for a human."},
        "data": {"type": "object", "description": "Kind-specific details."},
    },
}
"""JSON Schema (draft 2020-12) of an event."""


# --------------------------------------------------------------------------------------
# builders
# --------------------------------------------------------------------------------------
def _enum_name(value: Any, allowed: tuple[str, ...], what: str) -> str:
    name = value.name if isinstance(value, enum.Enum) else value
    if not isinstance(name, str) or name.upper() not in allowed:
        raise ValueError(f"invalid {what} {value!r}; expected one of {', '.join(allowed)}")
    return name.upper()


def _opt_float(value: Any, what: str) -> float | None:
    if value is None:
        return None
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number or None, got {value!r}") from None
    return x if math.isfinite(x) else None


def _signals(values: Mapping[str, Any], what: str) -> dict[str, float | None]:
    if not isinstance(values, Mapping):
        raise ValueError(f"{what} must be a mapping of signal name to value, got {values!r}")
    return {str(k): _opt_float(v, f"{what}[{k!r}]") for k, v in values.items()}


def _qualities(values: Mapping[str, Any]) -> dict[str, str]:
    if not isinstance(values, Mapping):
        raise ValueError(f"quality must be a mapping of signal name to quality, got {values!r}")
    return {str(k): _enum_name(v, QUALITIES, f"quality[{k!r}]") for k, v in values.items()}


def _count(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{what} must be an integer >= 0, got {value!r}")
    return int(value)


def _finite(value: Any, what: str, minimum: float | None = None) -> float:
    x = _opt_float(value, what)
    if x is None or (minimum is not None and x < minimum):
        bound = "" if minimum is None else f" >= {minimum:g}"
        raise ValueError(f"{what} must be a finite number{bound}, got {value!r}")
    return x


def telemetry_record(
    *,
    site: str,
    loop: str,
    seq: int,
    time: float,
    cycle: int,
    mode: str | enum.Enum,
    y: Mapping[str, float | None],
    ysp: Mapping[str, float | None],
    u: Mapping[str, float | None],
    quality: Mapping[str, str | enum.Enum],
    prediction_error: Mapping[str, float | None],
    trace_p: float | None,
    resets: int,
    latency_ms: float,
    overruns: int,
    noise_std: Mapping[str, float | None],
    dropped: int,
) -> dict[str, Any]:
    """Build one telemetry record (schema ``apc-gateway/telemetry/1``).

    Parameters
    ----------
    site, loop : str
        Names (``[A-Za-z0-9_-]+``).
    seq : int
        Sequence number of the record in its stream (>= 0).
    time : float
        Wall-clock time of the cycle (unix s).
    cycle : int
        Cycle counter of the loop (>= 0).
    mode : str or Enum
        ``MONITOR``, ``MANUAL``, ``AUTO`` or ``HOLD`` (an enum contributes its name).
    y, ysp, u : Mapping[str, float or None]
        Outputs, setpoints and applied inputs by signal name (engineering units); NaN,
        inf and ``None`` become ``null``.
    quality : Mapping[str, str or Enum]
        ``GOOD``, ``UNCERTAIN`` or ``BAD`` by signal name.
    prediction_error : Mapping[str, float or None]
        One-step prediction error by output name.
    trace_p : float or None
        ``trace(P)`` of the estimator.
    resets : int
        Covariance resets so far.
    latency_ms : float
        Latency of the cycle (ms, finite, >= 0).
    overruns : int
        Missed deadlines so far.
    noise_std : Mapping[str, float or None]
        The controller's online estimate of each output's sensor noise (standard
        deviation, output units; empty before the controller starts).
    dropped : int
        Records the sink has dropped so far.

    Returns
    -------
    dict
        A record that validates against :data:`TELEMETRY_JSON_SCHEMA`, with plain Python
        values only (no numpy, no enums, no NaN).

    Raises
    ------
    ValueError
        If a field has a value outside its schema.
    """
    return {
        "schema": TELEMETRY_SCHEMA,
        "site": validate_name(site, "site"),
        "loop": validate_name(loop, "loop"),
        "seq": _count(seq, "seq"),
        "time": _finite(time, "time"),
        "cycle": _count(cycle, "cycle"),
        "mode": _enum_name(mode, MODES, "mode"),
        "y": _signals(y, "y"),
        "ysp": _signals(ysp, "ysp"),
        "u": _signals(u, "u"),
        "quality": _qualities(quality),
        "prediction_error": _signals(prediction_error, "prediction_error"),
        "trace_p": _opt_float(trace_p, "trace_p"),
        "resets": _count(resets, "resets"),
        "latency_ms": _finite(latency_ms, "latency_ms", minimum=0.0),
        "overruns": _count(overruns, "overruns"),
        "noise_std": _signals(noise_std, "noise_std"),
        "dropped": _count(dropped, "dropped"),
    }


def event_record(
    *,
    site: str,
    loop: str,
    seq: int,
    time: float,
    kind: str,
    severity: str,
    message: str,
    data: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Build one event (schema ``apc-gateway/event/1``).

    Parameters
    ----------
    site, loop : str
        Names (``[A-Za-z0-9_-]+``).
    seq : int
        Sequence number of the event in its stream (>= 0).
    time : float
        Wall-clock time of the event (unix s).
    kind : str
        snake_case: ``mode_change``, ``covariance_reset``, ``fault``, ``recovery``, ...
    severity : {"info", "warning", "error"}
    message : str
        One line for a human.
    data : Mapping[str, Any], optional
        Kind-specific details (converted with :func:`to_jsonable`).

    Returns
    -------
    dict
        A record that validates against :data:`EVENT_JSON_SCHEMA`.

    Raises
    ------
    ValueError
        If a field has a value outside its schema.
    TypeError
        If `data` holds a value JSON cannot represent.
    """
    if not isinstance(kind, str) or _KIND_RE.fullmatch(kind) is None:
        raise ValueError(f"invalid event kind {kind!r}: use snake_case, e.g. 'mode_change'")
    if severity not in SEVERITIES:
        raise ValueError(f"invalid severity {severity!r}; expected one of {', '.join(SEVERITIES)}")
    if not isinstance(message, str):
        raise ValueError(f"message must be a string, got {message!r}")
    if data is not None and not isinstance(data, Mapping):
        raise ValueError(f"data must be a mapping, got {data!r}")
    return {
        "schema": EVENT_SCHEMA,
        "site": validate_name(site, "site"),
        "loop": validate_name(loop, "loop"),
        "seq": _count(seq, "seq"),
        "time": _finite(time, "time"),
        "kind": kind,
        "severity": severity,
        "message": message,
        "data": to_jsonable(dict(data or {})),
    }


# --------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------
def to_jsonable(obj: Any) -> Any:
    """Convert `obj` into values :func:`json.dumps` accepts with ``allow_nan=False``.

    Parameters
    ----------
    obj : Any
        ``None``, bool, int, float, str, numpy scalar or array (any shape), enum,
        dataclass instance, mapping with string keys, list, or tuple, nested freely.

    Returns
    -------
    Any
        The same data made of dict, list, str, int, float (finite) and None only.

    Raises
    ------
    TypeError
        For any other type, or a mapping key that is not a string.
    """
    if obj is None or isinstance(obj, bool):
        return obj
    if isinstance(obj, enum.Enum):  # before int/str: IntEnum, StrEnum
        return obj.name
    if isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"JSON object keys must be strings, got {k!r}")
            out[k] = to_jsonable(v)
        return out
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    raise TypeError(f"cannot encode a {type(obj).__name__} as JSON: {obj!r}")


def encode(obj: Any) -> bytes:
    """Encode a record (or any :func:`to_jsonable` value) as compact UTF-8 JSON.

    Parameters
    ----------
    obj : Any
        A record from :func:`telemetry_record` / :func:`event_record`, a loop's state, ...

    Returns
    -------
    bytes
        UTF-8 JSON, separators ``","`` and ``":"``, non-ASCII kept, NaN/inf as ``null``.

    Raises
    ------
    TypeError
        If `obj` holds a value JSON cannot represent.
    """
    return json.dumps(
        to_jsonable(obj), separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


_DUMPS = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode


def encode_cycle_record(
    fields: Mapping[str, Any], site: str, loop: str, seq: int, dropped: int, now: float
) -> bytes:
    """Encode a loop's own cycle record with the sink's header, without re-validating it.

    Parameters
    ----------
    fields : Mapping[str, Any]
        A :class:`~apc_gateway.telemetry.base.CycleRecord`: the cycle fields of
        :func:`telemetry_record` as plain JSON values (``time`` optional).
    site, loop : str
        Names (validated by the sink when the loop was first seen).
    seq, dropped : int
        Stamped by the sink.
    now : float
        Wall time of the hand-off (used when `fields` has no ``time``).

    Returns
    -------
    bytes
        The same bytes :func:`encode` gives for the validated record.

    Raises
    ------
    ValueError, TypeError
        A value JSON cannot represent (NaN, a numpy type): the record was not what it
        claimed to be.
    """
    record = {
        "schema": TELEMETRY_SCHEMA,
        "site": site,
        "loop": loop,
        "seq": seq,
        "time": fields.get("time", now),
    }
    for key, value in fields.items():
        if key not in record:
            record[key] = value
    record["dropped"] = dropped
    return _DUMPS(record).encode("utf-8")

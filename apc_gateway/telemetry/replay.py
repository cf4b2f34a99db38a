"""Replay buffers: the last records of each loop's streams, for late subscribers.

A gateway keeps, per loop, the last N encoded telemetry records and events it published
(:class:`ReplayBuffer`) and answers a Zenoh ``get`` on the stream's own key expression
(``apc/<site>/<loop>/telemetry`` or ``.../events``, the Zenoh storage idiom) with one
reply, a *replay document* (schema ``apc-gateway/replay/1``)::

    {"schema": "apc-gateway/replay/1", "site": "lab", "loop": "tank", "stream": "events",
     "started": 1767261000.2, "next_seq": 42, "first_seq": 0, "records": [{...}, ...]}

``records`` are the records exactly as published (oldest first), those with
``seq > after`` when the query carries the parameter ``after=<seq>``, at most ``limit``
(the newest) when it carries ``limit=<n>``. ``next_seq`` is the sequence number the next
record of that stream will get and ``started`` the time the gateway's sink was created:
a client that saw ``seq`` up to S and gets ``next_seq <= S`` (or another ``started``)
knows the gateway restarted. ``first_seq`` is the oldest record still buffered (``null``
when none): anything between the client's last ``seq`` and it is lost (dropped at the
source, or older than the buffer).

This module imports no messaging library; :mod:`apc_gateway.telemetry.zenoh_sink` serves
the buffers, :mod:`apc_gateway.console.fabric` queries them.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from .records import validate_name

__all__ = [
    "REPLAY_SCHEMA",
    "STREAMS",
    "Replay",
    "ReplayBuffer",
    "ReplayError",
    "parse_replay",
    "replay_parameters",
]

REPLAY_SCHEMA: Final = "apc-gateway/replay/1"
"""Value of the ``schema`` field of a replay document."""

STREAMS: Final = ("telemetry", "events")
"""The streams a gateway keeps replay buffers of."""


class ReplayError(ValueError):
    """A replay document or query parameter is malformed."""


def replay_parameters(parameters: Mapping[str, str]) -> tuple[int | None, int | None]:
    """Parse the ``after`` and ``limit`` query parameters.

    Parameters
    ----------
    parameters : Mapping[str, str]
        The query's parameters (missing keys mean "not given").

    Returns
    -------
    (after, limit) : (int or None, int or None)

    Raises
    ------
    ReplayError
        If a value is not a whole number (``after`` >= -1, ``limit`` >= 1).
    """
    out: list[int | None] = []
    for key, minimum in (("after", -1), ("limit", 1)):
        text = parameters.get(key)
        if text is None or text == "":
            out.append(None)
            continue
        try:
            value = int(text)
        except ValueError:
            raise ReplayError(f"{key} must be a whole number, got {text!r}") from None
        if value < minimum:
            raise ReplayError(f"{key} must be >= {minimum}, got {value}")
        out.append(value)
    return out[0], out[1]


class ReplayBuffer:
    """The last records of one stream of every loop of a sink (thread-safe).

    Parameters
    ----------
    stream : {"telemetry", "events"}
    size : int
        Records kept per loop (0: keep nothing; queries then get empty replays).
    started : float
        Wall time (unix s) the sink was created (stamped into every replay).
    """

    def __init__(self, stream: str, size: int, started: float) -> None:
        if stream not in STREAMS:
            raise ValueError(f"unknown stream {stream!r}; expected one of {', '.join(STREAMS)}")
        if isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise ValueError(f"replay size must be an integer >= 0, got {size!r}")
        self.stream = stream
        self.size = size
        self.started = float(started)
        self._lock = threading.Lock()
        self._rings: dict[str, deque[tuple[int, bytes]]] = {}
        self._next: dict[str, int] = {}

    def add(self, loop: str, seq: int, payload: bytes) -> None:
        """Keep one encoded record (publisher thread)."""
        with self._lock:
            if seq + 1 > self._next.get(loop, 0):
                self._next[loop] = seq + 1
            if self.size == 0:
                return
            ring = self._rings.get(loop)
            if ring is None:
                ring = self._rings[loop] = deque(maxlen=self.size)
            ring.append((seq, payload))

    def reply(
        self,
        site: str,
        loop: str,
        after: int | None = None,
        limit: int | None = None,
        *,
        next_seq: int | None = None,
    ) -> bytes:
        """The replay document of one loop (see the module notes).

        Parameters
        ----------
        site, loop : str
        after : int, optional
            Only records with ``seq > after``.
        limit : int, optional
            At most this many (the newest).
        next_seq : int, optional
            The stream's next sequence number as the sink counts it (records dropped
            before encoding included); default: one past the newest record kept.

        Returns
        -------
        bytes
            UTF-8 JSON.
        """
        with self._lock:
            ring = list(self._rings.get(loop, ()))
            next_seq = max(self._next.get(loop, 0), next_seq or 0)
        first = ring[0][0] if ring else None
        if after is not None:
            ring = [item for item in ring if item[0] > after]
        if limit is not None:
            ring = ring[-limit:]
        head = {
            "schema": REPLAY_SCHEMA,
            "site": site,
            "loop": loop,
            "stream": self.stream,
            "started": self.started,
            "next_seq": next_seq,
            "first_seq": first,
        }
        text = json.dumps(head, separators=(",", ":"))[:-1].encode()
        return text + b',"records":[' + b",".join(p for _, p in ring) + b"]}"


@dataclass(frozen=True)
class Replay:
    """A parsed replay document.

    Attributes
    ----------
    site, loop, stream : str
    started : float
        When the gateway's sink was created (unix s): another value means a restart.
    next_seq : int
        Sequence number of the stream's next record.
    first_seq : int or None
        Oldest record the gateway still buffers.
    records : list of dict
        The records, oldest first.
    """

    site: str
    loop: str
    stream: str
    started: float
    next_seq: int
    first_seq: int | None
    records: list[dict[str, Any]] = field(default_factory=list)


def parse_replay(payload: bytes) -> Replay:
    """Parse a replay document.

    Parameters
    ----------
    payload : bytes
        The reply's UTF-8 JSON.

    Returns
    -------
    Replay

    Raises
    ------
    ReplayError
        If it is not a replay document (the message says what is wrong).
    """
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReplayError(f"replay is not JSON: {exc}") from None
    except (RecursionError, ValueError):  # nested too deeply, an over-long integer
        raise ReplayError("replay is not JSON: nested too deeply or a number too long") from None
    if not isinstance(doc, dict) or doc.get("schema") != REPLAY_SCHEMA:
        raise ReplayError(f"not a {REPLAY_SCHEMA} document")
    try:
        site = validate_name(doc["site"], "site")
        loop = validate_name(doc["loop"], "loop")
        stream = doc["stream"]
        if stream not in STREAMS:
            raise ReplayError(f"unknown stream {stream!r}")
        next_seq = doc["next_seq"]
        first = doc["first_seq"]
        records = doc["records"]
        started = float(doc["started"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ReplayError(f"malformed replay document: {exc}") from None
    if isinstance(next_seq, bool) or not isinstance(next_seq, int) or next_seq < 0:
        raise ReplayError(f"next_seq must be an integer >= 0, got {next_seq!r}")
    if first is not None and (isinstance(first, bool) or not isinstance(first, int)):
        raise ReplayError(f"first_seq must be an integer or null, got {first!r}")
    if not isinstance(records, list) or not all(
        isinstance(r, dict) and isinstance(r.get("seq"), int) for r in records
    ):
        raise ReplayError("records must be a list of records with an integer seq")
    return Replay(site, loop, stream, started, next_seq, first, records)

"""The Zenoh client of the console and the historian: one session, the gateway's keys.

This is the only client-side module of :mod:`apc_gateway` that imports :mod:`zenoh` (the
gateway side is :mod:`apc_gateway.telemetry.zenoh_sink`). Everything it offers is
blocking and thread-safe; callbacks run on zenoh threads. From asyncio, call it through
``asyncio.to_thread`` (a blocking ``get`` on the asyncio loop that also serves a gateway's
queryables would wait for itself).

=====================================  ===================================================
:meth:`Fabric.get_state`               ``get apc/<site>/<loop>/state`` (wildcards allowed)
:meth:`Fabric.replay`                  ``get apc/<site>/<loop>/telemetry|events`` (replay)
:meth:`Fabric.alive`                   liveliness ``get apc/<site>/<loop>/alive``
:meth:`Fabric.put_command`             ``put apc/<site>/<loop>/cmd/<name>`` with SourceInfo
:meth:`Fabric.subscribe`               telemetry + events (+ liveliness) of site/loop
=====================================  ===================================================

Subscriptions use the concrete stream keys ``apc/*/*/telemetry`` and ``apc/*/*/events``,
not ``apc/**``: the gateway's access control admits only those (docs/zenoh-security.md).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from apc_gateway.telemetry.records import (
    PayloadError,
    alive_key,
    command_key,
    decode_record,
    events_key,
    state_key,
    telemetry_key,
)
from apc_gateway.telemetry.replay import Replay, ReplayError, parse_replay
from apc_gateway.telemetry.zenoh_sink import TelemetryError, ZenohSettings, open_session

__all__ = ["AliveCallback", "Fabric", "RecordCallback", "StateReply", "Subscription"]

_log = logging.getLogger(__name__)

RecordCallback = Callable[[str, str, str, bytes], None]
"""``(stream, site, loop, payload)``: `stream` is ``"telemetry"`` or ``"events"``."""

AliveCallback = Callable[[str, str, bool], None]
"""``(site, loop, alive)``."""


@dataclass(frozen=True)
class StateReply:
    """One loop's answer to a state query.

    Attributes
    ----------
    site, loop : str
    state : dict or None
        The decoded state (``None`` when the loop answered with an error).
    error : str
        The loop's error reply (``""`` when it answered).
    """

    site: str
    loop: str
    state: dict[str, Any] | None
    error: str = ""


def _split(key: str) -> tuple[str, str]:
    parts = key.split("/")
    return (parts[1], parts[2]) if len(parts) >= 4 else ("?", key)


class Subscription:
    """Live telemetry, events and liveliness; :meth:`close` it (or use ``with``)."""

    def __init__(self, undeclare: list[Any]) -> None:
        self._entities = undeclare
        self._lock = threading.Lock()

    def close(self) -> None:
        """Undeclare the subscribers; idempotent."""
        with self._lock:
            entities, self._entities = self._entities, []
        for entity in entities:
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # the session may be closed already
                _log.debug("undeclaring a subscriber failed: %s", exc)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Fabric:
    """One Zenoh client session to the gateways' keys.

    Parameters
    ----------
    settings : ZenohSettings
        Usually a client: ``ZenohSettings(mode="client", connect=("tcp/HOST:7447",))`` or
        ``ZenohSettings(mode="client", config_file="operator.json5")``.

    Raises
    ------
    TelemetryError
        If the session cannot be opened (no gateway or router answers, bad config file).
    """

    def __init__(self, settings: ZenohSettings) -> None:
        self._settings = settings
        self._lock = threading.Lock()
        self._sn = 0
        self._session: zenoh.Session | None = open_session(settings)
        _open.add(self)

    @property
    def settings(self) -> ZenohSettings:
        """The settings the session was opened with."""
        return self._settings

    @property
    def zid(self) -> str:
        """The session id (the ``source`` of the commands it sends)."""
        return str(self._live().zid())

    def _live(self) -> zenoh.Session:
        session = self._session
        if session is None:
            raise TelemetryError("the zenoh session of the console is closed")
        return session

    # ---------------------------------------------------------------- queries
    def _get(self, selector: str, timeout: float) -> list[Any]:
        try:
            return list(self._live().get(selector, timeout=timeout))
        except zenoh.ZError as exc:
            raise TelemetryError(f"query {selector} failed: {exc}") from exc

    def get_state(
        self, site: str | None, loop: str | None, *, timeout: float = 2.0
    ) -> list[StateReply]:
        """Ask loops for their state (``None``: every site / loop).

        Parameters
        ----------
        site, loop : str or None
        timeout : float
            Seconds to collect answers (a concrete loop returns as soon as it answered).

        Returns
        -------
        list of StateReply
            Sorted by site and loop; empty when nobody answered.
        """
        out = []
        for reply in self._get(state_key(site, loop), timeout):
            if reply.ok is not None:
                s, lp = _split(str(reply.ok.key_expr))
                try:
                    state = decode_record(reply.ok.payload.to_bytes())
                except PayloadError as exc:
                    out.append(StateReply(s, lp, None, f"unusable state: {exc}"))
                    continue
                out.append(StateReply(s, lp, state))
            elif reply.err is not None:
                text = reply.err.payload.to_string()
                out.append(StateReply(site or "?", loop or "?", None, text))
        return sorted(out, key=lambda r: (r.site, r.loop))

    def replay(
        self,
        stream: str,
        site: str | None,
        loop: str | None,
        *,
        after: int | None = None,
        limit: int | None = None,
        timeout: float = 2.0,
    ) -> list[Replay]:
        """The gateways' replay buffers of one stream (``apc-gateway/replay/1``).

        Parameters
        ----------
        stream : {"telemetry", "events"}
        site, loop : str or None
            ``None``: every site / loop.
        after : int, optional
            Only records with ``seq > after``.
        limit : int, optional
            At most this many per loop (the newest).
        timeout : float

        Returns
        -------
        list of Replay
            One per loop that answered; malformed answers are logged and left out.
        """
        key = {"telemetry": telemetry_key, "events": events_key}[stream](site, loop)
        params = [f"{k}={v}" for k, v in (("after", after), ("limit", limit)) if v is not None]
        selector = key + ("?" + ";".join(params) if params else "")
        out = []
        for reply in self._get(selector, timeout):
            if reply.ok is None:
                _log.warning("%s: %s", selector, reply.err.payload.to_string())
                continue
            try:
                rep = parse_replay(reply.ok.payload.to_bytes())
            except ReplayError as exc:
                _log.warning("%s: %s", selector, exc)
                continue
            if (rep.site, rep.loop) != _split(str(reply.ok.key_expr)):
                _log.warning("%s: a replay of %s/%s from another key", selector, rep.site, rep.loop)
                continue
            mine = [
                r for r in rep.records if (r.get("site"), r.get("loop")) == (rep.site, rep.loop)
            ]
            out.append(dataclasses.replace(rep, records=mine))
        return out

    def alive(
        self, site: str | None = None, loop: str | None = None, *, timeout: float = 1.0
    ) -> list[tuple[str, str]]:
        """The loops whose liveliness token is present now."""
        try:
            replies = list(self._live().liveliness().get(alive_key(site, loop), timeout=timeout))
        except zenoh.ZError as exc:
            raise TelemetryError(f"liveliness query failed: {exc}") from exc
        return sorted({_split(str(r.ok.key_expr)) for r in replies if r.ok is not None})

    # --------------------------------------------------------------- commands
    def put_command(
        self, site: str, loop: str, name: str, payload: bytes, *, match_timeout: float = 1.0
    ) -> bool:
        """Put one command; return whether a subscriber (the loop) was there to take it.

        The put carries this session's ``SourceInfo``, so the gateway's events name it
        as ``source``. When no subscriber matches within `match_timeout`, nothing is
        sent: the loop does not exist, does not take commands
        (``telemetry.commands.enabled``), or the access control does not let this
        identity command it (the gateway offers its command subscription to operators
        only).

        Parameters
        ----------
        site, loop, name : str
        payload : bytes
            The JSON object.
        match_timeout : float
            Seconds to wait for the loop's command subscriber to be seen.

        Returns
        -------
        bool
        """
        session = self._live()
        try:
            publisher = session.declare_publisher(
                command_key(site, loop, name),
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
            )
        except zenoh.ZError as exc:
            raise TelemetryError(f"cannot declare a command publisher: {exc}") from exc
        try:
            deadline = time.monotonic() + match_timeout
            while not publisher.matching_status.matching:
                if time.monotonic() > deadline:
                    return False
                time.sleep(0.005)
            with self._lock:
                self._sn += 1
                sn = self._sn
            publisher.put(payload, source_info=zenoh.SourceInfo(publisher.id, sn))
            return True
        except zenoh.ZError as exc:
            raise TelemetryError(f"command put failed: {exc}") from exc
        finally:
            try:
                publisher.undeclare()
            except zenoh.ZError as exc:  # pragma: no cover - best effort
                _log.debug("undeclaring the command publisher failed: %s", exc)

    # ---------------------------------------------------------- subscriptions
    def subscribe(
        self,
        site: str | None,
        loop: str | None,
        on_record: RecordCallback,
        on_alive: AliveCallback | None = None,
        *,
        streams: tuple[str, ...] = ("telemetry", "events"),
    ) -> Subscription:
        """Subscribe to telemetry and/or events (and liveliness) of site/loop.

        Parameters
        ----------
        site, loop : str or None
            ``None``: every site / loop.
        on_record : callable
            ``on_record(stream, site, loop, payload)`` on a zenoh thread; exceptions are
            logged.
        on_alive : callable, optional
            ``on_alive(site, loop, alive)``, with the loops alive now first (history).
        streams : tuple of str
            ``"telemetry"``, ``"events"`` or both.

        Returns
        -------
        Subscription
        """
        session = self._live()
        entities: list[Any] = []

        def handler(stream: str) -> Callable[[zenoh.Sample], None]:
            def on_sample(sample: zenoh.Sample) -> None:
                try:
                    s, lp = _split(str(sample.key_expr))
                    on_record(stream, s, lp, sample.payload.to_bytes())
                except Exception as exc:  # never kill a zenoh thread; no traceback either
                    _log.warning(
                        "%s sample skipped: %s: %s", stream, type(exc).__name__, str(exc)[:200]
                    )

            return on_sample

        def alive(sample: zenoh.Sample) -> None:
            try:
                s, lp = _split(str(sample.key_expr))
                if on_alive is not None:
                    on_alive(s, lp, sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:
                _log.warning("liveliness sample skipped: %s: %s", type(exc).__name__, exc)

        keys = {"telemetry": telemetry_key, "events": events_key}
        try:
            for stream in streams:
                entities.append(
                    session.declare_subscriber(keys[stream](site, loop), handler(stream))
                )
            if on_alive is not None:
                entities.append(
                    session.liveliness().declare_subscriber(
                        alive_key(site, loop), alive, history=True
                    )
                )
        except (zenoh.ZError, KeyError) as exc:
            Subscription(entities).close()
            raise TelemetryError(f"cannot subscribe: {exc}") from exc
        return Subscription(entities)

    # --------------------------------------------------------------- lifetime
    def close(self) -> None:
        """Close the session (undeclares everything); idempotent."""
        with self._lock:
            session, self._session = self._session, None
        _open.discard(self)
        if session is not None:
            try:
                session.close()
            except zenoh.ZError as exc:  # pragma: no cover - best effort
                _log.warning("closing the zenoh session failed: %s", exc)

    def __enter__(self) -> Fabric:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._session is None else "open"
        return f"Fabric({self._settings.describe()}, {state})"


# zenoh callback threads are non-daemon and end only with their session: close what is
# still open before the interpreter joins threads (atexit runs too late).
_open: set[Fabric] = set()


def _close_leftovers() -> None:
    for fabric in list(_open):
        _log.warning("%r was not closed; closing it at interpreter exit", fabric)
        fabric.close()


_register_atexit = getattr(threading, "_register_atexit", None)  # CPython >= 3.9
if _register_atexit is not None:
    _register_atexit(_close_leftovers)

"""What the HMI knows of the fleet: every loop's liveliness, state, telemetry and events.

One :class:`FleetHub` per HMI process holds one console session
(:class:`apc_gateway.console.client.Console`) to the fabric: a watch on every loop's
telemetry, events and liveliness (the gateways' recent events replayed first), and a
state query every ``state_every`` seconds. Zenoh delivers on its own threads; records are
handed to the asyncio loop with ``call_soon_threadsafe`` and from there fanned out to the
browsers' streams (:class:`Listener`). Commands go out through the same console, one
:class:`~apc_gateway.console.client.Console` view per HMI user so that the user is the
command's ``by``: the loop validates, applies and audits them.

If no gateway or router answers, the hub retries every few seconds and says so
(``fabric`` messages); the pages show it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from apc_gateway.console.client import CommandResult, Console, ConsoleError
from apc_gateway.console.fabric import Subscription
from apc_gateway.telemetry.audit_records import audit_record

from .ingress import RejectedError, check_names, clean_record, clean_state
from .journal import Journal, alarm_id, is_alarm

__all__ = ["EVENTS_PER_LOOP", "MAX_LOOPS", "FleetHub", "Listener", "LoopView", "summary"]

_log = logging.getLogger(__name__)

EVENTS_PER_LOOP: Final = 500
"""Events the hub keeps per loop (the alarm list, the faceplate's event list)."""

MAX_LOOPS: Final = 5000
"""Loops the hub keeps at most (a peer inventing names must not exhaust the memory); beyond
it the hub forgets the loop it heard from longest ago."""

_OVERVIEW_EVERY_S: Final = 0.5
_REJECT_LOG_EVERY_S: Final = 60.0


@dataclass
class LoopView:
    """The latest of one loop, as the HMI has seen it."""

    site: str
    loop: str
    alive: bool = False
    state: dict[str, Any] | None = None
    state_error: str = ""
    state_time: float = 0.0
    telemetry: dict[str, Any] | None = None
    events: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=EVENTS_PER_LOOP))
    event_ids: set[str] = field(default_factory=set)

    def add_event(self, event: dict[str, Any]) -> bool:
        """Keep one event (once); False if it was known."""
        key = alarm_id(event)
        if key in self.event_ids:
            return False
        if len(self.events) == self.events.maxlen:
            self.event_ids.discard(alarm_id(self.events[0]))
        self.events.append(event)
        self.event_ids.add(key)
        return True


def _health(view: LoopView) -> tuple[str, str]:
    """``(health, why)``: ``gone``, ``bad``, ``warn`` or ``ok``."""
    if not view.alive:
        return "gone", "no liveliness token: the loop or its gateway is not running"
    st = view.state or {}
    tel = view.telemetry or {}
    if st.get("comm_ok") is False:
        return "bad", "no communication with the PLC"
    if st.get("inputs_good") is False:
        return "bad", "measurements are bad"
    quality = tel.get("quality") or st.get("quality") or {}
    notgood = sorted(k for k, q in quality.items() if q != "GOOD")
    if st.get("latched"):
        return "warn", "latched: " + ", ".join(sorted(st["latched"]))
    if st.get("faults"):
        return "warn", "faults: " + ", ".join(sorted(st["faults"]))
    if notgood:
        return "warn", "quality not GOOD: " + ", ".join(notgood)
    return "ok", ""


def summary(view: LoopView, acks: Mapping[str, Any]) -> dict[str, Any]:
    """One row of the fleet overview."""
    st = view.state or {}
    tel = view.telemetry or {}
    health, why = _health(view)
    active = [e for e in view.events if is_alarm(e) and alarm_id(e) not in acks]
    worst = "error" if any(e.get("severity") == "error" for e in active) else None
    return {
        "site": view.site,
        "loop": view.loop,
        "alive": view.alive,
        "mode": tel.get("mode") or st.get("mode"),
        "health": health,
        "health_reason": why,
        "alarms": len(active),
        "alarm_severity": worst or ("warning" if active else None),
        "y": tel.get("y") or st.get("y") or {},
        "ysp": tel.get("ysp") or st.get("ysp") or {},
        "u": tel.get("u") or st.get("u") or {},
        "time": tel.get("time"),
        "period_s": st.get("period_s"),
        "speed": st.get("speed"),
        "commands": (st.get("commands") or {}).get("enabled"),
        "state_error": view.state_error,
    }


class Listener:
    """One browser stream: a bounded queue of ``(kind, data)`` messages.

    Parameters
    ----------
    site, loop : str or None
        A faceplate's loop (every telemetry record, its state and events), or ``None``
        for the overview and the audit log (loop summaries at most every 0.5 s, every
        event, every HMI audit record).
    maxsize : int
        Messages kept for a slow browser; the oldest are dropped.
    owner : str
        The session the stream belongs to (streams per session are limited).
    """

    def __init__(
        self, site: str | None, loop: str | None, maxsize: int = 2000, owner: str = ""
    ) -> None:
        self.site, self.loop, self.owner = site, loop, owner
        self.queue: asyncio.Queue[tuple[str, Any] | None] = asyncio.Queue(maxsize)
        self.dropped = 0
        self._sent: dict[tuple[str, str], float] = {}

    @property
    def overview(self) -> bool:
        """Whether this is an overview stream (no loop)."""
        return self.loop is None

    def wants(self, site: str, loop: str) -> bool:
        """Whether messages of site/loop go to this stream."""
        return self.overview or (site == self.site and loop == self.loop)

    def due(self, site: str, loop: str, now: float) -> bool:
        """Whether the overview's next summary of site/loop is due (at most 2 a second)."""
        if now - self._sent.get((site, loop), -1e9) < _OVERVIEW_EVERY_S:
            return False
        self._sent[(site, loop)] = now
        return True

    def put(self, kind: str, data: Any) -> None:
        """Queue a message (the oldest goes when full)."""
        while True:
            try:
                self.queue.put_nowait((kind, data))
                return
            except asyncio.QueueFull:
                with contextlib.suppress(asyncio.QueueEmpty):
                    self.queue.get_nowait()
                    self.dropped += 1

    def close(self) -> None:
        """End the stream."""
        self.put("end", None)
        with contextlib.suppress(asyncio.QueueFull):
            self.queue.put_nowait(None)


class FleetHub:
    """The HMI's live view of the fabric; see the module docstring.

    Parameters
    ----------
    connect : tuple of str
        Zenoh endpoints (gateways or a router).
    config_file : str, optional
        A Zenoh client configuration (``deploy/zenoh/operator.json5``).
    journal : Journal
        Acknowledgements (which alarms are active) and the HMI's audit records.
    state_every : float
        Seconds between state queries.
    retry_s : float
        Seconds between attempts to reach the fabric.
    opener : callable, optional
        ``opener(connect, config_file) -> Console`` (default :meth:`Console.open`).
    """

    def __init__(
        self,
        connect: tuple[str, ...],
        config_file: str | None,
        journal: Journal,
        *,
        state_every: float = 2.0,
        retry_s: float = 3.0,
        opener: Callable[[tuple[str, ...], str | None], Console] | None = None,
    ) -> None:
        self.connect = connect
        self.config_file = config_file
        self.journal = journal
        self.state_every = state_every
        self.retry_s = retry_s
        self._opener = opener or (lambda c, f: Console.open(c, config_file=f, user="hmi"))
        self.views: OrderedDict[tuple[str, str], LoopView] = OrderedDict()
        self.acks: dict[str, dict[str, Any]] = {}
        self.listeners: set[Listener] = set()
        self.console: Console | None = None
        self.fabric_status = "connecting"
        self._sub: Subscription | None = None
        self._task: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        self.rejected = 0
        self._reject_logged: dict[str, float] = {}

    # -------------------------------------------------------------- lifetime
    async def start(self) -> None:
        """Start connecting and watching (returns at once)."""
        self._loop = asyncio.get_running_loop()
        self.acks = await asyncio.to_thread(self.journal.all_acks, time.time() - 90 * 86400.0)
        self._task = asyncio.create_task(self._run(), name="hmi-fleet")

    async def stop(self) -> None:
        """End every stream, stop watching, close the session."""
        self._stopping = True
        for listener in list(self.listeners):
            listener.close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        sub, self._sub = self._sub, None
        console, self.console = self.console, None
        if sub is not None:
            await asyncio.to_thread(sub.close)
        if console is not None:
            await asyncio.to_thread(console.close)

    async def _run(self) -> None:
        while self.console is None:
            try:
                console = await asyncio.to_thread(self._opener, self.connect, self.config_file)
            except (ConsoleError, ValueError) as exc:
                self._set_fabric(f"unreachable: {exc}")
                await asyncio.sleep(self.retry_s)
                continue
            self.console = console
        while self._sub is None:
            try:
                self._sub = await asyncio.to_thread(
                    self.console.watch,
                    None,
                    None,
                    self._from_zenoh,
                    replay_events=256,
                    on_alive=self._alive_from_zenoh,
                )
            except Exception as exc:  # a ConsoleError, or a peer's malformed replay
                self._set_fabric(f"cannot watch the loops: {str(exc)[:200]}")
                await asyncio.sleep(self.retry_s)
        self._set_fabric("connected")
        while True:
            await self.refresh_states()
            await asyncio.sleep(self.state_every)

    def _set_fabric(self, status: str) -> None:
        if status != self.fabric_status:
            log = _log.info if status == "connected" else _log.warning
            log("fabric: %s", status)
        self.fabric_status = status
        for listener in list(self.listeners):
            listener.put("fabric", {"status": status})

    async def refresh_states(self) -> None:
        """Query every loop's state once and pass it on."""
        console = self.console
        if console is None:
            return
        try:
            replies = await console.astatus(None, None, timeout=max(1.0, self.state_every))
        except ConsoleError as exc:
            self._set_fabric(f"state query failed: {exc}")
            return
        now = time.time()
        for reply in replies:
            try:
                check_names(reply.site, reply.loop)
                state = None if reply.state is None else clean_state(reply.state)
            except RejectedError as exc:
                self._reject("state", reply.site, reply.loop, exc)
                continue
            view = self._view(reply.site, reply.loop)
            view.state, view.state_time = state, now
            view.state_error = str(reply.error)[:500]
            if reply.state is not None and not view.alive:
                view.alive = True  # answered: alive even if the token was missed
            self._broadcast_state(view)

    # ------------------------------------------------------------ from zenoh
    def _from_zenoh(self, stream: str, record: dict[str, Any]) -> None:
        loop = self._loop
        if loop is not None and not self._stopping:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(self._on_record, stream, record)

    def _alive_from_zenoh(self, site: str, loop_name: str, alive: bool) -> None:
        loop = self._loop
        if loop is not None and not self._stopping:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._on_alive, site, loop_name, alive)

    def _view(self, site: str, loop: str) -> LoopView:
        """The view of site/loop, created if new.

        Beyond :data:`MAX_LOOPS` the one heard from longest ago goes, so that a peer
        inventing names cannot crowd out the real loops, which keep publishing.
        """
        key = (site, loop)
        view = self.views.get(key)
        if view is not None:
            self.views.move_to_end(key)
            return view
        if len(self.views) >= MAX_LOOPS:
            (old_site, old_loop), _ = self.views.popitem(last=False)
            why = RejectedError(f"more than {MAX_LOOPS} loops: forgetting the quietest")
            self._reject("loop", old_site, old_loop, why)
        view = self.views[key] = LoopView(site, loop)
        return view

    def _reject(self, what: str, site: Any, loop: Any, exc: Exception) -> None:
        """Count a rejected record; one log line per kind of trouble and minute."""
        self.rejected += 1
        reason = str(exc)
        now = time.monotonic()
        if now - self._reject_logged.get(reason, -1e9) < _REJECT_LOG_EVERY_S:
            return
        if len(self._reject_logged) > 1000:
            self._reject_logged.clear()
        self._reject_logged[reason] = now
        _log.warning(
            "ignoring a %s from the fabric (%r/%r): %s (%d ignored so far; the same reason "
            "is logged once a minute)",
            what,
            str(site)[:80],
            str(loop)[:80],
            reason,
            self.rejected,
        )

    def _on_alive(self, site: str, loop: str, alive: bool) -> None:
        try:
            check_names(site, loop)
        except RejectedError as exc:
            self._reject("liveliness token", site, loop, exc)
            return
        view = self._view(site, loop)
        view.alive = alive
        for listener in list(self.listeners):
            if listener.wants(site, loop):
                listener.put("alive", {"site": site, "loop": loop, "alive": alive})
        self._broadcast_summary(view, force=True)

    def _on_record(self, stream: str, record: dict[str, Any]) -> None:
        try:
            record = clean_record(stream, record)
        except RejectedError as exc:
            named = record if isinstance(record, dict) else {}
            self._reject(f"{stream} record", named.get("site"), named.get("loop"), exc)
            return
        site, loop = record["site"], record["loop"]
        view = self._view(site, loop)
        if stream == "telemetry":
            view.telemetry = record
            view.alive = True
            for listener in list(self.listeners):
                if not listener.overview and listener.wants(site, loop):
                    listener.put("telemetry", record)
            self._broadcast_summary(view)
            return
        if not view.add_event(record):
            return
        record = self.decorate(record)
        for listener in list(self.listeners):
            if listener.wants(site, loop):
                listener.put("event", record)
        if record["alarm"]:
            self._broadcast_summary(view, force=True)

    # ------------------------------------------------------------- to pages
    def decorate(self, event: Mapping[str, Any]) -> dict[str, Any]:
        """An event as pages show it, with ``id``, ``alarm``, ``ack`` and ``audit``.

        ``ack`` is who acknowledged the alarm and when (``None``: not, or no alarm);
        ``audit`` the audit record of an audit event (``None`` for other events).
        """
        key = alarm_id(event)
        audit = audit_record(
            str(event.get("site")),
            str(event.get("loop")),
            float(event.get("time") or 0.0),
            str(event.get("kind")),
            str(event.get("message", "")),
            event.get("data") or {},
        )
        return {
            **event,
            "id": key,
            "alarm": is_alarm(event),
            "ack": self.acks.get(key),
            "audit": audit,
        }

    def _broadcast_summary(self, view: LoopView, *, force: bool = False) -> None:
        row: dict[str, Any] | None = None
        now = time.monotonic()
        for listener in list(self.listeners):
            if listener.overview:
                send = force or listener.due(view.site, view.loop, now)
            else:  # a faceplate: its loop's health, alarms, liveliness when they may change
                send = force and listener.wants(view.site, view.loop)
            if send:
                row = row or summary(view, self.acks)
                listener.put("summary", row)

    def _broadcast_state(self, view: LoopView) -> None:
        for listener in list(self.listeners):
            if not listener.overview and listener.wants(view.site, view.loop):
                listener.put("state", {"state": view.state, "error": view.state_error})
        self._broadcast_summary(view, force=True)

    def broadcast_audit(self, record: Mapping[str, Any]) -> None:
        """Pass an HMI audit record to the overview and audit streams."""
        for listener in list(self.listeners):
            if listener.overview:
                listener.put("audit", dict(record))

    def listen(self, site: str | None, loop: str | None, owner: str = "") -> Listener:
        """A new stream of session `owner` (remove it with :meth:`unlisten`)."""
        listener = Listener(site, loop, owner=owner)
        self.listeners.add(listener)
        listener.put("fabric", {"status": self.fabric_status})
        return listener

    def end_streams(self, owner: str) -> int:
        """End every stream of session `owner` (logged out); how many."""
        doomed = [x for x in self.listeners if x.owner == owner]
        for listener in doomed:
            listener.close()
        return len(doomed)

    def unlisten(self, listener: Listener) -> None:
        """Forget a stream."""
        self.listeners.discard(listener)

    def fleet(self) -> list[dict[str, Any]]:
        """The overview's rows, by site and loop."""
        return [summary(v, self.acks) for _, v in sorted(self.views.items())]

    def events(self, site: str | None, loop: str | None) -> list[dict[str, Any]]:
        """Decorated events the hub holds (of a loop, a site, or all), oldest first."""
        out = [
            self.decorate(e)
            for (s, lp), v in self.views.items()
            if (site is None or s == site) and (loop is None or lp == loop)
            for e in v.events
        ]
        return sorted(out, key=lambda e: (e.get("time") or 0.0, e.get("seq") or 0))

    # ----------------------------------------------------------- operations
    def find_event(self, key: str) -> dict[str, Any] | None:
        """The event an alarm id names, if the hub holds it."""
        for view in self.views.values():
            if key in view.event_ids:
                return next(e for e in view.events if alarm_id(e) == key)
        return None

    def acknowledge(self, event: Mapping[str, Any], by: str) -> dict[str, Any] | None:
        """Acknowledge one alarm event (stored, audited, passed on); None if it was."""
        key = alarm_id(event)
        if key in self.acks or not self.journal.acknowledge(event, by):
            return None
        now = time.time()
        self.acks[key] = {"by": by, "at": now}
        record = self.journal.audit(
            "alarm_acknowledged",
            by,
            f"alarm {event.get('kind')}",
            site=str(event.get("site")),
            loop=str(event.get("loop")),
            old=str(event.get("message", ""))[:200],
            new="acknowledged",
            reason=f"{event.get('severity')} event seq {event.get('seq')}",
            rid=key,
            now=now,
        )
        ack = {"id": key, "site": event.get("site"), "loop": event.get("loop"), "by": by}
        self._on_loop(self._announce_ack, {**ack, "at": now}, record)
        return record

    def _announce_ack(self, ack: dict[str, Any], record: dict[str, Any]) -> None:
        site, loop = str(ack["site"]), str(ack["loop"])
        for listener in list(self.listeners):
            if listener.wants(site, loop):
                listener.put("ack", ack)
        self.broadcast_audit(record)
        view = self.views.get((site, loop))
        if view is not None:
            self._broadcast_summary(view, force=True)

    def _on_loop(self, fn: Callable[..., None], *args: Any) -> None:
        """Call `fn` on the hub's asyncio loop: the streams' queues are not thread-safe.

        :meth:`acknowledge` runs in a worker thread (its SQLite write); a queue's waiter
        woken from there would wait for the loop's next unrelated event.
        """
        loop = self._loop
        try:
            running: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if loop is None or running is loop:
            fn(*args)
        else:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(fn, *args)

    async def command(
        self,
        by: str,
        site: str,
        loop: str,
        name: str,
        fields: Mapping[str, Any],
        *,
        timeout: float = 5.0,
    ) -> CommandResult:
        """Send one command as `by` through the console; its outcome.

        Raises
        ------
        ConsoleError
            If the HMI has no session to the fabric, or it fails.
        """
        console = self.console
        if console is None:
            raise ConsoleError(f"the HMI has no connection to the fabric ({self.fabric_status})")
        as_user = Console(console.fabric, user=by)  # the same session; `by` is the HMI user
        return await as_user.acommand(site, loop, name, dict(fields), timeout=timeout)

    async def replay_telemetry(self, site: str, loop: str) -> list[dict[str, Any]]:
        """The gateway's buffered telemetry of one loop (the trend without a historian)."""
        console = self.console
        if console is None:
            return []
        try:
            replays = await asyncio.to_thread(
                console.fabric.replay, "telemetry", site, loop, timeout=2.0
            )
        except Exception as exc:  # a TelemetryError of the session
            _log.warning("telemetry replay of %s/%s failed: %s", site, loop, exc)
            return []
        out = []
        for rep in replays:
            for record in rep.records:
                try:
                    out.append(clean_record("telemetry", record))
                except RejectedError as exc:
                    self._reject("replayed telemetry record", site, loop, exc)
        return out

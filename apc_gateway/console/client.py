"""The operator console's Python API: commands with their outcome, state, live records.

This is what ``apc-gateway cmd``/``status`` and the web HMI use (no zenoh here: the
transport is :class:`~apc_gateway.console.fabric.Fabric`). Every method blocks; from
asyncio use the ``a``-prefixed coroutines, which run them in a thread.

A command's outcome is read from the loop's own events, matched by the command's ``id``
(:mod:`apc_gateway.runtime.commands`): ``command_accepted`` or ``command_rejected`` when
it arrives, then ``command_applied`` or ``command_not_applied`` at the loop's next
cycle. The console subscribes to the loop's events before it puts the command and, if the
answer was not seen live, looks for it in the gateway's event replay buffer. So the
command goes through exactly the validation, mode rules and events of every other
command; there is no second path.
"""

from __future__ import annotations

import asyncio
import getpass
import json
import logging
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from apc_gateway.telemetry.records import (
    PayloadError,
    decode_record,
    event_problem,
    validate_name,
)
from apc_gateway.telemetry.zenoh_sink import TelemetryError, ZenohSettings

from .fabric import Fabric, StateReply, Subscription

__all__ = [
    "CLI_COMMANDS",
    "CommandResult",
    "Console",
    "ConsoleError",
    "Outcome",
    "Target",
    "parse_target",
]

_log = logging.getLogger(__name__)

Outcome = Literal["applied", "not_applied", "rejected", "accepted", "not_delivered", "no_answer"]
"""What became of a command:

* ``applied``: the loop applied it (``command_applied``);
* ``not_applied``: accepted, but the loop could not apply it (``command_not_applied``,
  e.g. AUTO refused because the inputs are bad);
* ``rejected``: the loop refused it on arrival (``command_rejected``: out of range, mode not
  allowed, ...);
* ``accepted``: accepted, but not applied within the timeout (the loop is slow or stuck);
* ``not_delivered``: no loop takes commands on that key (no such loop, commands disabled,
  or the access control does not let this identity command it);
* ``no_answer``: the command was delivered but no event answered it in time.
"""

CLI_COMMANDS: Final = {
    "mode": "mode",
    "setpoint": "setpoint",
    "ack": "ack",
    "reset-covariance": "reset_covariance",
}
"""Command-line spelling -> command name on the wire."""

_ANSWERS: Final = {
    "command_accepted": "accepted",
    "command_rejected": "rejected",
    "command_applied": "applied",
    "command_not_applied": "not_applied",
}


def _order(record: Mapping[str, Any]) -> tuple[float, int]:
    """Sort key of a replayed event: time, seq (a malformed one sorts first)."""
    t, seq = record.get("time"), record.get("seq")
    ok_t = isinstance(t, int | float) and not isinstance(t, bool)
    ok_seq = isinstance(seq, int) and not isinstance(seq, bool)
    return (float(t) if ok_t else 0.0, seq if ok_seq else 0)  # type: ignore[arg-type]


class ConsoleError(RuntimeError):
    """No gateway could be reached or asked (the message says which and why)."""


@dataclass(frozen=True)
class Target:
    """``SITE/LOOP``; ``loop`` is ``None`` for ``SITE/*`` and ``site`` for ``*/...``."""

    site: str | None
    loop: str | None

    def __str__(self) -> str:
        return f"{self.site or '*'}/{self.loop or '*'}"


def parse_target(text: str, *, wildcard: bool = False) -> Target:
    """Parse ``SITE/LOOP`` (with `wildcard`, also ``SITE/*`` and ``*/*``).

    Raises
    ------
    ValueError
        With a one-line reason.
    """
    parts = text.split("/")
    if len(parts) != 2:
        raise ValueError(f"{text!r}: expected SITE/LOOP, e.g. lab/quadtank")
    names: list[str | None] = []
    for part, what in zip(parts, ("site", "loop"), strict=True):
        if part == "*" and wildcard:
            names.append(None)
            continue
        try:
            names.append(validate_name(part, what))
        except ValueError:
            extra = " or *" if wildcard else ""
            raise ValueError(
                f"{text!r}: {what} {part!r} must be letters, digits, '_' or '-'{extra}"
            ) from None
    return Target(names[0], names[1])


@dataclass(frozen=True)
class CommandResult:
    """The outcome of one command.

    Attributes
    ----------
    outcome : Outcome
    reason : str
        Why (the loop's reason, or what the console saw), one line.
    id : str
        The command's ``id`` (in every event about it).
    events : list of dict
        The loop's events about it, in order.
    """

    outcome: Outcome
    reason: str
    id: str
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the command took effect."""
        return self.outcome == "applied"

    def as_json(self) -> dict[str, Any]:
        """A JSON-ready dict."""
        return {
            "outcome": self.outcome,
            "reason": self.reason,
            "id": self.id,
            "events": self.events,
        }


def _default_user() -> str:
    try:
        user = getpass.getuser()
    except (OSError, KeyError):
        user = "unknown"
    return f"{user}@{socket.gethostname()}"[:64]


class Console:
    """Commands, state and live records of the loops on a Zenoh fabric.

    Parameters
    ----------
    fabric : Fabric
        An open session (closed by :meth:`close`).
    user : str, optional
        Who the operator is, sent as the commands' ``by`` (audit trail; declared, not
        authenticated). Default ``user@host``.
    """

    def __init__(self, fabric: Fabric, *, user: str | None = None) -> None:
        self.fabric = fabric
        self.user = (user or _default_user())[:64]

    @classmethod
    def open(
        cls,
        connect: tuple[str, ...] = (),
        *,
        config_file: str | None = None,
        user: str | None = None,
    ) -> Console:
        """Open a client session (``tcp/127.0.0.1:7447`` without `connect` or a file).

        Parameters
        ----------
        connect : tuple of str
            Endpoints of gateways or a router.
        config_file : str, optional
            A Zenoh client configuration (``deploy/zenoh/operator.json5``, ``viewer.json5``:
            TLS, the identity the gateway's access control knows).
        user : str, optional

        Raises
        ------
        ConsoleError
            If the session cannot be opened.
        ValueError
            If an endpoint is malformed.
        """
        if not connect and config_file is None:
            connect = ("tcp/127.0.0.1:7447",)
        settings = ZenohSettings(mode="client", connect=connect, listen=(), config_file=config_file)
        try:
            return cls(Fabric(settings), user=user)
        except TelemetryError as exc:
            raise ConsoleError(str(exc)) from None

    def close(self) -> None:
        """Close the session."""
        self.fabric.close()

    def __enter__(self) -> Console:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state
    def status(
        self, site: str | None = None, loop: str | None = None, *, timeout: float = 2.0
    ) -> list[StateReply]:
        """The state of one loop, of a site's loops (``loop=None``) or of all.

        Raises
        ------
        ConsoleError
            If the query cannot be sent.
        """
        try:
            return self.fabric.get_state(site, loop, timeout=timeout)
        except TelemetryError as exc:
            raise ConsoleError(str(exc)) from None

    def recent_events(
        self,
        site: str | None,
        loop: str | None,
        *,
        limit: int | None = None,
        after: int | None = None,
        timeout: float = 2.0,
    ) -> list[dict[str, Any]]:
        """The events the gateways still buffer (oldest first, by time).

        A console or page that starts late shows these first.
        """
        try:
            replays = self.fabric.replay(
                "events", site, loop, after=after, limit=limit, timeout=timeout
            )
        except TelemetryError as exc:
            raise ConsoleError(str(exc)) from None
        records = [r for rep in replays for r in rep.records]
        return sorted(records, key=_order)

    def watch(
        self,
        site: str | None,
        loop: str | None,
        on_record: Callable[[str, dict[str, Any]], None],
        *,
        replay_events: int = 50,
        on_alive: Callable[[str, str, bool], None] | None = None,
    ) -> Subscription:
        """Live telemetry and events, starting with the last `replay_events` events.

        Parameters
        ----------
        site, loop : str or None
        on_record : callable
            ``on_record(stream, record)`` with the decoded record, on a zenoh thread
            (hand it to asyncio with ``call_soon_threadsafe``). Each event is delivered
            once: the replayed ones first, then live ones not already replayed.
        replay_events : int
            How many buffered events per loop to deliver first (0: none).
        on_alive : callable, optional
            ``on_alive(site, loop, alive)``.

        Returns
        -------
        Subscription
        """
        seen: set[tuple[str, str, int]] = set()
        lock = threading.Lock()
        replaying = [True]
        backlog: list[tuple[str, bytes, tuple[str, str]]] = []

        def deliver(stream: str, payload: bytes, origin: tuple[str, str] | None = None) -> None:
            try:
                record = decode_record(payload)
            except PayloadError as exc:
                _log.warning("%s sample skipped: %s", stream, exc)
                return
            if origin is not None and (record.get("site"), record.get("loop")) != origin:
                return  # a record that names another loop than the key it came on
            if stream == "events":
                problem = event_problem(record)
                if problem is not None:
                    _log.warning("event skipped: %s", problem)
                    return
                key = (str(record.get("site")), str(record.get("loop")), int(record["seq"]))
                if key in seen:
                    return
                seen.add(key)
            on_record(stream, record)

        def live(stream: str, key_site: str, key_loop: str, payload: bytes) -> None:
            with lock:
                if replaying[0] and stream == "events":
                    # until the replay has been delivered
                    backlog.append((stream, payload, (key_site, key_loop)))
                    return
                deliver(stream, payload, (key_site, key_loop))

        sub = self.fabric.subscribe(site, loop, live, on_alive)
        try:
            if replay_events > 0:
                for record in self.recent_events(site, loop, limit=replay_events):
                    deliver("events", json.dumps(record).encode())
        finally:
            with lock:
                replaying[0] = False
                for stream, payload, origin in backlog:
                    deliver(stream, payload, origin)
                backlog.clear()
        return sub

    # --------------------------------------------------------------- commands
    def command(
        self,
        site: str,
        loop: str,
        name: str,
        fields: Mapping[str, Any] | None = None,
        *,
        timeout: float = 5.0,
    ) -> CommandResult:
        """Send one command and wait for its outcome.

        Parameters
        ----------
        site, loop : str
        name : {"mode", "setpoint", "ack", "reset_covariance"}
        fields : Mapping, optional
            The payload's fields (``{"mode": "AUTO"}``, ``{"output": "y1", "value": 6}``,
            ``{"output": "y1"}``); ``id`` and ``by`` are added.
        timeout : float
            Seconds to wait for the arrival and, again, for the application (the loop
            applies commands at its next cycle).

        Returns
        -------
        CommandResult

        Raises
        ------
        ConsoleError
            If the session fails.
        """
        rid = f"con-{uuid.uuid4().hex[:12]}"
        payload = json.dumps({**(fields or {}), "id": rid, "by": self.user}).encode()
        answers: queue.Queue[dict[str, Any]] = queue.Queue()

        def on_event(_stream: str, _site: str, _loop: str, raw: bytes) -> None:
            try:
                event = decode_record(raw)
            except PayloadError:
                return
            data = event.get("data")
            if isinstance(data, dict) and data.get("id") == rid:
                answers.put(event)

        try:
            with self.fabric.subscribe(site, loop, on_event, streams=("events",)):
                delivered = self.fabric.put_command(
                    site, loop, name, payload, match_timeout=min(timeout, 2.0)
                )
                if not delivered:
                    return self._undelivered(site, loop, rid, timeout)
                return self._outcome(site, loop, rid, answers, timeout)
        except TelemetryError as exc:
            raise ConsoleError(str(exc)) from None

    def _undelivered(self, site: str, loop: str, rid: str, timeout: float) -> CommandResult:
        replies = self.fabric.get_state(site, loop, timeout=min(timeout, 2.0))
        if not replies:
            return CommandResult(
                "no_answer",
                f"no gateway answers for {site}/{loop} (is it running and reachable?)",
                rid,
            )
        state = replies[0].state or {}
        if state.get("commands", {}).get("enabled") is False:
            why = "the loop does not take commands (telemetry.commands.enabled = false)"
        else:
            why = (
                "the loop answers but takes no commands from this identity "
                "(access control: a viewer may not command)"
            )
        return CommandResult("not_delivered", why, rid)

    def _outcome(
        self, site: str, loop: str, rid: str, answers: queue.Queue[dict[str, Any]], timeout: float
    ) -> CommandResult:
        events: list[dict[str, Any]] = []
        first: str | None = None
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            event = None
            if remaining > 0:
                try:
                    event = answers.get(timeout=remaining)
                except queue.Empty:
                    event = None
            if event is None:
                # not seen live (e.g. the answer raced our subscription): look in the replay
                for old in self.recent_events(site, loop, timeout=1.0):
                    if (old.get("data") or {}).get("id") == rid and old not in events:
                        events.append(old)
                kinds = [_ANSWERS.get(e.get("kind", "")) for e in events]
                for final in ("applied", "not_applied", "rejected"):
                    if final in kinds:
                        return self._result(final, events, rid)
                if "accepted" in kinds:
                    return CommandResult(
                        "accepted",
                        f"accepted, not applied within {timeout:g} s (the loop applies "
                        "commands at its next cycle)",
                        rid,
                        events,
                    )
                return CommandResult(
                    "no_answer",
                    f"delivered to {site}/{loop} but no answer within {timeout:g} s",
                    rid,
                    events,
                )
            events.append(event)
            kind = _ANSWERS.get(event.get("kind", ""))
            if kind in ("applied", "not_applied", "rejected"):
                return self._result(kind, events, rid)
            if kind == "accepted" and first is None:
                first = kind
                deadline = time.monotonic() + timeout  # now wait for the next cycle

    @staticmethod
    def _result(kind: str, events: list[dict[str, Any]], rid: str) -> CommandResult:
        last = next(e for e in reversed(events) if _ANSWERS.get(e.get("kind", "")) == kind)
        data = last.get("data") or {}
        reason = str(data.get("reason") or data.get("detail") or last.get("message", ""))
        return CommandResult(kind, reason, rid, events)  # type: ignore[arg-type]

    def set_mode(self, site: str, loop: str, mode: str, **kw: Any) -> CommandResult:
        """``cmd/mode``: request MONITOR, MANUAL, AUTO or HOLD."""
        return self.command(site, loop, "mode", {"mode": mode}, **kw)

    def set_setpoint(
        self, site: str, loop: str, output: str, value: float, **kw: Any
    ) -> CommandResult:
        """``cmd/setpoint``: replace the active setpoint of one output."""
        return self.command(site, loop, "setpoint", {"output": output, "value": value}, **kw)

    def acknowledge(
        self, site: str, loop: str, output: str | None = None, **kw: Any
    ) -> CommandResult:
        """``cmd/ack``: acknowledge latched measurements (one output, or all)."""
        fields = {} if output is None else {"output": output}
        return self.command(site, loop, "ack", fields, **kw)

    def reset_covariance(self, site: str, loop: str, **kw: Any) -> CommandResult:
        """``cmd/reset_covariance``: reset the estimator's covariance."""
        return self.command(site, loop, "reset_covariance", {}, **kw)

    # ----------------------------------------------------------------- asyncio
    async def acommand(self, *args: Any, **kw: Any) -> CommandResult:
        """:meth:`command` in a thread (for asyncio applications such as the HMI)."""
        return await asyncio.to_thread(self.command, *args, **kw)

    async def astatus(self, *args: Any, **kw: Any) -> list[StateReply]:
        """:meth:`status` in a thread."""
        return await asyncio.to_thread(self.status, *args, **kw)

    async def arecent_events(self, *args: Any, **kw: Any) -> list[dict[str, Any]]:
        """:meth:`recent_events` in a thread."""
        return await asyncio.to_thread(self.recent_events, *args, **kw)

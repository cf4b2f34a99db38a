"""Telemetry over Zenoh: the gateway's sink and the subscriber side used by ``tail``.

This is the only module of :mod:`apc_gateway` that imports :mod:`zenoh`.

What a sink puts on the network (``<site>`` from :class:`ZenohSettings`, ``<loop>`` from
:meth:`ZenohSink.register_loop`; wire format in :mod:`apc_gateway.telemetry.records`)::

    apc/<site>/<loop>/telemetry  put    a JSON record per cycle  DROP, Priority.DATA
    apc/<site>/<loop>/events     put    a JSON event             DROP, INTERACTIVE_HIGH, express
    apc/<site>/<loop>/alive      token  while the loop is registered
    apc/<site>/<loop>/state      query  JSON of the loop's state provider
    apc/<site>/<loop>/telemetry  query  replay: the last records (telemetry.replay)
    apc/<site>/<loop>/events     query  replay: the last events (telemetry.replay)
    apc/<site>/<loop>/cmd/**     sub    operator commands, only for a loop registered
                                        with ``on_command`` (off by default)

Threads and blocking
--------------------
``publish_telemetry`` / ``publish_event`` only append a reference to a bounded queue
(one for telemetry, a smaller one for events) under a lock: about a microsecond, never a
wait. When a queue is full the *oldest* entry is discarded and counted in
:attr:`ZenohSink.dropped` (the freshest state is what an operator wants). The hand-off
is batched and never polled: the publisher thread sleeps on a condition while both
queues are empty, the first record queued after that wakes it (one notify), and once
awake it takes everything queued in one go and publishes the batch, so records that
arrive while it works cost no wake-up at all. One daemon thread per sink takes events
first, then telemetry, builds and encodes the records (a record made by the loop itself,
:class:`~apc_gateway.telemetry.base.CycleRecord`, is encoded directly; anything else is
validated by :func:`~apc_gateway.telemetry.records.telemetry_record` first) and calls
``Publisher.put``; working through a backlog it offers the GIL to other threads every
0.5 ms (else the loop could wait a whole 5 ms switch interval for it). Zenoh's own
congestion drop happens inside ``put`` (it waits at most
``transport/link/tx/queue/congestion_control/drop/wait_before_drop``, 1 ms by default,
on that thread) and is silent: a subscriber sees it as a gap in ``seq``.

Why events are not ``CongestionControl.BLOCK``: the Python API has no per-call timeout,
a blocked put waits up to ``block/wait_before_close`` (5 s by default) and then closes
the link. Instead events get their own bounded queue (served first), a higher priority
(each priority has its own transmission queue when QoS is on, the default, so a
telemetry backlog cannot crowd them out) and ``express`` (not batched).

State queries run on the asyncio loop that was running when the loop was registered
(handed over with ``loop.call_soon_threadsafe``; on the zenoh thread once that asyncio
loop has stopped), so the state provider never races the control loop. A blocking
``Session.get`` issued *on that same asyncio loop* would wait for itself until it times
out: query from another thread (``asyncio.to_thread``). Without a running asyncio loop at
registration the provider is called on a zenoh thread and must be thread-safe.

Commands
--------
A loop registered with ``on_command`` gets a subscriber on ``apc/<site>/<loop>/cmd/**``;
without it nothing subscribes, so a command put reaches nobody. Each sample is handed
to the asyncio loop that was running at registration (``call_soon_threadsafe``) as
``on_command(name, payload, source)``: `name` is the rest of the key after ``cmd/``,
`source` the sender's session id if it attached a ``SourceInfo`` (self-declared, not
authenticated: who may put at all is the access-control configuration's business, see
``docs/zenoh-security.md``), else ``""``. At most 64 commands per loop wait for the
asyncio loop; more are dropped (and logged) so that a flood cannot grow its ready queue
without bound. Without a running asyncio loop at registration the callback runs on a
zenoh thread; once that asyncio loop has stopped, commands are dropped (nobody would
apply them). Deletes on command keys are ignored.

Security configuration
----------------------
:attr:`ZenohSettings.config_file` names a Zenoh JSON5 file (TLS, mTLS, access control,
authentication) loaded before the settings' mode, endpoints and scouting are applied.
Relative certificate and key paths in it are resolved against the file's directory.

Lifetime
--------
Always :meth:`ZenohSink.close` (or use ``with``): zenoh serves callbacks from non-daemon
threads that end only when the session closes, so an open session keeps the interpreter
from exiting. As a safety net, sessions still open when the interpreter starts to shut
down are closed (with a warning) before it joins threads. Sessions do not survive
``fork()``: create sinks in the process that uses them; a sink closed in a forked child
leaves the parent's session alone.
"""

from __future__ import annotations

import asyncio
import atexit
import dataclasses
import json
import logging
import os
import re
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import zenoh

from .base import CommandCallback, CycleRecord, StateProvider
from .records import (
    EVENT_SCHEMA,
    TELEMETRY_SCHEMA,
    alive_key,
    command_key,
    encode,
    encode_cycle_record,
    event_record,
    events_key,
    state_key,
    telemetry_key,
    telemetry_record,
    validate_name,
)
from .replay import ReplayBuffer, ReplayError, replay_parameters

__all__ = [
    "DEFAULT_PORT",
    "AliveCallback",
    "RecordCallback",
    "SinkStats",
    "TelemetryError",
    "ZenohConfigError",
    "ZenohListener",
    "ZenohSettings",
    "ZenohSink",
    "check_endpoint",
    "clean_zenoh_error",
    "load_config_file",
    "open_session",
]

logger = logging.getLogger(__name__)

DEFAULT_PORT: Final = 7447
"""Port of the default loopback endpoint (Zenoh's usual port)."""

_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9+.-]*/\S+$")
_RUST_LOCATION_RE = re.compile(r"\s+at \S+\.rs:\d+\.?")

_TELEMETRY_ENCODING = zenoh.Encoding.APPLICATION_JSON.with_schema(TELEMETRY_SCHEMA)
_EVENT_ENCODING = zenoh.Encoding.APPLICATION_JSON.with_schema(EVENT_SCHEMA)
_STATE_ENCODING = zenoh.Encoding.APPLICATION_JSON

_MAX_PENDING_COMMANDS: Final = 64
"""Commands per loop handed to the asyncio loop and not yet delivered; more are dropped."""

_CONFIG_PATH_KEYS: Final = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
    "transport/auth/usrpwd/dictionary_file",
)
"""File paths of a Zenoh config file that are resolved against the file's directory."""

_GIL_SLICE = 0.5e-3
"""Longest stretch (s) the publisher thread runs before it offers the GIL to others."""

# Fields of a record that the sink stamps itself (anything the caller gives is ignored).
_STAMPED: Final = frozenset({"schema", "site", "loop", "seq", "dropped"})


class TelemetryError(RuntimeError):
    """The telemetry transport could not be opened or used."""


# --------------------------------------------------------------------------------------
# settings
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ZenohSettings:
    """Where and how a Zenoh session is opened.

    The default is loopback only: a peer listening on ``tcp/127.0.0.1:7447`` with
    multicast scouting off, so nothing leaves the machine unless configured.

    Attributes
    ----------
    mode : {"peer", "client"}
        ``peer`` (the gateway; may listen) or ``client`` (connects to a peer or router;
        never listens).
    connect : tuple of str
        Endpoints to connect to, e.g. ``("tcp/10.0.0.5:7447",)``. A peer keeps retrying
        unreachable endpoints in the background (opening then takes about 0.5 s); a
        client fails to open if none answers.
    listen : tuple of str or None
        Endpoints to listen on. ``None`` means ``("tcp/127.0.0.1:7447",)`` for a peer and
        ``()`` for a client (with a `config_file`: the file's). ``tcp/0.0.0.0:7447``
        would listen on every interface; ``tls/...`` needs a `config_file` with
        certificates.
    multicast_scouting : bool
        Discover peers by UDP multicast (off by default: explicit endpoints only). Always
        applied, also over a `config_file`.
    site : str
        Name of this gateway in key expressions (``[A-Za-z0-9_-]+``).
    config_file : str or None
        A Zenoh configuration file (``.json5``, ``.json`` or ``.yaml``) loaded first:
        TLS certificates, mTLS, ``access_control``, ``transport/auth``. `mode` and
        `multicast_scouting` then always override it; `connect` overrides it when not
        empty and `listen` when not ``None``. Relative certificate, key and dictionary
        paths in the file are resolved against its directory. Read when the session
        opens (errors then are :class:`TelemetryError`).
    """

    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] | None = None
    multicast_scouting: bool = False
    site: str = "local"
    config_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ValueError(f"zenoh mode must be 'peer' or 'client', got {self.mode!r}")
        if self.config_file is not None and (
            not isinstance(self.config_file, str) or not self.config_file.strip()
        ):
            raise ValueError(f"config_file must be a non-empty path, got {self.config_file!r}")
        from_file = self.config_file is not None
        connect = _endpoints(self.connect, "connect")
        if self.listen is None:
            listen: tuple[str, ...] | None = (
                None
                if from_file
                else ((f"tcp/127.0.0.1:{DEFAULT_PORT}",) if self.mode == "peer" else ())
            )
        else:
            listen = _endpoints(self.listen, "listen")
        if self.mode == "client" and listen:
            raise ValueError("a zenoh client does not listen: leave 'listen' empty")
        if not from_file:  # a config file may bring its own endpoints: zenoh checks then
            if self.mode == "client" and not connect and not self.multicast_scouting:
                raise ValueError("a zenoh client needs at least one 'connect' endpoint")
            if not connect and not listen and not self.multicast_scouting:
                raise ValueError(
                    "a zenoh peer with no 'listen' or 'connect' endpoint and multicast "
                    "scouting off can reach nobody"
                )
        if not isinstance(self.multicast_scouting, bool):
            raise ValueError(f"multicast_scouting must be a bool, got {self.multicast_scouting!r}")
        validate_name(self.site, "site")
        object.__setattr__(self, "connect", connect)
        object.__setattr__(self, "listen", listen)

    @classmethod
    def loopback(cls, port: int = DEFAULT_PORT, *, site: str = "local") -> ZenohSettings:
        """A peer listening on ``tcp/127.0.0.1:<port>`` only (gateway side, tests, demo).

        Parameters
        ----------
        port : int
            TCP port, 1..65535.
        site : str
            Site name.

        Returns
        -------
        ZenohSettings
        """
        return cls(mode="peer", listen=(f"tcp/127.0.0.1:{_port(port)}",), site=site)

    @classmethod
    def loopback_client(cls, port: int = DEFAULT_PORT, *, site: str = "local") -> ZenohSettings:
        """A client connecting to ``tcp/127.0.0.1:<port>`` (subscriber side, ``tail``).

        Parameters
        ----------
        port : int
            TCP port of the gateway's (or a router's) listener, 1..65535.
        site : str
            Site name (unused by subscribers; kept for symmetry).

        Returns
        -------
        ZenohSettings
        """
        return cls(mode="client", connect=(f"tcp/127.0.0.1:{_port(port)}",), site=site)

    def describe(self) -> str:
        """One line naming the mode and endpoints (for logs and error messages)."""
        parts = [f"mode={self.mode}"]
        if self.listen:
            parts.append("listen=" + ",".join(self.listen))
        if self.connect:
            parts.append("connect=" + ",".join(self.connect))
        if self.multicast_scouting:
            parts.append("multicast scouting on")
        if self.config_file is not None:
            parts.append(f"config={self.config_file}")
        return " ".join(parts)


def _port(port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise ValueError(f"port must be an integer in 1..65535, got {port!r}")
    return port


def _endpoints(value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        raise ValueError(f"{what} must be a sequence of endpoints, not one string {value!r}")
    out = tuple(value)
    for ep in out:
        check_endpoint(ep, what)
    return out


_PORTED = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(ep: Any, what: str) -> str:
    """Check one Zenoh endpoint ``<protocol>/<address>`` before Zenoh sees it.

    For ``tcp``, ``udp``, ``tls``, ``quic`` and ``ws`` the address must end in a port
    ``0..65535``.

    Parameters
    ----------
    ep : Any
        The endpoint.
    what : str
        ``"listen"`` or ``"connect"`` (for the message).

    Returns
    -------
    str
        `ep`, unchanged.

    Raises
    ------
    ValueError
        One line naming the endpoint and what is wrong with it.
    """
    if not isinstance(ep, str) or _ENDPOINT_RE.fullmatch(ep) is None:
        raise ValueError(
            f"invalid zenoh {what} endpoint {ep!r}: expected <protocol>/<address>, "
            "e.g. 'tcp/127.0.0.1:7447'"
        )
    protocol, _, address = ep.partition("/")
    if protocol in _PORTED:
        host, sep, port = re.split(r"[?#]", address, maxsplit=1)[0].rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise ValueError(
                f"invalid zenoh {what} endpoint {ep!r}: {protocol} needs HOST:PORT with a port "
                "in 0..65535, e.g. 'tcp/127.0.0.1:7447'"
            )
    return ep


def _clean(exc: BaseException) -> str:
    """A zenoh error message without the Rust source locations, on one line."""
    return " ".join(_RUST_LOCATION_RE.sub("", str(exc)).split())


def clean_zenoh_error(exc: BaseException) -> str:
    """A zenoh error message for a user: no Rust source locations, one line."""
    return _clean(exc)


class ZenohConfigError(TelemetryError):
    """A Zenoh config file is missing or invalid (a user mistake: exit 2)."""


def _load_config_file(path: str) -> zenoh.Config:
    """Load a Zenoh config file, resolving its relative paths against its directory."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise ZenohConfigError(f"zenoh config file {str(file)!r} not found")
    try:
        config = zenoh.Config.from_file(str(file))
    except (zenoh.ZError, ValueError, OSError) as exc:
        raise ZenohConfigError(f"invalid zenoh config file {str(file)!r}: {_clean(exc)}") from exc
    base = file.resolve().parent
    for key in _CONFIG_PATH_KEYS:
        value = json.loads(config.get_json(key))
        if isinstance(value, str) and value and not Path(value).expanduser().is_absolute():
            config.insert_json5(key, json.dumps(str(base / value)))
    return config


load_config_file = _load_config_file
"""Load a Zenoh config file, resolving its relative paths (shared with the router)."""


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session for `settings` (for client modules such as the console).

    Raises
    ------
    TelemetryError
        If the config file is missing or invalid, or zenoh cannot open the session.
    """
    return _open_session(settings)


def _open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session for `settings`; any failure is a :class:`TelemetryError`."""
    try:
        if settings.config_file is not None:
            config = _load_config_file(settings.config_file)
        else:
            config = zenoh.Config()
        config.insert_json5("mode", json.dumps(settings.mode))
        if settings.connect or settings.config_file is None:
            config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        if settings.listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise TelemetryError(
            f"cannot open a zenoh session ({settings.describe()}): {_clean(exc)}"
        ) from exc
    logger.debug("zenoh session %s open (%s)", session.zid(), settings.describe())
    return session


# --------------------------------------------------------------------------------------
# safety net: close what is still open before the interpreter joins threads
# --------------------------------------------------------------------------------------
_open_objects: weakref.WeakSet[Any] = weakref.WeakSet()
_exit_hook_lock = threading.Lock()
_exit_hook_registered = False


def _close_leftovers() -> None:
    for obj in list(_open_objects):
        logger.warning("%r was not closed; closing it at interpreter exit", obj)
        try:
            obj.close()
        except Exception:  # pragma: no cover - best effort at exit
            logger.exception("closing %r at interpreter exit failed", obj)


_fork_orphans: list[Any] = []
"""A forked child's copies of the parent's zenoh objects, kept alive on purpose: dropping
them runs Rust destructors that wait for runtime threads the child does not have."""


def _after_fork_in_child() -> None:
    for obj in list(_open_objects):
        obj._forked()
    _open_objects.clear()


def _track(obj: Any) -> None:
    """Close `obj` before the interpreter joins threads; disown it in a forked child."""
    global _exit_hook_registered
    with _exit_hook_lock:
        if not _exit_hook_registered:
            # atexit runs after threading joins non-daemon threads, too late for zenoh's
            # callback threads; threading._register_atexit (CPython >= 3.9) runs before.
            register = getattr(threading, "_register_atexit", atexit.register)
            try:
                register(_close_leftovers)
            except RuntimeError:  # interpreter already shutting down
                atexit.register(_close_leftovers)
            os.register_at_fork(after_in_child=_after_fork_in_child)
            _exit_hook_registered = True
        _open_objects.add(obj)


class _Edge:
    """Log a recurring failure on its edges: ERROR once, DEBUG while it lasts, INFO on recovery."""

    def __init__(self, what: str) -> None:
        self.what = what
        self.failures = 0

    def fault(self, detail: str) -> None:
        self.failures += 1
        if self.failures == 1:
            logger.error("%s: %s", self.what, detail)
        else:
            logger.debug("%s (%d in a row): %s", self.what, self.failures, detail)

    def ok(self) -> None:
        if self.failures:
            logger.info("%s: recovered after %d failure(s)", self.what, self.failures)
            self.failures = 0


# --------------------------------------------------------------------------------------
# the sink
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SinkStats:
    """Counters of a :class:`ZenohSink` (records since it was created).

    Attributes
    ----------
    published : int
        Records handed to zenoh (zenoh may still drop them under congestion).
    queue_overflow : int
        Oldest records discarded because a queue was full.
    transport_errors : int
        Records zenoh refused (``put`` raised).
    invalid : int
        Records that did not fit their schema or could not be encoded.
    discarded : int
        Records still queued at close, or published after close.
    queued_telemetry, queued_events : int
        Records waiting now.
    """

    published: int
    queue_overflow: int
    transport_errors: int
    invalid: int
    discarded: int
    queued_telemetry: int
    queued_events: int

    @property
    def dropped(self) -> int:
        """All records that will never be published."""
        return self.queue_overflow + self.transport_errors + self.invalid + self.discarded


@dataclass
class _Registration:
    loop: str
    state: StateProvider
    asyncio_loop: asyncio.AbstractEventLoop | None
    edge: _Edge
    queryable: Any = None
    replay_queryables: list[Any] = dataclasses.field(default_factory=list)
    token: Any = None
    on_command: CommandCallback | None = None
    subscriber: Any = None
    command_prefix: str = ""
    pending_commands: int = 0
    commands_dropped: int = 0
    commands_dropping: bool = False
    command_lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    command_edge: _Edge | None = None


_Item = tuple[str, int, float, Mapping[str, Any]]  # loop, seq, wall time, caller's record


class ZenohSink:
    """Publish loop telemetry and events over Zenoh without ever blocking the loop.

    Implements :class:`apc_gateway.telemetry.base.TelemetrySink`.

    Parameters
    ----------
    settings : ZenohSettings
        Session endpoints and the site name.
    queue_size : int
        Bound of the telemetry queue (records); the oldest is dropped when full.
    event_queue_size : int
        Bound of the event queue (events; served before telemetry).
    close_timeout : float
        Default time (s) :meth:`close` spends flushing queued records and joining the
        publisher thread.
    replay_telemetry, replay_events : int
        Records (events) of each loop kept for replay: a ``get`` on a registered loop's
        telemetry or events key is answered with them (:mod:`.replay`); 0 keeps none.

    Raises
    ------
    TelemetryError
        If the session cannot be opened (the message names the endpoints).
    ValueError
        If a size or timeout is out of range.

    Notes
    -----
    What the caller passes to :meth:`publish_telemetry` is the cycle part of a
    telemetry record (``cycle, mode, y, ysp, u, quality, prediction_error, trace_p,
    resets, latency_ms, overruns`` and optionally ``time``); to :meth:`publish_event`
    ``kind, severity, message`` and optionally ``data`` and ``time``. The sink stamps
    ``schema``, ``site``, ``loop``, ``seq`` (per loop and stream, counted at the call)
    and ``dropped``; ``time`` defaults to the wall-clock time of the call. The sink keeps
    a *reference* to the mapping until its thread encodes it: pass a fresh mapping each
    cycle and do not mutate it (or its arrays) afterwards. A record that does not fit the
    schema is counted as invalid and logged (once, when such records start).
    """

    def __init__(
        self,
        settings: ZenohSettings,
        *,
        queue_size: int = 1024,
        event_queue_size: int = 256,
        close_timeout: float = 1.0,
        replay_telemetry: int = 300,
        replay_events: int = 256,
    ) -> None:
        if not isinstance(settings, ZenohSettings):
            raise TypeError(f"settings must be ZenohSettings, got {type(settings).__name__}")
        for name, size in (("queue_size", queue_size), ("event_queue_size", event_queue_size)):
            if isinstance(size, bool) or not isinstance(size, int) or size < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {size!r}")
        if not close_timeout >= 0:
            raise ValueError(f"close_timeout must be >= 0 s, got {close_timeout!r}")
        self._settings = settings
        self._site = settings.site
        self._close_timeout = float(close_timeout)
        self._parked = False  # the publisher thread waits for work (under _cond)
        self._pid = os.getpid()
        self._cond = threading.Condition(threading.Lock())
        self._telemetry: deque[_Item] = deque(maxlen=queue_size)
        self._events: deque[_Item] = deque(maxlen=event_queue_size)
        self._seq: dict[str, list[int]] = {}  # loop -> [next telemetry seq, next event seq]
        self._stopping = False
        self._flush_deadline = float("inf")
        # counters: _overflow/_discarded under _cond; the others by the publisher thread only
        self._overflow = 0
        self._discarded = 0
        self._published = 0
        self._transport_errors = 0
        self._invalid = 0
        started = time.time()
        self._replay = {
            "telemetry": ReplayBuffer("telemetry", replay_telemetry, started),
            "events": ReplayBuffer("events", replay_events, started),
        }
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}  # publisher thread only
        self._loops: dict[str, _Registration] = {}
        self._registry_lock = threading.Lock()
        self._closed = False
        self._session: zenoh.Session | None = None
        self._thread: threading.Thread | None = None
        self._transport_edge = _Edge("zenoh telemetry transport failing, records dropped")
        self._invalid_edge = {
            "telemetry": _Edge("invalid telemetry records dropped"),
            "events": _Edge("invalid events dropped"),
        }
        try:
            self._session = _open_session(settings)
        except TelemetryError:
            self.close()
            raise
        self._thread = threading.Thread(
            target=self._run, name=f"apc-telemetry-{self._site}", daemon=True
        )
        self._thread.start()
        _track(self)
        logger.info("zenoh telemetry sink for site %r open (%s)", self._site, settings.describe())

    # ---------------------------------------------------------------- TelemetrySink API
    def register_loop(
        self, loop: str, state: StateProvider, on_command: CommandCallback | None = None
    ) -> None:
        """Declare the loop's liveliness token, state queryable and command subscriber.

        The command subscriber only with `on_command`.

        Parameters
        ----------
        loop : str
            Loop name (``[A-Za-z0-9_-]+``).
        state : callable
            Returns the loop's current state and model as a mapping (JSON-encodable with
            :func:`~apc_gateway.telemetry.records.encode`). Called on the asyncio loop
            running now, if any, else on a zenoh thread.
        on_command : callable, optional
            ``on_command(name, payload, source)`` for every put on
            ``apc/<site>/<loop>/cmd/**`` (see the module notes), on the same asyncio
            loop. ``None`` (the default): nothing subscribes to commands.

        Raises
        ------
        ValueError
            If the name is invalid or the loop is already registered.
        TelemetryError
            If the sink is closed or zenoh refuses the declarations.
        """
        validate_name(loop, "loop")
        if not callable(state):
            raise TypeError(f"state must be callable, got {state!r}")
        if on_command is not None and not callable(on_command):
            raise TypeError(f"on_command must be callable or None, got {on_command!r}")
        try:
            asyncio_loop: asyncio.AbstractEventLoop | None = asyncio.get_running_loop()
        except RuntimeError:
            asyncio_loop = None
        reg = _Registration(loop, state, asyncio_loop, _Edge(f"state of loop {loop!r} failing"))
        if on_command is not None:
            reg.on_command = on_command
            reg.command_prefix = command_key(self._site, loop, None)[: -len("**")]
            reg.command_edge = _Edge(f"command handler of loop {loop!r} failing")
        with self._registry_lock:
            if self._closed or self._session is None:
                raise TelemetryError("the zenoh telemetry sink is closed")
            if loop in self._loops:
                raise ValueError(f"loop {loop!r} is already registered")
            session = self._session
            try:
                # queryable first: whoever sees the token can query the state at once
                reg.queryable = session.declare_queryable(
                    state_key(self._site, loop),
                    lambda query: self._on_query(reg, query),
                    complete=True,
                )
                for index in range(2):  # telemetry, events
                    reg.replay_queryables.append(
                        session.declare_queryable(
                            (telemetry_key if index == 0 else events_key)(self._site, loop),
                            lambda query, i=index: self._on_replay(reg, i, query),
                            complete=True,
                        )
                    )
                if on_command is not None:
                    reg.subscriber = session.declare_subscriber(
                        command_key(self._site, loop, None),
                        lambda sample: self._on_command(reg, sample),
                    )
                reg.token = session.liveliness().declare_token(alive_key(self._site, loop))
            except zenoh.ZError as exc:
                self._undeclare(reg)
                raise TelemetryError(
                    f"cannot declare loop {loop!r} on zenoh: {_clean(exc)}"
                ) from exc
            self._loops[loop] = reg
        self._stream(loop)
        logger.debug("loop %r registered on zenoh (site %r)", loop, self._site)
        if on_command is not None:
            logger.info(
                "loop %r accepts operator commands on %s",
                loop,
                command_key(self._site, loop, None),
            )

    def unregister_loop(self, loop: str) -> None:
        """Withdraw the loop's liveliness token, state queryable and command subscriber.

        A no-op if the loop is not registered.
        """
        with self._registry_lock:
            reg = self._loops.pop(loop, None)
        if reg is not None:
            self._undeclare(reg)
            logger.debug("loop %r unregistered from zenoh", loop)

    def publish_telemetry(self, loop: str, record: Mapping[str, Any]) -> None:
        """Queue one cycle's telemetry; never blocks (see the class notes for `record`).

        Parameters
        ----------
        loop : str
            Loop name; need not be registered.
        record : Mapping[str, Any]
            The cycle fields of a telemetry record.

        Raises
        ------
        ValueError
            If `loop` is not a valid name (checked the first time a name is seen).
        """
        now = time.time()
        seqs = self._seq.get(loop) or self._stream(loop)
        with self._cond:
            seq = seqs[0]
            seqs[0] = seq + 1
            if self._stopping:
                self._discarded += 1
                return
            queued = len(self._telemetry)
            if queued == self._telemetry.maxlen:
                self._overflow += 1  # append() below discards the oldest
            self._telemetry.append((loop, seq, now, record))
            if self._parked:  # the first record of a batch wakes the thread
                self._parked = False
                self._cond.notify()

    def publish_event(self, loop: str, event: Mapping[str, Any]) -> None:
        """Queue one event; never blocks (see the class notes for `event`).

        Parameters
        ----------
        loop : str
            Loop name; need not be registered.
        event : Mapping[str, Any]
            ``kind``, ``severity``, ``message`` and optionally ``data``, ``time``.

        Raises
        ------
        ValueError
            If `loop` is not a valid name (checked the first time a name is seen).
        """
        now = time.time()
        seqs = self._seq.get(loop) or self._stream(loop)
        with self._cond:
            seq = seqs[1]
            seqs[1] = seq + 1
            if self._stopping:
                self._discarded += 1
                return
            if len(self._events) == self._events.maxlen:
                self._overflow += 1
            self._events.append((loop, seq, now, event))
            if self._parked:
                self._parked = False
                self._cond.notify()

    @property
    def dropped(self) -> int:
        """Records that will never be published (overflow, refused, invalid, discarded)."""
        return self._overflow + self._transport_errors + self._invalid + self._discarded

    @property
    def stats(self) -> SinkStats:
        """A snapshot of the sink's counters."""
        with self._cond:
            return SinkStats(
                published=self._published,
                queue_overflow=self._overflow,
                transport_errors=self._transport_errors,
                invalid=self._invalid,
                discarded=self._discarded,
                queued_telemetry=len(self._telemetry),
                queued_events=len(self._events),
            )

    @property
    def settings(self) -> ZenohSettings:
        """The settings the session was opened with."""
        return self._settings

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called."""
        return self._closed

    def close(self, timeout: float | None = None) -> None:
        """Flush for at most `timeout`, stop the thread, undeclare, close the session.

        Idempotent, and safe on a sink whose session failed to open. Records still
        queued when the time is up are counted as discarded.

        Parameters
        ----------
        timeout : float, optional
            Seconds to spend flushing and joining (default: `close_timeout`).
        """
        with self._registry_lock:
            if self._closed:
                return
            self._closed = True
            registrations = list(self._loops.values())
            self._loops.clear()
        budget = self._close_timeout if timeout is None else max(0.0, float(timeout))
        forked = os.getpid() != self._pid
        with self._cond:
            self._stopping = True
            self._flush_deadline = time.monotonic() + budget
            self._cond.notify_all()
        thread = self._thread
        if thread is not None and not forked:
            thread.join(budget + 0.5)
            if thread.is_alive():
                logger.warning("zenoh telemetry thread did not stop within %.1f s", budget + 0.5)
        with self._cond:
            self._discarded += len(self._telemetry) + len(self._events)
            self._telemetry.clear()
            self._events.clear()
        session, self._session = self._session, None
        _open_objects.discard(self)
        if session is None or forked:
            return  # nothing opened, or the session belongs to the parent process
        for reg in registrations:
            self._undeclare(reg)
        if thread is None or not thread.is_alive():
            for publisher in self._publishers.values():
                try:
                    publisher.undeclare()
                except zenoh.ZError as exc:  # pragma: no cover - best effort
                    logger.debug("undeclaring a publisher failed: %s", _clean(exc))
            self._publishers.clear()
        try:
            session.close()
        except zenoh.ZError as exc:  # pragma: no cover - best effort
            logger.warning("closing the zenoh session failed: %s", _clean(exc))
        logger.info("zenoh sink for site %r closed (%d records dropped)", self._site, self.dropped)

    def __enter__(self) -> ZenohSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"ZenohSink(site={self._site!r}, {self._settings.describe()}, {state})"

    # ---------------------------------------------------------------- internals
    def _forked(self) -> None:
        """In a forked child: the session and thread are the parent's; publish nothing."""
        self._cond = threading.Condition(threading.Lock())  # may have been held at fork
        self._registry_lock = threading.Lock()
        self._stopping = True
        self._telemetry.clear()
        self._events.clear()
        _fork_orphans.extend([self._session, self._publishers, self._loops])
        self._session, self._publishers, self._loops = None, {}, {}

    def _stream(self, loop: str) -> list[int]:
        """Sequence counters of `loop` (validating the name the first time it is seen)."""
        seqs = self._seq.get(loop)
        if seqs is None:
            validate_name(loop, "loop")
            seqs = self._seq.setdefault(loop, [0, 0])
        return seqs

    def _undeclare(self, reg: _Registration) -> None:
        reg.on_command = None  # commands already handed to asyncio are not delivered
        # token first: "alive" implies "answers"
        for what in ("token", "subscriber", "queryable"):
            obj = getattr(reg, what)
            setattr(reg, what, None)
            if obj is not None:
                try:
                    obj.undeclare()
                except zenoh.ZError as exc:
                    logger.debug("undeclaring the %s of loop %r failed: %s", what, reg.loop, exc)
        queryables, reg.replay_queryables = reg.replay_queryables, []
        for obj in queryables:
            try:
                obj.undeclare()
            except zenoh.ZError as exc:
                logger.debug("undeclaring a replay queryable of %r failed: %s", reg.loop, exc)

    def _on_replay(self, reg: _Registration, index: int, query: zenoh.Query) -> None:
        """Zenoh thread: answer a replay query from the buffer (no asyncio hand-off)."""
        stream = "telemetry" if index == 0 else "events"
        try:
            with query:
                try:
                    params = query.parameters
                    after, limit = replay_parameters(
                        {k: params.get(k) or "" for k in ("after", "limit")}
                    )
                except ReplayError as exc:
                    query.reply_err(f"{stream} replay of loop {reg.loop!r}: {exc}")
                    return
                seqs = self._seq.get(reg.loop)
                payload = self._replay[stream].reply(
                    self._site,
                    reg.loop,
                    after,
                    limit,
                    next_seq=seqs[index] if seqs else 0,
                )
                key = (telemetry_key if index == 0 else events_key)(self._site, reg.loop)
                query.reply(key, payload, encoding=_STATE_ENCODING)
        except zenoh.ZError as exc:
            logger.debug("could not answer a replay query of loop %r: %s", reg.loop, _clean(exc))

    def _on_query(self, reg: _Registration, query: zenoh.Query) -> None:
        """Zenoh thread: hand the query to the loop's asyncio loop, or answer here."""
        if reg.asyncio_loop is not None and reg.asyncio_loop.is_running():
            try:
                reg.asyncio_loop.call_soon_threadsafe(self._answer, reg, query)
                return
            except RuntimeError:  # that asyncio loop just closed: nothing races us any more
                pass
        self._answer(reg, query)

    def _on_command(self, reg: _Registration, sample: zenoh.Sample) -> None:
        """Zenoh thread: hand one command to the loop's asyncio loop (bounded)."""
        try:
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT:
                logger.debug("ignoring a %s on %s", sample.kind, key)
                return
            # a put on a wildcard key (apc/*/*/cmd/mode) arrives under that key: pass it
            # whole, so it is rejected as an unknown command instead of hitting every loop
            prefix = reg.command_prefix
            name = key[len(prefix) :] if key.startswith(prefix) else key
            payload = sample.payload.to_bytes()
            info = sample.source_info
            source = str(info.source_id.zid) if info is not None else ""
        except Exception:  # a malformed sample must never kill a zenoh thread
            logger.exception("cannot read a command sample of loop %r", reg.loop)
            return
        target = reg.asyncio_loop
        if target is None:  # registered without a running asyncio loop: deliver here
            self._deliver_command(reg, name, payload, source, counted=False)
            return
        with reg.command_lock:
            full = reg.pending_commands >= _MAX_PENDING_COMMANDS
            if full:
                reg.commands_dropped += 1
            else:
                reg.pending_commands += 1
            edge, reg.commands_dropping = reg.commands_dropping != full, full
            dropped = reg.commands_dropped
        if full:  # logged on the edges: when dropping starts, and when it stops
            if edge:
                logger.warning(
                    "loop %r: %d commands wait for the asyncio loop, dropping more "
                    "(%d dropped so far)",
                    reg.loop,
                    _MAX_PENDING_COMMANDS,
                    dropped,
                )
            return
        if edge:
            logger.info("loop %r: taking commands again (%d dropped so far)", reg.loop, dropped)
        try:
            if not target.is_running():
                raise RuntimeError("not running")
            target.call_soon_threadsafe(self._deliver_command, reg, name, payload, source)
        except RuntimeError:  # the asyncio loop stopped or closed: nobody applies commands
            with reg.command_lock:
                reg.pending_commands -= 1
            logger.debug("loop %r: command %r dropped, its asyncio loop is gone", reg.loop, name)

    def _deliver_command(
        self, reg: _Registration, name: str, payload: bytes, source: str, *, counted: bool = True
    ) -> None:
        """On the loop's asyncio loop (or a zenoh thread): call its command callback."""
        if counted:
            with reg.command_lock:
                reg.pending_commands -= 1
        callback, edge = reg.on_command, reg.command_edge
        if callback is None or edge is None:
            return  # unregistered meanwhile
        try:
            callback(name, payload, source)
        except Exception as exc:
            edge.fault(f"{type(exc).__name__}: {exc}")
            return
        edge.ok()

    def _answer(self, reg: _Registration, query: zenoh.Query) -> None:
        try:
            with query:  # drops (finalises) the query when done
                try:
                    payload = encode(reg.state())
                except Exception as exc:
                    reg.edge.fault(f"{type(exc).__name__}: {exc}")
                    query.reply_err(f"state of loop {reg.loop!r} unavailable: {exc}")
                    return
                reg.edge.ok()
                query.reply(state_key(self._site, reg.loop), payload, encoding=_STATE_ENCODING)
        except zenoh.ZError as exc:
            logger.debug("could not answer a state query of loop %r: %s", reg.loop, _clean(exc))

    def _run(self) -> None:
        """Publisher thread: take every queued record in one go, events first, until stopped."""
        overflow_seen = 0
        overflowing = False
        last_yield = time.perf_counter()
        while True:
            with self._cond:
                while not self._events and not self._telemetry and not self._stopping:
                    self._parked = True  # the next record notifies (not polled)
                    self._cond.wait()
                    last_yield = time.perf_counter()  # waiting released the GIL
                self._parked = False
                if not self._events and not self._telemetry:
                    break  # stopping and flushed
                if self._stopping and time.monotonic() > self._flush_deadline:
                    break
                batch = [("events", item) for item in self._events]
                batch += [("telemetry", item) for item in self._telemetry]
                self._events.clear()
                self._telemetry.clear()
                overflow = self._overflow
            if overflow != overflow_seen:
                if not overflowing:
                    logger.warning(
                        "telemetry queue full: dropping the oldest records "
                        "(the zenoh publisher cannot keep up)"
                    )
                    overflowing = True
                overflow_seen = overflow
            for k, (stream, item) in enumerate(batch):
                if self._stopping and time.monotonic() > self._flush_deadline:
                    with self._cond:
                        self._discarded += len(batch) - k
                    return
                self._handle(stream, item)
                now = time.perf_counter()
                if now - last_yield >= _GIL_SLICE:
                    # Working through a backlog, this thread would keep the GIL for the
                    # whole switch interval (5 ms) whenever the control loop wants it.
                    time.sleep(0)
                    last_yield = time.perf_counter()
            if overflowing:
                with self._cond:
                    drained = not self._telemetry and not self._events
                    overflow = self._overflow
                if drained and overflow == overflow_seen:
                    logger.info("telemetry queue drained (%d records dropped so far)", overflow)
                    overflowing = False

    def _build(self, stream: str, item: _Item) -> bytes:
        loop, seq, now, fields = item
        if stream == "telemetry" and type(fields) is CycleRecord:
            # the loop's own record: plain JSON values of the schema, encoded directly
            return encode_cycle_record(fields, self._site, loop, seq, self.dropped, now)
        given = {k: v for k, v in fields.items() if k not in _STAMPED}
        given.setdefault("time", now)
        if stream == "telemetry":
            record = telemetry_record(
                site=self._site, loop=loop, seq=seq, dropped=self.dropped, **given
            )
        else:
            record = event_record(site=self._site, loop=loop, seq=seq, **given)
        return encode(record)

    def _handle(self, stream: str, item: _Item) -> None:
        try:
            payload = self._build(stream, item)
        except Exception as exc:  # a bad record must never stop the thread
            self._invalid += 1
            self._invalid_edge[stream].fault(f"loop {item[0]!r}: {exc}")
            return
        self._invalid_edge[stream].ok()
        self._replay[stream].add(item[0], item[1], payload)
        try:
            self._deliver(stream, item[0], payload)
        except Exception as exc:  # zenoh.ZError, or anything a transport raises
            self._transport_errors += 1
            self._transport_edge.fault(_clean(exc))
            return
        self._published += 1
        self._transport_edge.ok()

    def _deliver(self, stream: str, loop: str, payload: bytes) -> None:
        """Put one encoded record on the wire (publisher thread only)."""
        publisher = self._publishers.get((stream, loop))
        if publisher is None:
            session = self._session
            if session is None:
                raise TelemetryError("the zenoh session is closed")
            if stream == "telemetry":
                publisher = session.declare_publisher(
                    telemetry_key(self._site, loop),
                    encoding=_TELEMETRY_ENCODING,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA,
                    express=False,
                )
            else:
                publisher = session.declare_publisher(
                    events_key(self._site, loop),
                    encoding=_EVENT_ENCODING,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.INTERACTIVE_HIGH,
                    express=True,
                )
            self._publishers[(stream, loop)] = publisher
        publisher.put(payload)


# --------------------------------------------------------------------------------------
# subscriber side
# --------------------------------------------------------------------------------------
RecordCallback = Callable[[str, str, str, bytes], None]
"""``(stream, site, loop, payload)``; `stream` is ``"telemetry"`` or ``"events"``."""

AliveCallback = Callable[[str, str, bool], None]
"""``(site, loop, alive)``."""


def _split_key(key: str) -> tuple[str, str]:
    parts = key.split("/")
    return (parts[1], parts[2]) if len(parts) == 4 else ("?", key)


class ZenohListener:
    """Receive telemetry, events and liveliness of gateways (subscriber side).

    Callbacks run on zenoh threads: hand data to asyncio with
    ``loop.call_soon_threadsafe``. An exception in a callback is logged, not raised.

    Parameters
    ----------
    settings : ZenohSettings
        Usually :meth:`ZenohSettings.loopback_client` or a client of a router.
    on_record : callable
        ``on_record(stream, site, loop, payload)`` for every telemetry record and event;
        `payload` is the UTF-8 JSON as received.
    on_alive : callable, optional
        ``on_alive(site, loop, alive)`` when a loop's liveliness token appears or goes,
        including (history) the tokens alive when the listener starts.
    site, loop : str, optional
        Only these (``None``: any).

    Raises
    ------
    TelemetryError
        If the session cannot be opened or the subscriptions declared.
    ValueError
        If `site` or `loop` is not a valid name.
    """

    def __init__(
        self,
        settings: ZenohSettings,
        on_record: RecordCallback,
        on_alive: AliveCallback | None = None,
        *,
        site: str | None = None,
        loop: str | None = None,
    ) -> None:
        self._keys = (telemetry_key(site, loop), events_key(site, loop), alive_key(site, loop))
        self._on_record = on_record
        self._on_alive = on_alive
        self._closed = False
        self._lock = threading.Lock()
        self._subscribers: list[Any] = []
        self._session: zenoh.Session | None = _open_session(settings)
        try:
            tkey, ekey, akey = self._keys
            self._subscribers.append(
                self._session.declare_subscriber(tkey, lambda s: self._record("telemetry", s))
            )
            self._subscribers.append(
                self._session.declare_subscriber(ekey, lambda s: self._record("events", s))
            )
            if on_alive is not None:
                self._subscribers.append(
                    self._session.liveliness().declare_subscriber(akey, self._alive, history=True)
                )
        except zenoh.ZError as exc:
            self.close()
            raise TelemetryError(f"cannot subscribe to telemetry: {_clean(exc)}") from exc
        _track(self)

    @property
    def key_exprs(self) -> tuple[str, str, str]:
        """The telemetry, events and liveliness key expressions subscribed to."""
        return self._keys

    def _record(self, stream: str, sample: zenoh.Sample) -> None:
        try:
            site, loop = _split_key(str(sample.key_expr))
            self._on_record(stream, site, loop, sample.payload.to_bytes())
        except Exception:
            logger.exception("telemetry callback failed")

    def _alive(self, sample: zenoh.Sample) -> None:
        try:
            site, loop = _split_key(str(sample.key_expr))
            if self._on_alive is not None:
                self._on_alive(site, loop, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            logger.exception("liveliness callback failed")

    def get_state(self, site: str, loop: str, *, timeout: float = 2.0) -> dict[str, Any]:
        """Query one loop's state (blocking; not on an asyncio loop that serves it).

        Parameters
        ----------
        site, loop : str
            The loop to ask.
        timeout : float
            Seconds to wait for the answer.

        Returns
        -------
        dict
            The decoded JSON state.

        Raises
        ------
        TelemetryError
            If nobody answers within `timeout`, or the loop answers with an error.
        """
        session = self._session
        if session is None:
            raise TelemetryError("the zenoh listener is closed")
        key = state_key(site, loop)
        try:
            replies = list(session.get(key, timeout=timeout))
        except zenoh.ZError as exc:
            raise TelemetryError(f"state query {key} failed: {_clean(exc)}") from exc
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        if replies and replies[0].err is not None:
            raise TelemetryError(f"{key}: {replies[0].err.payload.to_string()}")
        raise TelemetryError(f"no answer to {key} within {timeout:g} s")

    def close(self) -> None:
        """Undeclare the subscriptions and close the session; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        _open_objects.discard(self)
        session, self._session = self._session, None
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError as exc:  # pragma: no cover - best effort
                logger.debug("undeclaring a subscriber failed: %s", _clean(exc))
        self._subscribers.clear()
        if session is not None:
            try:
                session.close()
            except zenoh.ZError as exc:  # pragma: no cover - best effort
                logger.warning("closing the zenoh session failed: %s", _clean(exc))

    def _forked(self) -> None:
        """In a forked child: the session is the parent's; never touch it."""
        self._lock = threading.Lock()
        self._closed = True
        _fork_orphans.extend([self._session, self._subscribers])
        self._session, self._subscribers = None, []

    def __enter__(self) -> ZenohListener:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ZenohListener({self._keys[0]}, {'closed' if self._closed else 'open'})"

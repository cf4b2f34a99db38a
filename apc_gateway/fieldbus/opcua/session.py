"""The session side of the OPC UA adapter: open one connection, and dispose of one.

A connection attempt is: local security material (:func:`~.security.load_material`), the
endpoint (:func:`~.security.choose_endpoint`), the server certificate check, the secure
channel and the session (asyncua's ``Client.connect``, with asyncua's own reconnection
off), then the node table (:func:`~.nodes.prepare`). Every failure leaves as a translated
:class:`~.errors.Refused`; the adapter owns the schedule (backoff, background attempts).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from apc_gateway.config.models import OpcUaPlant

from ..base import FieldbusError, FieldbusTimeout, LinkBackoff, NotConnectedError, cancel_requested
from .errors import OpcUaNodeError, OpcUaSecurityError, Refused, Refuser
from .lib import (
    Client,
    SecurityPolicyBasic256Sha256,
    UaClientState,
    kill,
    report_channel_faults,
    ua,
)
from .nodes import NodeRef, Session, prepare
from .security import (
    check_server_certificate,
    check_token_policy,
    choose_endpoint,
    load_material,
    session_refusal,
)

__all__ = [
    "CLIENT_URI_DEFAULT",
    "SESSION_TIMEOUT_MS",
    "Connection",
    "OpcUaStats",
    "dispose",
    "open_session",
]

_log = logging.getLogger("apc_gateway.fieldbus.opcua")

CLIENT_URI_DEFAULT = "urn:apc-gateway:client"
SESSION_TIMEOUT_MS = 60_000


@dataclass
class OpcUaStats:
    """Counters of one adapter (for diagnostics and tests).

    Attributes
    ----------
    requests : int
        Read and Write service calls sent.
    timeouts : int
        Calls not answered within ``timeout_s``.
    connect_failures : int
        Failed connection attempts (including security refusals).
    reconnects : int
        Sessions opened after the first one.
    write_refusals : int
        Write calls the server refused (in part or whole).
    rtt_last_s : float
        Duration of the last successful call (s).
    last_error : str
        The last failure, without the endpoint.
    security : str
        Of the current (or last) session, e.g. ``"Basic256Sha256 SignAndEncrypt, user
        'operator'"`` or ``"None, anonymous"``.
    namespace_index : int or None
        Index of ``plant.namespace_uri`` on the server at the last connect.
    stray_cancellations : int
        Cancellations raised by asyncua although the calling task was not cancelled
        (e.g. ``CancelledWithResultError`` when a reply races the timeout), translated
        into :class:`~apc_gateway.fieldbus.base.FieldbusTimeout` /
        :class:`~apc_gateway.fieldbus.base.FieldbusError`.
    """

    requests: int = 0
    timeouts: int = 0
    connect_failures: int = 0
    reconnects: int = 0
    write_refusals: int = 0
    rtt_last_s: float = math.nan
    last_error: str = ""
    security: str = ""
    namespace_index: int | None = None
    stray_cancellations: int = 0


async def open_session(
    plant: OpcUaPlant,
    base_dir: Path,
    refs: Mapping[tuple[str, str], NodeRef],
    read_names: Sequence[str],
    write_names: Sequence[str],
    timeout_s: float,
    refuse: Refuser,
) -> Session:
    """One connection: endpoints, checks, secure channel, session, node table.

    Parameters
    ----------
    plant : OpcUaPlant
    base_dir : Path
        Directory relative security paths are resolved against.
    refs, read_names, write_names
        See :func:`~.nodes.prepare`.
    timeout_s : float
        Bound of each request of the handshake (s); the caller bounds the whole attempt.
    refuse : Refuser

    Returns
    -------
    Session
        With ``security`` set, e.g. ``"Basic256Sha256 SignAndEncrypt, user 'operator'"``.

    Raises
    ------
    Refused
        Every failure, translated (security, nodes, transport).
    """
    sec = plant.security
    material = await load_material(sec, base_dir, refuse) if sec is not None else None
    endpoint = await choose_endpoint(plant, timeout_s, refuse)
    client = Client(plant.endpoint, timeout=timeout_s)
    report_channel_faults(client)
    client.name = client.description = "apc-gateway"
    client.product_uri = "urn:apc-gateway"
    client.application_uri = sec.application_uri if sec is not None else CLIENT_URI_DEFAULT
    client.session_timeout = SESSION_TIMEOUT_MS
    user = None
    if sec is not None and material is not None:
        server_cert = await check_server_certificate(endpoint, sec, material, refuse)
        mode = getattr(ua.MessageSecurityMode, sec.mode)
        try:
            # what Client.set_security does, minus its file loading and its warning
            # about the host name (the URI, which matters, is checked above)
            policy = SecurityPolicyBasic256Sha256(
                server_cert, material.certificate, material.key, mode
            )
            client.security_policy = policy
            client.uaclient.set_security(policy)
        except Exception as exc:
            raise refuse(
                OpcUaSecurityError, f"cannot set up {sec.policy} {sec.mode}: {exc}"
            ) from None
        if sec.username is not None:
            user = sec.username
            client.set_user(sec.username)
            client.set_password(material.password or "")
    check_token_policy(endpoint, user, refuse)
    security = (f"{sec.policy} {sec.mode}" if sec is not None else "None") + (
        f", user {user!r}" if user else ", anonymous"
    )
    try:
        await client.connect()
    except asyncio.CancelledError:
        kill(client)
        raise
    except Exception as exc:
        kill(client)
        raise session_refusal(exc, sec, user, material, timeout_s, refuse) from None
    try:
        session = await prepare(client, plant, refs, read_names, write_names, timeout_s, refuse)
    except BaseException:
        await dispose(client, timeout_s, refuse.where)
        raise
    session.security = security
    return session


async def dispose(client: Client, timeout_s: float, where: str) -> None:
    """Close a client's session politely (bounded by ``timeout_s``), then kill it."""
    try:
        if client.uaclient.state is UaClientState.CONNECTED:
            async with asyncio.timeout(timeout_s):
                await client.disconnect()
    except asyncio.CancelledError as exc:
        if cancel_requested():
            raise
        _log.debug("OPC UA %s: stray cancellation while closing: %r", where, exc)
    except Exception as exc:  # never let cleanup raise (TimeoutError included)
        _log.debug("OPC UA %s: error while closing: %r", where, exc)
    finally:
        kill(client)


class Connection:
    """The session of one adapter: background attempts, backoff, the live session.

    Parameters
    ----------
    plant : OpcUaPlant
    base_dir : Path
    refs : Mapping[tuple[str, str], NodeRef]
    read_names, write_names : Sequence[str]
        See :func:`~.nodes.prepare`.
    timeout_s : float
        How long a request waits for a running attempt (s).
    connect_timeout_s : float
        Bound of one attempt (s).
    clock : Callable[[], float]
        Monotonic clock (s) of the backoff.
    stats : OpcUaStats
        The adapter's counters (connect failures, reconnects, security, last error).
    """

    def __init__(
        self,
        plant: OpcUaPlant,
        base_dir: Path,
        refs: Mapping[tuple[str, str], NodeRef],
        read_names: Sequence[str],
        write_names: Sequence[str],
        *,
        timeout_s: float,
        connect_timeout_s: float,
        clock: Callable[[], float],
        stats: OpcUaStats,
    ) -> None:
        self._plant = plant
        self._base_dir = base_dir
        self._refs = refs
        self._read_names = tuple(read_names)
        self._write_names = tuple(write_names)
        self._timeout = timeout_s
        self._connect_timeout = connect_timeout_s
        self._where = plant.endpoint
        self._refuse = Refuser(self._where)
        self.stats = stats
        self.session: Session | None = None
        self.closed = False
        self._task: asyncio.Task[FieldbusError | None] | None = None
        self._background: set[asyncio.Task[None]] = set()
        self._ever_connected = False
        self.link = LinkBackoff(
            f"OPC UA {self._where}", plant.reconnect_initial_s, plant.reconnect_max_s, clock, _log
        )

    @property
    def connected(self) -> bool:
        """Whether a session is up (as far as we know)."""
        s = self.session
        return s is not None and s.client.uaclient.state is UaClientState.CONNECTED

    async def connect(self) -> None:
        """One attempt (or wait for the running one), bounded by ``connect_timeout_s``."""
        self.closed = False
        if self.connected:
            return
        task = self._task or self._start()
        await asyncio.wait({task})
        self._take(task)

    async def close(self) -> None:
        """Close the session and stop any attempt (idempotent, bounded by ``timeout_s``)."""
        self.closed = True
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
            await asyncio.wait({task})  # never raises the attempt's outcome
        session, self.session = self.session, None
        if session is not None:
            await self.dispose(session.client)
        pending = [t for t in self._background if not t.done()]
        if pending:
            await asyncio.wait(pending, timeout=self._timeout + 0.5)

    async def ensure(self) -> Session:
        """The live session, or one made now (waiting at most ``timeout_s``).

        Raises
        ------
        NotConnectedError
            Closed, inside the backoff interval, or the attempt is still running.
        FieldbusError
            The attempt this call made or waited for failed (its translated error).
        """
        if self.closed:
            raise NotConnectedError(f"OPC UA {self._where}: adapter closed")
        session = self.session
        if session is not None:
            if session.client.uaclient.state is UaClientState.CONNECTED:
                return session
            self.drop("connection closed by the server")
        task = self._task
        if task is None:
            wait = self.link.wait()
            if wait > 0:
                raise NotConnectedError(
                    f"OPC UA {self._where}: not connected ({self.stats.last_error}); "
                    f"next attempt in {wait:.3g} s"
                )
            task = self._start()
        done, _ = await asyncio.wait({task}, timeout=self._timeout)
        if not done:
            raise NotConnectedError(
                f"OPC UA {self._where}: connecting, no session after {self._timeout:g} s "
                "(the attempt goes on in the background)"
            )
        self._take(task)
        session = self.session
        if session is None:  # closed meanwhile
            raise NotConnectedError(f"OPC UA {self._where}: adapter closed")
        return session

    def _start(self) -> asyncio.Task[FieldbusError | None]:
        task = asyncio.get_running_loop().create_task(
            self._attempt(), name=f"opcua connect {self._where}"
        )
        self._task = task
        return task

    def _take(self, task: asyncio.Task[FieldbusError | None]) -> None:
        """Consume a finished attempt: raise its error (if it failed)."""
        if self._task is task:
            self._task = None
        if task.cancelled():  # by close()
            raise NotConnectedError(f"OPC UA {self._where}: adapter closed")
        err = task.result()
        if err is not None:
            raise err

    async def _attempt(self) -> FieldbusError | None:
        """One connection attempt; bookkeeping included. Returns the error, never raises."""
        err: FieldbusError | None = None
        reason = ""
        session: Session | None = None
        try:
            async with asyncio.timeout(self._connect_timeout):
                session = await self._open()
        except Refused as exc:
            err, reason = exc.error, exc.reason
        except TimeoutError:
            reason = f"no session within {self._connect_timeout:g} s"
            err = FieldbusTimeout(f"OPC UA {self._where}: {reason}")
        except asyncio.CancelledError as exc:
            if cancel_requested():  # close() cancelled the attempt
                raise
            self.stats.stray_cancellations += 1
            reason = f"connect failed: stray cancellation inside asyncua ({type(exc).__name__})"
            err = FieldbusError(f"OPC UA {self._where}: {reason}")
        except Exception as exc:  # defensive: nothing may escape untranslated
            reason = f"connect failed: {exc!r}"
            err = FieldbusError(f"OPC UA {self._where}: {reason}")
        if err is not None:
            self.stats.connect_failures += 1
            # a refusal is logged at ERROR whenever its reason changes (an operator
            # must see "wrong password" even if the fault started as "refused")
            kind = reason if isinstance(err, OpcUaSecurityError | OpcUaNodeError) else ""
            self.stats.last_error = reason
            self.link.failed_attempt(reason, kind)
            return err
        assert session is not None
        self.stats.security = session.security
        self.stats.namespace_index = session.namespace_index
        if self.closed:
            await self.dispose(session.client)
            return NotConnectedError(f"OPC UA {self._where}: adapter closed")
        self.session = session
        if self._task is asyncio.current_task():
            # consumed by installing the session: a later call must not take this
            # finished attempt for the outcome of a new one (the session may be gone)
            self._task = None
        if self._ever_connected:
            self.stats.reconnects += 1
            _log.debug("OPC UA %s: connected again (%s)", self._where, self.stats.security)
        else:
            _log.info("OPC UA %s: connected (%s)", self._where, self.stats.security)
        self._ever_connected = True
        return None

    async def _open(self) -> Session:
        return await open_session(
            self._plant,
            self._base_dir,
            self._refs,
            self._read_names,
            self._write_names,
            self._connect_timeout,
            self._refuse,
        )

    async def dispose(self, client: Client) -> None:
        """Close one client politely (bounded by ``timeout_s``), then kill it."""
        await dispose(client, self._timeout, self._where)

    def discard(self) -> None:
        """Give up the session without waiting (a polite close runs in the background)."""
        session, self.session = self.session, None
        if session is None:
            return
        _kill_later = session.client
        if _kill_later.uaclient.state is not UaClientState.CONNECTED:
            kill(_kill_later)
            return
        task = asyncio.get_running_loop().create_task(self.dispose(_kill_later))
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    def drop(self, reason: str) -> None:
        """Give up the session after a fault; schedule the reconnection."""
        self.discard()
        self.stats.last_error = reason
        self.link.dropped(reason)

    def recovered(self) -> None:
        """A request succeeded: the link is healthy (logged once after a fault)."""
        self.link.recovered()

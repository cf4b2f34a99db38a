"""The OPC UA adapter: one server (PLC) behind the ``FieldbusAdapter`` interface.

:class:`OpcUaAdapter` on top of asyncua 2.1's ``Client`` (through :mod:`.lib`). What it
adds to the library, beyond :mod:`.nodes` (node ids, typed values) and :mod:`.security`
(material, endpoint and certificate checks):

One request per direction per cycle
    Each :meth:`~OpcUaAdapter.read` is one Read service call of all values (DataValues
    with their StatusCodes), each :meth:`~OpcUaAdapter.write` one Write service call with
    typed Variants and no timestamps. A Read answered with a ServiceFault that leaves the
    session intact makes every signal BAD; a Bad status per written item, or a
    ServiceFault for the Write, raises :class:`~.errors.OpcUaWriteRefusedError`.
Timeouts and reconnection
    Every Read/Write is bounded by ``timeout_s`` (``asyncio.timeout``); a timeout raises
    :class:`~apc_gateway.fieldbus.base.FieldbusTimeout` and the session is given up.
    asyncua's own reconnection is off: the adapter makes a new client and session, with
    exponential backoff from ``reconnect_initial_s`` to ``reconnect_max_s`` (also after a
    failed *first* connect, and after security refusals, which never retry at full
    speed). A connection attempt runs as a task: :meth:`~OpcUaAdapter.read` and
    :meth:`~OpcUaAdapter.write` wait for it at most ``timeout_s`` (then raise
    NotConnectedError and let it finish in the background, bounded by
    ``connect_timeout_s``) and raise
    :class:`~apc_gateway.fieldbus.base.NotConnectedError` at once inside the backoff
    interval, so a dead server never stalls the loop.
Nothing but FieldbusError leaves
    A cancellation asyncua raises although the calling task was not cancelled (its
    ``wait_for2`` raises ``CancelledWithResultError`` when a reply races our timeout,
    which Python 3.11's ``asyncio.timeout`` does not convert) is a timeout; only a
    genuine cancellation (``Task.cancelling() > 0``) passes.
Logging on the edge
    ERROR when communication fails (again when the kind of failure changes, e.g. from
    "connection refused" to "wrong password"), DEBUG while it stays down, INFO on
    recovery; a signal's status going non-Good is logged (WARNING) when it starts or
    changes and (INFO) when it ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from apc_gateway.config.models import OpcUaPlant

from ..base import (
    FieldbusError,
    FieldbusTimeout,
    InvalidCommandError,
    NotConnectedError,
    Quality,
    Reading,
    SignalValue,
    cancel_requested,
)
from .errors import (
    SESSION_LOST,
    OpcUaCommandError,
    OpcUaWriteRefusedError,
)
from .lib import status_name, ua
from .nodes import OpcUaPoint, Session, check_names, decode, encode, parse_node
from .session import Connection, OpcUaStats

__all__ = ["OpcUaAdapter", "OpcUaStats"]

_log = logging.getLogger("apc_gateway.fieldbus.opcua")


@dataclass(frozen=True)
class _WholeRefusal:
    status: str


class OpcUaAdapter:
    """OPC UA client of one server (PLC), implementing the ``FieldbusAdapter`` protocol.

    Parameters
    ----------
    plant : OpcUaPlant
        The ``[plant]`` section of a loop file (endpoint, namespace URI, timeouts,
        backoff, security).
    reads : Sequence[OpcUaPoint]
        Signals returned by :meth:`read`, in this order.
    writes : Sequence[OpcUaPoint]
        Signals accepted by :meth:`write`.
    base_dir : Path
        Directory that relative paths of ``plant.security`` (certificates, trust
        directory, secret files) are resolved against: the loop file's directory.
    clock : Callable[[], float], optional
        Monotonic clock (s) for the reading timestamps and the reconnection backoff.
    connect_timeout_s : float, optional
        Bound of one connection attempt (endpoints, secure channel, session, node
        types), s; default ``max(2, 4 * timeout_s)``.

    Raises
    ------
    ValueError
        Duplicate or empty names, or a node id that is not OPC UA syntax.

    Notes
    -----
    Nothing is read from disk and nothing is connected here. A read or write blocks for
    at most ``timeout_s`` for the call, plus at most ``timeout_s`` waiting for a
    connection attempt when the link is down and the backoff interval has elapsed.
    """

    def __init__(
        self,
        plant: OpcUaPlant,
        reads: Sequence[OpcUaPoint],
        writes: Sequence[OpcUaPoint],
        *,
        base_dir: Path = Path(),
        clock: Callable[[], float] = time.monotonic,
        connect_timeout_s: float | None = None,
    ) -> None:
        self._plant = plant
        self._base_dir = Path(base_dir)
        self._clock = clock
        self._reads = tuple(reads)
        self._writes = {p.name: p for p in writes}
        check_names(self._reads, "reads")
        check_names(tuple(writes), "writes")
        self._refs = {
            **{("r", p.name): parse_node(p.node_id, f"read {p.name}") for p in self._reads},
            **{("w", p.name): parse_node(p.node_id, f"write {p.name}") for p in writes},
        }
        self._timeout = float(plant.timeout_s)
        self._connect_timeout = float(
            connect_timeout_s if connect_timeout_s is not None else max(2.0, 4.0 * self._timeout)
        )
        if not (math.isfinite(self._connect_timeout) and self._connect_timeout > 0):
            raise ValueError(f"connect_timeout_s must be > 0, got {connect_timeout_s!r}")
        self.stats = OpcUaStats()
        self._where = plant.endpoint
        self._lock = asyncio.Lock()
        self._conn = Connection(
            plant,
            self._base_dir,
            self._refs,
            [p.name for p in self._reads],
            list(self._writes),
            timeout_s=self._timeout,
            connect_timeout_s=self._connect_timeout,
            clock=clock,
            stats=self.stats,
        )
        self._bad_signals: dict[str, str] = {}
        # per signal: the WriteValue of its node, reused (key "": the session they belong to)
        self._write_values: dict[str, Any] = {}

    # ------------------------------------------------------------------ properties
    @property
    def plant(self) -> OpcUaPlant:
        """The ``[plant]`` section this adapter was built from."""
        return self._plant

    @property
    def connected(self) -> bool:
        """Whether a session is up (as far as the adapter knows)."""
        return self._conn.connected

    # ------------------------------------------------------------------ interface
    async def connect(self) -> None:
        """Open a session: one attempt of at most ``connect_timeout_s``.

        Raises
        ------
        OpcUaSecurityError
            A security refusal (see the class); the message says what and why.
        OpcUaNodeError
            A node does not exist or has a type that cannot carry a number.
        FieldbusError
            The server could not be reached or did not answer in time; the backoff
            schedule of :meth:`read` / :meth:`write` starts from now.
        """
        with self._edge("connect"):
            await self._conn.connect()

    async def read(self) -> Reading:
        """Read every read signal in one Read service call.

        Returns
        -------
        Reading
            A value for every read point with its quality; ``meta["requests"]`` = 1.

        Raises
        ------
        NotConnectedError
            No session and none could be made now (``str()`` says why).
        OpcUaSecurityError, OpcUaNodeError
            A connection attempt made by this call was refused.
        FieldbusTimeout
            No answer within ``timeout_s`` (the session is given up).
        FieldbusError
            The connection was lost or the answer was incoherent.
        """
        try:
            return await self._read()
        except (FieldbusError, InvalidCommandError):
            raise
        except BaseException as exc:
            translated = self._escaped("read", exc)
            if translated is None:
                raise
            raise translated from (None if isinstance(exc, asyncio.CancelledError) else exc)

    async def _read(self) -> Reading:
        async with self._lock:
            session = await self._conn.ensure()
            started = self._clock()
            results = await self._call("read", session, session.read_params)
            finished = self._clock()
            names = session.read_names
            if isinstance(results, _WholeRefusal):
                detail = f"read refused: {results.status}"
                values = {n: SignalValue(math.nan, Quality.BAD, detail) for n in names}
            else:
                if len(results) != len(names):
                    reason = f"read answered with {len(results)} values, expected {len(names)}"
                    self._conn.drop(reason)
                    raise FieldbusError(f"OPC UA {self._where}: {reason}")
                values = {n: decode(dv) for n, dv in zip(names, results, strict=True)}
            self._conn.recovered()
            self._log_quality(values)
        return Reading(values, started, finished, {"requests": 1.0})

    async def write(self, commands: Mapping[str, float]) -> None:
        """Write commands (engineering units) by signal name, in one Write service call.

        Parameters
        ----------
        commands : Mapping[str, float]
            Value by write-point name. Integer types are rounded half away from zero
            and range-checked; Boolean takes 0 or 1.

        Raises
        ------
        OpcUaCommandError
            Unknown signal, value not finite or out of the range of the node's type;
            nothing was sent.
        OpcUaWriteRefusedError
            The server refused items (the others were written) or the whole request.
        NotConnectedError, OpcUaSecurityError, FieldbusTimeout, FieldbusError
            As for :meth:`read`.
        """
        if not commands:
            return
        try:
            await self._write(commands)
        except (FieldbusError, InvalidCommandError):
            raise
        except BaseException as exc:
            translated = self._escaped("write", exc)
            if translated is None:
                raise
            raise translated from (None if isinstance(exc, asyncio.CancelledError) else exc)

    async def _write(self, commands: Mapping[str, float]) -> None:
        checked: dict[str, float] = {}
        for name, value in commands.items():
            if name not in self._writes:
                raise OpcUaCommandError(name, "not a write signal of this adapter")
            try:
                v = float(value)
            except (TypeError, ValueError):
                raise OpcUaCommandError(name, f"{value!r} is not a number") from None
            if not math.isfinite(v):
                raise OpcUaCommandError(name, f"{v!r} is not a finite number")
            checked[name] = v
        async with self._lock:
            session = await self._conn.ensure()
            items = []
            cache = self._write_values
            if cache.get("") is not session:  # a new session: new node ids
                cache.clear()
                cache[""] = session
            for name, v in checked.items():
                variant = encode(name, v, session.write_types[name])
                item = cache.get(name)
                if item is None:
                    item = cache[name] = ua.WriteValue(
                        NodeId=session.write_nodes[name],
                        AttributeId=ua.AttributeIds.Value,
                        # no timestamps: many PLCs refuse writes that carry them
                        Value=ua.DataValue(Value=variant, StatusCode=None),
                    )
                else:  # serialised under the lock, in this call: reusing it is safe
                    item.Value.Value = variant
                items.append(item)
            params = ua.WriteParameters(NodesToWrite=items)
            results = await self._call("write", session, params)
            names = list(checked)
            if isinstance(results, _WholeRefusal):
                self._conn.recovered()
                self.stats.write_refusals += 1
                raise OpcUaWriteRefusedError(
                    dict.fromkeys(names, results.status), whole_request=True
                )
            if len(results) != len(names):
                reason = f"write answered with {len(results)} results, expected {len(names)}"
                self._conn.drop(reason)
                raise FieldbusError(f"OPC UA {self._where}: {reason}")
            refusals = {
                n: status_name(st.value)
                for n, st in zip(names, results, strict=True)
                if st.is_bad()
            }
            self._conn.recovered()
        if refusals:
            self.stats.write_refusals += 1
            raise OpcUaWriteRefusedError(refusals)

    async def close(self) -> None:
        """Close the session (idempotent, bounded by ``timeout_s``).

        :meth:`read` and :meth:`write` then raise :class:`NotConnectedError` until
        :meth:`connect` is called again.
        """
        await self._conn.close()

    def _log_quality(self, values: Mapping[str, SignalValue]) -> None:
        """Log signals whose status became non-Good or changed (grouped), and recoveries."""
        started: dict[tuple[str, str], list[str]] = {}
        ended: list[str] = []
        for name, sv in values.items():
            if sv.quality is Quality.GOOD:
                if self._bad_signals.pop(name, None) is not None:
                    ended.append(name)
            elif self._bad_signals.get(name) != sv.detail:
                self._bad_signals[name] = sv.detail
                started.setdefault((sv.quality.name, sv.detail), []).append(name)
        for (quality, detail), names in started.items():
            _log.warning("OPC UA %s: %s %s: %s", self._where, ", ".join(names), quality, detail)
        if ended:
            _log.info("OPC UA %s: %s Good again", self._where, ", ".join(ended))

    # ------------------------------------------------------------------ requests
    def _escaped(self, what: str, exc: BaseException) -> FieldbusError | None:
        """The error to raise for an exception that escaped ``what`` (as :meth:`_edge`).

        None for a genuine cancellation (or interpreter exit): raise it again; anything
        else becomes a :class:`FieldbusError` and the session is given up.
        """
        if isinstance(exc, asyncio.CancelledError):
            if cancel_requested():
                return None
            self.stats.stray_cancellations += 1
            reason = f"{what} failed: stray cancellation inside asyncua ({type(exc).__name__})"
            self._conn.drop(reason)
            return FieldbusError(f"OPC UA {self._where}: {reason}")
        if not isinstance(exc, Exception):
            return None  # KeyboardInterrupt, SystemExit: not ours to translate
        reason = f"{what} failed: {exc!r}"
        self._conn.drop(reason)
        return FieldbusError(f"OPC UA {self._where}: {reason}")

    @contextlib.contextmanager
    def _edge(self, what: str) -> Iterator[None]:
        """Translate whatever escapes ``what`` into the FieldbusError tree.

        A genuine cancellation of the calling task passes; a stray one (raised by asyncua
        although nobody cancelled us) and any exception that is not ours become a
        :class:`FieldbusError`, and the session is given up (its state is unknown).
        """
        try:
            yield
        except (FieldbusError, InvalidCommandError):
            raise
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            self.stats.stray_cancellations += 1
            reason = f"{what} failed: stray cancellation inside asyncua ({type(exc).__name__})"
            self._conn.drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from None
        except Exception as exc:
            reason = f"{what} failed: {exc!r}"
            self._conn.drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from exc

    def _timed_out(self, what: str) -> FieldbusError:
        """Book a call that was not answered within ``timeout_s``; the error to raise."""
        if self._conn.closed:
            return NotConnectedError(f"OPC UA {self._where}: adapter closed")
        self.stats.timeouts += 1
        reason = f"no answer to {what} within {self._timeout:g} s"
        self._conn.drop(reason)
        return FieldbusTimeout(f"OPC UA {self._where}: {reason}")

    async def _call(self, what: str, session: Session, params: Any) -> Any:
        """One Read or Write service call; list of results, or a _WholeRefusal."""
        uaclient = session.client.uaclient
        call = uaclient.read if what == "read" else uaclient.write
        self.stats.requests += 1
        t0 = time.perf_counter()
        deadline = asyncio.timeout(self._timeout)
        try:
            async with deadline:
                results = await call(params)
        except TimeoutError:
            raise self._timed_out(what) from None
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            # asyncua's wait_for2 raises CancelledWithResultError when the reply and our
            # timeout land in the same event-loop iteration; asyncio.timeout (3.11) only
            # converts the exact CancelledError class, so it arrives here
            self.stats.stray_cancellations += 1
            if deadline.expired():
                raise self._timed_out(what) from None
            reason = f"{what} failed: stray cancellation inside asyncua ({type(exc).__name__})"
            self._conn.drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from None
        except ua.UaStatusCodeError as exc:
            name = status_name(exc.code)
            if name in SESSION_LOST:
                reason = f"{what} failed: {name} (session lost)"
                self._conn.drop(reason)
                raise FieldbusError(f"OPC UA {self._where}: {reason}") from None
            self.stats.rtt_last_s = time.perf_counter() - t0
            return _WholeRefusal(name)
        except Exception as exc:  # ConnectionError, UaError, anything asyncua may raise
            if self._conn.closed:
                raise NotConnectedError(f"OPC UA {self._where}: adapter closed") from None
            text = str(exc) or type(exc).__name__
            reason = f"{what} failed: {text}"
            if isinstance(exc, ConnectionError):
                reason = f"connection lost during {what} ({text})"
            self._conn.drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from exc
        self.stats.rtt_last_s = time.perf_counter() - t0
        return results

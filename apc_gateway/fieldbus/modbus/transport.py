"""One Modbus TCP connection: one outstanding transaction, one timer per request.

:class:`Connection` is an :class:`asyncio.BufferedProtocol` (the socket is read into one
preallocated buffer: a plain ``Protocol`` makes asyncio allocate 256 KiB per ``recv``,
which the allocator maps and unmaps every time). :meth:`Connection.request` writes a
framed request and returns a future of its reply frame; a single timer handle
(``loop.call_at``) bounds it. No task, no ``wait_for``, no log call per request: the
future is resolved from ``data_received`` (the reply, checked by
:func:`~apc_gateway.fieldbus.modbus.framing.screen_reply` as it arrives), from the timer
(:class:`RequestTimeoutError`), or from ``connection_lost`` (:class:`LinkLostError`). Every byte
that cannot be the reply of the request in flight (a stale or foreign reply, bytes while
nothing is asked) makes the connection unusable at once (:class:`ProtocolViolationError`, the
transport is aborted): the caller opens a new one, so a late reply can never be taken as
the answer of a later request.

asyncio runs the I/O callbacks of an event-loop iteration before its expired timers, so
a reply that is in the socket when the deadline passes (a stalled host) is taken, not
timed out.
"""

from __future__ import annotations

import asyncio
import contextlib

from .framing import Expected, reply_length, screen_reply

__all__ = [
    "Connection",
    "LinkLostError",
    "ProtocolViolationError",
    "RequestTimeoutError",
    "TransportError",
]


class TransportError(ConnectionError):
    """Base of the connection's own faults (translated by the adapter)."""


class RequestTimeoutError(TransportError):
    """No complete reply before the deadline."""


class LinkLostError(TransportError):
    """The connection closed (by the peer, a reset or :meth:`Connection.abort`)."""


class ProtocolViolationError(TransportError):
    """Bytes that cannot be the reply of the request in flight."""


_BUFFER = 1024  # a Modbus TCP frame is at most 260 bytes; more is a violation anyway


class Connection(asyncio.BufferedProtocol):
    """The protocol object of one TCP connection to a Modbus server.

    Parameters
    ----------
    loop : asyncio.AbstractEventLoop
        The event loop the connection lives on (kept: no ``get_running_loop`` per
        request).

    Attributes
    ----------
    lost : str
        Why the connection is unusable ("" while it is healthy).
    violation : str
        The framing problem that made it unusable ("" if none).
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._transport: asyncio.Transport | None = None
        self._buffer = bytearray(_BUFFER)
        self._view = memoryview(self._buffer)
        self._filled = 0
        self._expected: Expected | None = None
        self._waiter: asyncio.Future[bytes] | None = None
        self._timer: asyncio.TimerHandle | None = None
        self.lost = ""
        self.violation = ""

    # ------------------------------------------------------------------ state
    @property
    def usable(self) -> bool:
        """Connected, and nothing has made the connection unusable."""
        return self._transport is not None and not self.lost

    # --------------------------------------------------------------- protocol
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        """asyncio: the TCP connection is up."""
        self._transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        """asyncio: the connection closed; a request in flight fails at once."""
        if not self.lost:
            self.lost = f"connection closed ({exc})" if exc is not None else "connection closed"
        self._fail(LinkLostError(self.lost))
        self._transport = None

    def get_buffer(self, sizehint: int) -> memoryview:
        """asyncio: where the next bytes from the socket go."""
        if self._filled >= _BUFFER:  # cannot be one reply: the check below refuses it
            self._filled = 0
        return self._view[self._filled :]

    def buffer_updated(self, nbytes: int) -> None:
        """asyncio: ``nbytes`` arrived: the reply in flight, or a violation."""
        if self.lost:
            return  # a discarded connection: nothing of it may be taken
        self._filled += nbytes
        data = self._view[: self._filled]
        problem = screen_reply(data, self._expected)
        if problem is None and self._filled >= _BUFFER:
            problem = f"{self._filled} bytes without a complete reply"
        if problem is not None:
            self.violation = problem
            self.abort(problem)
            return
        size = reply_length(data)
        if size and self._filled >= size:  # == size: screen_reply refuses anything beyond
            reply = bytes(data)
            self._filled = 0
            self._expected = None
            waiter, self._waiter = self._waiter, None
            self._cancel_timer()
            if waiter is not None and not waiter.done():
                waiter.set_result(reply)

    def eof_received(self) -> bool:
        """asyncio: the peer half-closed: close our side too (connection_lost follows)."""
        return False

    # ---------------------------------------------------------------- requests
    def request(self, frame: bytes, expected: Expected, deadline: float) -> asyncio.Future[bytes]:
        """Send one framed request; the future resolves with its whole reply frame.

        Parameters
        ----------
        frame : bytes
            The MBAP frame of the request.
        expected : Expected
            What the reply must match (transaction id, unit, function, quantity).
        deadline : float
            Event-loop time (``loop.time()``) after which the request fails with
            :class:`RequestTimeoutError`.

        Returns
        -------
        asyncio.Future of bytes
            Fails with :class:`RequestTimeoutError`, :class:`LinkLostError` or
            :class:`ProtocolViolationError`.
        """
        fut: asyncio.Future[bytes] = self._loop.create_future()
        transport = self._transport
        if self.lost or transport is None:
            fut.set_exception(LinkLostError(self.lost or "not connected"))
            return fut
        if self._waiter is not None:  # the adapter serialises requests: a defect
            fut.set_exception(ProtocolViolationError("a request is already in flight"))
            return fut
        self._filled = 0
        self._expected = expected
        self._waiter = fut
        self._timer = self._loop.call_at(deadline, self._expire)
        transport.write(frame)
        return fut

    def abort(self, reason: str) -> None:
        """Make the connection unusable now: fail the request in flight, reset the link."""
        if not self.lost:
            self.lost = reason
        self._fail(LinkLostError(reason) if not self.violation else ProtocolViolationError(reason))
        transport = self._transport
        if transport is not None:
            with contextlib.suppress(Exception):  # never let cleanup raise
                transport.abort()

    def close(self, reason: str) -> None:
        """Give the connection up gracefully (FIN); a request in flight fails at once."""
        if not self.lost:
            self.lost = reason
        self._fail(LinkLostError(reason))
        transport = self._transport
        if transport is not None:
            with contextlib.suppress(Exception):
                transport.close()

    def forget(self) -> None:
        """The caller gave up the request in flight (e.g. it was cancelled)."""
        self._cancel_timer()
        self._waiter = None
        self._expected = None

    # ------------------------------------------------------------------ inside
    def _expire(self) -> None:
        self._timer = None
        self._fail(RequestTimeoutError("no reply in time"))

    def _cancel_timer(self) -> None:
        timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()

    def _fail(self, exc: TransportError) -> None:
        self._cancel_timer()
        waiter, self._waiter = self._waiter, None
        self._expected = None
        if waiter is not None and not waiter.done():
            waiter.set_exception(exc)

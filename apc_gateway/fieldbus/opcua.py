"""OPC UA client adapter (the only module of :mod:`apc_gateway` importing asyncua).

:class:`OpcUaAdapter` implements :class:`~apc_gateway.fieldbus.base.FieldbusAdapter` on
top of asyncua 2.1's ``Client``. What it adds to the library:

Node ids
    ``ns=N;s=...`` (literal namespace index), ``nsu=URI;s=...`` (namespace URI,
    resolved from the server's NamespaceArray at every connect) or ``s=...`` with no
    namespace part: in ``plant.namespace_uri`` when that is set (resolved at connect,
    never assumed to be 2), else namespace 0. Identifiers ``i=``, ``s=``, ``g=``, ``b=``.
    Syntax is checked when the adapter is built; existence at connect.
One request per direction per cycle
    At connect the DataType (and, for write nodes, the value and UserAccessLevel) of
    every node is read once, in one Read; write nodes get the built-in type of their
    variable (``Double``, ``Float``, ``UInt16``, ``Boolean``, ...). Each :meth:`read` is
    then one Read service call of all values (DataValues with their StatusCodes), each
    :meth:`write` one Write service call with typed Variants and no timestamps.
Quality
    Good -> GOOD, Uncertain -> UNCERTAIN (value kept), Bad -> BAD (NaN), the status
    name (e.g. ``BadDeviceFailure``) in ``detail``. A value that is not a finite number
    is BAD. A Read answered with a ServiceFault that leaves the session intact makes
    every signal BAD.
Writes
    Commands are validated before anything is sent (:class:`OpcUaCommandError`, a
    ValueError naming the signal): finite, integers rounded half away from zero and
    range-checked for their type, 0 or 1 for Boolean. A Bad status per item, or a
    ServiceFault for the request, raises :class:`OpcUaWriteRefusedError` naming the
    signals and status codes.
Timeouts and reconnection
    Every Read/Write is bounded by ``timeout_s`` (``asyncio.timeout``); a timeout raises
    :class:`~apc_gateway.fieldbus.base.FieldbusTimeout` and the session is given up.
    asyncua's own reconnection is off: the adapter makes a new client and session,
    with exponential backoff from ``reconnect_initial_s`` to ``reconnect_max_s``
    (also after a failed *first* connect, and after security refusals, which never
    retry at full speed). A connection attempt runs as a task: :meth:`read` and
    :meth:`write` wait for it at most ``timeout_s`` (then raise NotConnectedError and
    let it finish in the background, bounded by ``connect_timeout_s``) and raise
    :class:`~apc_gateway.fieldbus.base.NotConnectedError` at once inside the backoff
    interval, so a dead server never stalls the loop. Nothing but the
    :class:`~apc_gateway.fieldbus.base.FieldbusError` tree leaves the adapter: a
    cancellation asyncua raises although the calling task was not cancelled (its
    ``wait_for2`` raises ``CancelledWithResultError`` when a reply races our timeout,
    which Python 3.11's ``asyncio.timeout`` does not convert) is a timeout; only a
    genuine cancellation (``Task.cancelling() > 0``) passes.
Security
    Endpoints are listed first (GetEndpoints on an unsecured channel, as every OPC UA
    client does) and the one matching ``policy``/``mode`` is chosen; there is never a
    fallback to a weaker mode or to NoSecurity. The server certificate of that endpoint
    is checked *before* a secure channel is opened: equal to the pinned file
    (``server_certificate``) or accepted by asyncua's ``CertificateValidator`` with a
    ``TrustStore`` of ``trust_dir`` (validity, application URI, key usage, serverAuth,
    trusted directly or through a CA in the directory). The private key and the
    password are read through :mod:`apc_gateway.secrets` at every attempt. Every
    refusal raises :class:`OpcUaSecurityError` saying what was refused and why.
Logging on the edge
    ERROR when communication fails (again when the kind of failure changes, e.g. from
    "connection refused" to "wrong password"), DEBUG while it stays down, INFO on
    recovery; a signal's status going non-Good is logged (WARNING) when it starts or
    changes and (INFO) when it ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import math
import re
import time
import urllib.parse
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asyncua import Client, ua
from asyncua.client.ua_client import UaClientState
from asyncua.common.utils import Buffer, ServiceError
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.ua.ua_binary import nodeid_from_binary, struct_from_binary
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import rsa

from apc_gateway.certs import (
    CertificateError,
    client_certificate_problems,
    describe_certificate,
    key_matches,
    load_certificate,
    load_certificate_bytes,
    load_private_key,
)
from apc_gateway.config.models import OpcUaPlant, OpcUaSecurity
from apc_gateway.secrets import SecretError, read_secret, read_secret_bytes

from .base import (
    FieldbusError,
    FieldbusTimeout,
    InvalidCommandError,
    LinkBackoff,
    NotConnectedError,
    Quality,
    Reading,
    SignalValue,
    WriteRefusedError,
    cancel_requested,
    round_half_away,
)

__all__ = [
    "OpcUaAdapter",
    "OpcUaCommandError",
    "OpcUaNodeError",
    "OpcUaPoint",
    "OpcUaSecurityError",
    "OpcUaStats",
    "OpcUaWriteRefusedError",
    "status_name",
]

_log = logging.getLogger(__name__)

_VT = ua.VariantType
_INT_RANGES: dict[ua.VariantType, tuple[int, int]] = {
    _VT.SByte: (-(2**7), 2**7 - 1),
    _VT.Byte: (0, 2**8 - 1),
    _VT.Int16: (-(2**15), 2**15 - 1),
    _VT.UInt16: (0, 2**16 - 1),
    _VT.Int32: (-(2**31), 2**31 - 1),
    _VT.UInt32: (0, 2**32 - 1),
    _VT.Int64: (-(2**63), 2**63 - 1),
    _VT.UInt64: (0, 2**64 - 1),
}
_WRITABLE_TYPES = frozenset({_VT.Boolean, _VT.Float, _VT.Double, *_INT_RANGES})
_FLOAT32_MAX = 3.4028234663852886e38

#: Service results that mean the session or the channel is gone (reconnect), as opposed
#: to a refusal of the request by a server that is still talking to us.
_SESSION_LOST = frozenset(
    {
        "BadCommunicationError",
        "BadConnectionClosed",
        "BadDisconnect",
        "BadInvalidTimestamp",
        "BadNoCommunication",
        "BadNonceInvalid",
        "BadNotConnected",
        "BadRequestInterrupted",
        "BadRequestTimeout",
        "BadSecureChannelClosed",
        "BadSecureChannelIdInvalid",
        "BadSecureChannelTokenUnknown",
        "BadSecurityChecksFailed",
        "BadServerHalted",
        "BadServerNotConnected",
        "BadSessionClosed",
        "BadSessionIdInvalid",
        "BadSessionNotActivated",
        "BadShutdown",
        "BadTcpInternalError",
        "BadTimeout",
    }
)
_CERT_REFUSED = frozenset(
    {
        "BadApplicationSignatureInvalid",
        "BadCertificateChainIncomplete",
        "BadCertificateInvalid",
        "BadCertificateIssuerRevocationUnknown",
        "BadCertificateIssuerRevoked",
        "BadCertificateIssuerTimeInvalid",
        "BadCertificateIssuerUseNotAllowed",
        "BadCertificatePolicyCheckFailed",
        "BadCertificateRevocationUnknown",
        "BadCertificateRevoked",
        "BadCertificateTimeInvalid",
        "BadCertificateUntrusted",
        "BadCertificateUriInvalid",
        "BadCertificateUseNotAllowed",
        "BadNoValidCertificates",
        "BadSecurityChecksFailed",
        "BadSecurityModeRejected",
        "BadSecurityPolicyRejected",
    }
)
_USER_REFUSED = frozenset(
    {
        "BadIdentityTokenInvalid",
        "BadIdentityTokenRejected",
        "BadUserAccessDenied",
        "BadUserSignatureInvalid",
    }
)
_VALIDATION_HINTS = {
    "BadCertificateTimeInvalid": "it has expired or is not valid yet",
    "BadCertificateUriInvalid": "its subjectAltName lacks the server's application URI",
    "BadCertificateUseNotAllowed": "its key usage or extended key usage (serverAuth) "
    "does not allow it for an OPC UA server",
    "BadCertificateInvalid": "it lacks the subjectAltName, keyUsage or extendedKeyUsage extension",
    "BadCertificateUntrusted": "neither it nor a CA that signed it is in the trust directory",
    "BadCertificateRevoked": "it is revoked",
}

_NODE_RE = re.compile(r"^(?:ns=(?P<ns>\d+);|nsu=(?P<nsu>[^;]+);)?(?P<id>[isgb]=.+)$", re.DOTALL)
_NONE_POLICY = "http://opcfoundation.org/UA/SecurityPolicy#None"
_CLIENT_URI_DEFAULT = "urn:apc-gateway:client"
_SESSION_TIMEOUT_MS = 60_000


def status_name(code: int) -> str:
    """Symbolic name of an OPC UA StatusCode (info bits ignored), e.g. ``"BadOutOfRange"``.

    Parameters
    ----------
    code : int
        The 32-bit status code.

    Returns
    -------
    str
        The name, or e.g. ``"Bad (0x80FF0000)"`` for a code asyncua does not know.
    """
    base = int(code) & 0xFFFF0000
    try:
        name = ua.StatusCode(base).name
    except Exception:  # defensive: never fail on a status code
        name = ""
    if name in ("", "Good", "Uncertain", "Bad") and base != 0:
        return f"{name or 'StatusCode'} (0x{base:08X})"
    return name


# ---------------------------------------------------------------------------- errors
class OpcUaSecurityError(FieldbusError):
    """A security refusal, by us or by the server; the message says what and why.

    By us: untrusted server certificate, no endpoint with the configured security, a
    certificate, key or password that cannot be used. By the server: our user or our
    client certificate. Retried only after the backoff interval,
    like any failed connection attempt (the cause may be fixed meanwhile).
    """


class OpcUaNodeError(FieldbusError):
    """A node of the loop file does not exist on the server or has an unusable type."""


class OpcUaCommandError(InvalidCommandError):
    """A command that cannot be written over OPC UA (raised before anything is sent)."""


class OpcUaWriteRefusedError(WriteRefusedError):
    """The server refused a write, per item or as a whole (ServiceFault).

    Attributes
    ----------
    refusals : Mapping[str, str]
        Status name by refused signal (e.g. ``{"v1": "BadOutOfRange"}``). Signals not
        listed were written (none, when ``whole_request``).
    whole_request : bool
        The server refused the whole Write request with a ServiceFault.
    """

    def __init__(self, refusals: Mapping[str, str], *, whole_request: bool = False) -> None:
        self.refusals = dict(refusals)
        self.whole_request = whole_request
        if whole_request:
            status = next(iter(self.refusals.values()), "?")
            names = ", ".join(self.refusals)
            text = f"write refused by the server: {status} (nothing written: {names})"
        else:
            parts = ", ".join(f"{n}: {s}" for n, s in self.refusals.items())
            text = f"write refused by the server ({parts})"
        super().__init__(text)


# ---------------------------------------------------------------------------- points
@dataclass(frozen=True)
class OpcUaPoint:
    """One signal at one OPC UA variable node.

    Attributes
    ----------
    name : str
        Signal name (unique among the adapter's reads, and among its writes).
    node_id : str
        ``ns=N;s=...``, ``nsu=URI;s=...`` or ``s=...`` (see the module docstring).
    """

    name: str
    node_id: str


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


@dataclass(frozen=True)
class _NodeRef:
    text: str
    ns: int | None
    nsu: str | None
    ident: str  # "s=quadtank.y1", "i=2258", ...


def _parse_node(text: str, where: str) -> _NodeRef:
    m = _NODE_RE.match(text.strip())
    if m is None:
        raise ValueError(
            f"{where}: node id {text!r} is not of the form [ns=N;|nsu=URI;](i|s|g|b)=ID"
        )
    ns = int(m["ns"]) if m["ns"] is not None else None
    if ns is not None and ns > 65535:
        raise ValueError(f"{where}: node id {text!r}: namespace index {ns} > 65535")
    ident = m["id"]
    try:
        probe = ua.NodeId.from_string(ident)
    except Exception as exc:  # UaStringParsingError, ValueError
        raise ValueError(f"{where}: node id {text!r}: {exc}") from None
    if ident.startswith("i=") and not 0 <= int(probe.Identifier) <= 2**32 - 1:
        raise ValueError(f"{where}: node id {text!r}: numeric identifier out of range")
    nsu = urllib.parse.unquote(m["nsu"]) if m["nsu"] is not None else None
    return _NodeRef(text, ns, nsu, ident)


def _check_names(points: Sequence[OpcUaPoint], what: str) -> None:
    seen: set[str] = set()
    for p in points:
        if not p.name:
            raise ValueError(f"{what}: a point has an empty name")
        if p.name in seen:
            raise ValueError(f"{what}: signal {p.name!r} appears twice")
        seen.add(p.name)


def _first_cert(der: bytes) -> bytes:
    """The leading certificate of a DER blob that may hold a chain."""
    if len(der) < 4 or der[0] != 0x30:
        return der
    if der[1] == 0x82:
        return der[: int.from_bytes(der[2:4], "big") + 4]
    if der[1] == 0x83:
        return der[: int.from_bytes(der[2:5], "big") + 5]
    return der


def _policy_name(uri: str) -> str:
    return uri.rsplit("#", 1)[-1] or uri


def _mode_name(mode: int) -> str:
    try:
        return {1: "None", 2: "Sign", 3: "SignAndEncrypt"}[int(mode)]
    except (KeyError, ValueError):
        return str(mode)


def _describe_endpoints(endpoints: Sequence[Any]) -> str:
    seen: list[str] = []
    for ep in endpoints:
        label = f"{_policy_name(ep.SecurityPolicyUri)} {_mode_name(ep.SecurityMode)}"
        if _policy_name(ep.SecurityPolicyUri) == "None":
            label = "None"
        if label not in seen:
            seen.append(label)
    return ", ".join(seen) or "nothing"


@dataclass
class _Material:
    """Local security material, loaded at each connection attempt."""

    certificate: x509.Certificate
    key: rsa.RSAPrivateKey
    pinned: x509.Certificate | None
    pinned_path: Path | None
    trust_dir: Path | None
    trust_store: TrustStore | None
    trusted: list[x509.Certificate]
    password: str | None


@dataclass
class _Session:
    client: Client
    read_names: tuple[str, ...]
    read_params: Any  # ua.ReadParameters, built once
    write_nodes: dict[str, ua.NodeId]
    write_types: dict[str, ua.VariantType]


# ---------------------------------------------------------------------------- adapter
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
        _check_names(self._reads, "reads")
        _check_names(tuple(writes), "writes")
        self._refs = {
            **{("r", p.name): _parse_node(p.node_id, f"read {p.name}") for p in self._reads},
            **{("w", p.name): _parse_node(p.node_id, f"write {p.name}") for p in writes},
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
        self._session: _Session | None = None
        self._connect_task: asyncio.Task[FieldbusError | None] | None = None
        self._background: set[asyncio.Task[None]] = set()
        self._closed = False
        self._ever_connected = False
        self._link = LinkBackoff(
            f"OPC UA {self._where}", plant.reconnect_initial_s, plant.reconnect_max_s, clock, _log
        )
        self._bad_signals: dict[str, str] = {}

    # ------------------------------------------------------------------ properties
    @property
    def plant(self) -> OpcUaPlant:
        """The ``[plant]`` section this adapter was built from."""
        return self._plant

    @property
    def connected(self) -> bool:
        """Whether a session is up (as far as the adapter knows)."""
        s = self._session
        return s is not None and s.client.uaclient.state is UaClientState.CONNECTED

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
        self._closed = False
        if self.connected:
            return
        with self._edge("connect"):
            task = self._connect_task or self._start_attempt()
            await asyncio.wait({task})
            self._take_attempt(task)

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
        with self._edge("read"):
            return await self._read()

    async def _read(self) -> Reading:
        async with self._lock:
            session = await self._ensure_session()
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
                    self._drop(reason)
                    raise FieldbusError(f"OPC UA {self._where}: {reason}")
                values = {n: _decode(dv) for n, dv in zip(names, results, strict=True)}
            self._recovered()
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
        with self._edge("write"):
            await self._write(commands)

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
            session = await self._ensure_session()
            items = []
            for name, v in checked.items():
                variant = _encode(name, v, session.write_types[name])
                items.append(
                    ua.WriteValue(
                        NodeId=session.write_nodes[name],
                        AttributeId=ua.AttributeIds.Value,
                        # no timestamps: many PLCs refuse writes that carry them
                        Value=ua.DataValue(Value=variant, StatusCode=None),
                    )
                )
            params = ua.WriteParameters(NodesToWrite=items)
            results = await self._call("write", session, params)
            names = list(checked)
            if isinstance(results, _WholeRefusal):
                self._recovered()
                self.stats.write_refusals += 1
                raise OpcUaWriteRefusedError(
                    dict.fromkeys(names, results.status), whole_request=True
                )
            if len(results) != len(names):
                reason = f"write answered with {len(results)} results, expected {len(names)}"
                self._drop(reason)
                raise FieldbusError(f"OPC UA {self._where}: {reason}")
            refusals = {
                n: status_name(st.value)
                for n, st in zip(names, results, strict=True)
                if st.is_bad()
            }
            self._recovered()
        if refusals:
            self.stats.write_refusals += 1
            raise OpcUaWriteRefusedError(refusals)

    async def close(self) -> None:
        """Close the session (idempotent, bounded by ``timeout_s``).

        :meth:`read` and :meth:`write` then raise :class:`NotConnectedError` until
        :meth:`connect` is called again.
        """
        self._closed = True
        task, self._connect_task = self._connect_task, None
        if task is not None and not task.done():
            task.cancel()
            await asyncio.wait({task})  # never raises the attempt's outcome
        session, self._session = self._session, None
        if session is not None:
            await self._dispose(session.client)
        pending = [t for t in self._background if not t.done()]
        if pending:
            await asyncio.wait(pending, timeout=self._timeout + 0.5)

    # ------------------------------------------------------------------ connection
    async def _ensure_session(self) -> _Session:
        if self._closed:
            raise NotConnectedError(f"OPC UA {self._where}: adapter closed")
        session = self._session
        if session is not None:
            if session.client.uaclient.state is UaClientState.CONNECTED:
                return session
            self._drop("connection closed by the server")
        task = self._connect_task
        if task is None:
            wait = self._link.wait()
            if wait > 0:
                raise NotConnectedError(
                    f"OPC UA {self._where}: not connected ({self.stats.last_error}); "
                    f"next attempt in {wait:.3g} s"
                )
            task = self._start_attempt()
        done, _ = await asyncio.wait({task}, timeout=self._timeout)
        if not done:
            raise NotConnectedError(
                f"OPC UA {self._where}: connecting, no session after {self._timeout:g} s "
                "(the attempt goes on in the background)"
            )
        self._take_attempt(task)
        session = self._session
        if session is None:  # closed meanwhile
            raise NotConnectedError(f"OPC UA {self._where}: adapter closed")
        return session

    def _start_attempt(self) -> asyncio.Task[FieldbusError | None]:
        task = asyncio.get_running_loop().create_task(
            self._attempt(), name=f"opcua connect {self._where}"
        )
        self._connect_task = task
        return task

    def _take_attempt(self, task: asyncio.Task[FieldbusError | None]) -> None:
        """Consume a finished attempt: raise its error (if it failed)."""
        if self._connect_task is task:
            self._connect_task = None
        if task.cancelled():  # by close()
            raise NotConnectedError(f"OPC UA {self._where}: adapter closed")
        err = task.result()
        if err is not None:
            raise err

    async def _attempt(self) -> FieldbusError | None:
        """One connection attempt; bookkeeping included. Returns the error, never raises."""
        err: FieldbusError | None = None
        reason = ""
        session: _Session | None = None
        try:
            async with asyncio.timeout(self._connect_timeout):
                session = await self._open()
        except _Refused as exc:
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
            self._link.failed_attempt(reason, kind)
            return err
        assert session is not None
        if self._closed:
            await self._dispose(session.client)
            return NotConnectedError(f"OPC UA {self._where}: adapter closed")
        self._session = session
        if self._connect_task is asyncio.current_task():
            # consumed by installing the session: a later call must not take this
            # finished attempt for the outcome of a new one (the session may be gone)
            self._connect_task = None
        if self._ever_connected:
            self.stats.reconnects += 1
            _log.debug("OPC UA %s: connected again (%s)", self._where, self.stats.security)
        else:
            _log.info("OPC UA %s: connected (%s)", self._where, self.stats.security)
        self._ever_connected = True
        return None

    def _refuse(self, cls: type[FieldbusError], reason: str) -> _Refused:
        return _Refused(cls(f"OPC UA {self._where}: {reason}"), reason)

    async def _open(self) -> _Session:
        """Endpoints, checks, secure channel, session, nodes; raise _Refused on failure."""
        plant = self._plant
        sec = plant.security
        material = await self._load_material(sec) if sec is not None else None
        endpoint = await self._choose_endpoint(sec)
        client = Client(plant.endpoint, timeout=self._connect_timeout)
        _report_channel_faults(client)
        client.name = client.description = "apc-gateway"
        client.product_uri = "urn:apc-gateway"
        client.application_uri = sec.application_uri if sec is not None else _CLIENT_URI_DEFAULT
        client.session_timeout = _SESSION_TIMEOUT_MS
        user = None
        if sec is not None and material is not None:
            server_cert = await self._check_server_certificate(endpoint, sec, material)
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
                raise self._refuse(
                    OpcUaSecurityError, f"cannot set up {sec.policy} {sec.mode}: {exc}"
                ) from None
            if sec.username is not None:
                user = sec.username
                client.set_user(sec.username)
                client.set_password(material.password or "")
        self._check_token_policy(endpoint, user)
        security = (f"{sec.policy} {sec.mode}" if sec is not None else "None") + (
            f", user {user!r}" if user else ", anonymous"
        )
        try:
            await client.connect()
        except asyncio.CancelledError:
            _kill(client)
            raise
        except Exception as exc:
            _kill(client)
            raise self._session_refusal(exc, sec, user, material) from None
        try:
            session = await self._prepare(client)
        except BaseException:
            await self._dispose(client)
            raise
        self.stats.security = security
        return session

    async def _load_material(self, sec: OpcUaSecurity) -> _Material:
        base = self._base_dir

        def resolve(p: str) -> Path:
            path = Path(p).expanduser()
            return path if path.is_absolute() else base / path

        cert_path = resolve(sec.certificate)
        try:
            cert = load_certificate(cert_path)
        except CertificateError as exc:
            raise self._refuse(OpcUaSecurityError, f"client certificate: {exc}") from None
        problems = client_certificate_problems(cert, sec)
        if problems:
            raise self._refuse(
                OpcUaSecurityError, f"client certificate {cert_path}: {'; '.join(problems)}"
            )
        try:
            key_data = read_secret_bytes(sec.private_key, base_dir=base, what="OPC UA private key")
            key = load_private_key(key_data, source="OPC UA private key")
        except (SecretError, CertificateError) as exc:
            raise self._refuse(OpcUaSecurityError, f"cannot use the private key: {exc}") from None
        if not key_matches(key, cert):
            raise self._refuse(
                OpcUaSecurityError,
                f"the private key does not belong to the certificate {cert_path}",
            )
        password = None
        if sec.password is not None:
            try:
                password = read_secret(sec.password, base_dir=base, what="OPC UA password")
            except SecretError as exc:
                raise self._refuse(OpcUaSecurityError, f"cannot read the password: {exc}") from None
        pinned = pinned_path = trust_dir = store = None
        trusted: list[x509.Certificate] = []
        if sec.server_certificate is not None:
            pinned_path = resolve(sec.server_certificate)
            try:
                pinned = load_certificate(pinned_path)
            except CertificateError as exc:
                raise self._refuse(
                    OpcUaSecurityError, f"pinned server certificate: {exc}"
                ) from None
        else:
            assert sec.trust_dir is not None  # the config demands one of the two
            trust_dir = resolve(sec.trust_dir)
            if not trust_dir.is_dir():
                raise self._refuse(OpcUaSecurityError, f"trust_dir {trust_dir}: not a directory")
            for p in sorted(trust_dir.iterdir()):
                if p.suffix.lower() in (".pem", ".der"):
                    try:
                        trusted.append(load_certificate(p))
                    except CertificateError as exc:
                        raise self._refuse(OpcUaSecurityError, f"trust_dir: {exc}") from None
            if not trusted:
                raise self._refuse(
                    OpcUaSecurityError,
                    f"trust_dir {trust_dir} holds no certificate (*.pem, *.der): "
                    "no server can be trusted",
                )
            store = TrustStore([trust_dir], [])
            try:
                await store.load()
            except Exception as exc:
                raise self._refuse(
                    OpcUaSecurityError, f"trust_dir {trust_dir}: cannot load: {exc}"
                ) from None
        return _Material(
            certificate=cert,
            key=key,
            pinned=pinned,
            pinned_path=pinned_path,
            trust_dir=trust_dir,
            trust_store=store,
            trusted=trusted,
            password=password,
        )

    async def _choose_endpoint(self, sec: OpcUaSecurity | None) -> Any:
        probe = Client(self._plant.endpoint, timeout=self._connect_timeout)
        try:
            endpoints = await probe.connect_and_get_server_endpoints()
        except asyncio.CancelledError:
            _kill(probe)
            raise
        except Exception as exc:
            _kill(probe)
            raise self._transport_refusal(exc, "GetEndpoints") from None
        offered = _describe_endpoints(endpoints)
        tcp = [ep for ep in endpoints if str(ep.EndpointUrl).startswith("opc.tcp")]
        if sec is None:
            for ep in tcp:
                if ep.SecurityPolicyUri == _NONE_POLICY:
                    return ep
            raise self._refuse(
                OpcUaSecurityError,
                f"the server offers no NoSecurity endpoint (it offers: {offered}); "
                "configure [plant.security] to connect to it",
            )
        mode = getattr(ua.MessageSecurityMode, sec.mode)
        for ep in tcp:
            if ep.SecurityPolicyUri == SecurityPolicyBasic256Sha256.URI and ep.SecurityMode == mode:
                return ep
        if offered == "None":
            why = (
                "security is required (require_security = true) but the server offers "
                "only NoSecurity: refusing to connect without security"
                if self._plant.require_security
                else "the server offers only NoSecurity and [plant.security] is configured: "
                "refusing to connect without security (there is no fallback)"
            )
        else:
            why = (
                f"the server offers no {sec.policy} {sec.mode} endpoint (it offers: {offered}); "
                "refusing to connect (there is no fallback to another mode)"
            )
        raise self._refuse(OpcUaSecurityError, why)

    async def _check_server_certificate(
        self, endpoint: Any, sec: OpcUaSecurity, material: _Material
    ) -> x509.Certificate:
        raw = endpoint.ServerCertificate
        if not raw:
            raise self._refuse(
                OpcUaSecurityError, "the server's secure endpoint carries no certificate"
            )
        der = _first_cert(bytes(raw))
        try:
            cert = load_certificate_bytes(der, source="server certificate")
        except CertificateError as exc:
            raise self._refuse(OpcUaSecurityError, str(exc)) from None
        if material.pinned is not None:
            pinned_der = material.pinned.public_bytes(serialization.Encoding.DER)
            if der != pinned_der:
                raise self._refuse(
                    OpcUaSecurityError,
                    "server certificate not trusted: it is not the pinned certificate "
                    f"{material.pinned_path} (server: {describe_certificate(cert)}; pinned: "
                    f"{describe_certificate(material.pinned)})",
                )
            now = dt.datetime.now(dt.UTC)
            if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
                raise self._refuse(
                    OpcUaSecurityError,
                    f"the pinned server certificate {material.pinned_path} is not valid now "
                    f"(valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                    f"{cert.not_valid_after_utc:%Y-%m-%d})",
                )
            return cert
        # trust directory: asyncua's validator and trust store. Spare it certificates
        # that have no chance (it logs a traceback for each refusal).
        candidate = any(
            t.public_bytes(serialization.Encoding.DER) == der
            or (t.subject == cert.issuer and cert.issuer != cert.subject)
            for t in material.trusted
        )
        if not candidate:
            raise self._refuse(
                OpcUaSecurityError,
                "server certificate not trusted: neither it nor its issuer is in "
                f"trust_dir {material.trust_dir} (server: {describe_certificate(cert)})",
            )
        validator = CertificateValidator(
            CertificateValidatorOptions.TRUSTED_VALIDATION
            | CertificateValidatorOptions.PEER_SERVER,
            material.trust_store,
        )
        try:
            await validator.validate(cert, endpoint.Server)
        except ServiceError as exc:
            name = status_name(exc.code)
            hint = _VALIDATION_HINTS.get(name, "")
            if name == "BadCertificateUriInvalid":
                hint += f" {endpoint.Server.ApplicationUri!r}"
            raise self._refuse(
                OpcUaSecurityError,
                f"server certificate not trusted: {name}"
                + (f" ({hint})" if hint else "")
                + f" (server: {describe_certificate(cert)}; trust_dir {material.trust_dir})",
            ) from None
        return cert

    def _check_token_policy(self, endpoint: Any, user: str | None) -> None:
        tokens = [t.TokenType for t in (endpoint.UserIdentityTokens or [])]
        want = ua.UserTokenType.UserName if user else ua.UserTokenType.Anonymous
        if tokens and want not in tokens:
            names = ", ".join(sorted({ua.UserTokenType(t).name for t in tokens})) or "none"
            if user:
                why = f"the endpoint does not accept user name logins (it accepts: {names})"
            else:
                why = (
                    f"the endpoint does not accept anonymous sessions (it accepts: {names}); "
                    "configure username and password"
                )
            raise self._refuse(OpcUaSecurityError, why)

    def _transport_refusal(self, exc: BaseException, during: str) -> _Refused:
        if isinstance(exc, ConnectionRefusedError):
            return self._refuse(NotConnectedError, "connection refused")
        if isinstance(exc, TimeoutError):
            return self._refuse(
                FieldbusTimeout, f"no answer to {during} within {self._connect_timeout:g} s"
            )
        if isinstance(exc, ua.UaStatusCodeError):
            return self._refuse(FieldbusError, f"{during} refused: {status_name(exc.code)}")
        if isinstance(exc, OSError):
            return self._refuse(NotConnectedError, f"cannot reach the server: {exc}")
        return self._refuse(FieldbusError, f"{during} failed: {exc!r}")

    def _session_refusal(
        self,
        exc: BaseException,
        sec: OpcUaSecurity | None,
        user: str | None,
        material: _Material | None,
    ) -> _Refused:
        if isinstance(exc, ua.UaStatusCodeError):
            name = status_name(exc.code)
            if name in _USER_REFUSED:
                if user:
                    why = (
                        f"the server refused the user {user!r}: {name} "
                        "(wrong user name or password, or the user may not log in)"
                    )
                else:
                    why = f"the server refused an anonymous session: {name}"
                return self._refuse(OpcUaSecurityError, why)
            if name in _CERT_REFUSED and sec is not None and material is not None:
                if name == "BadSecurityChecksFailed":  # what most non-asyncua servers say
                    name += ": the server gives no reason, most often it does not trust us"
                return self._refuse(
                    OpcUaSecurityError,
                    f"the server refused our client certificate: {name} (add "
                    f"{sec.certificate} to the server's trusted certificates; its "
                    f"subjectAltName URI must equal application_uri {sec.application_uri!r}; "
                    f"{describe_certificate(material.certificate)})",
                )
            if name in _CERT_REFUSED:
                return self._refuse(OpcUaSecurityError, f"the server refused the channel: {name}")
            return self._refuse(FieldbusError, f"session refused: {name}")
        if isinstance(exc, ua.UaError) and "certificate" in str(exc).lower():
            return self._refuse(OpcUaSecurityError, f"session refused: {exc}")
        refusal = self._transport_refusal(exc, "the session handshake")
        if sec is not None and isinstance(exc, AssertionError):  # asyncua: no channel
            reason = (
                f"the server did not open the {sec.policy} {sec.mode} channel; it may have "
                f"refused our client certificate (add {sec.certificate} to the server's "
                "trusted certificates)"
            )
            return _Refused(OpcUaSecurityError(f"OPC UA {self._where}: {reason}"), reason)
        if sec is not None and isinstance(exc, OSError | TimeoutError):
            reason = (
                f"{refusal.reason} (with {sec.policy} {sec.mode}: the server may have refused "
                "our certificate or the channel)"
            )
            return _Refused(type(refusal.error)(f"OPC UA {self._where}: {reason}"), reason)
        return refusal

    async def _prepare(self, client: Client) -> _Session:
        """Resolve the node ids and read each node's type once."""
        plant = self._plant
        need_array = plant.namespace_uri is not None or any(r.nsu for r in self._refs.values())
        namespaces: list[str] = []
        try:
            if need_array:
                namespaces = list(await client.get_namespace_array())
        except Exception as exc:
            raise self._refuse(FieldbusError, f"cannot read the NamespaceArray: {exc!r}") from None
        default_ns = 0
        self.stats.namespace_index = None
        if plant.namespace_uri is not None:
            if plant.namespace_uri not in namespaces:
                raise self._refuse(
                    OpcUaNodeError,
                    f"namespace {plant.namespace_uri!r} is not on the server "
                    f"(its namespaces: {', '.join(namespaces)})",
                )
            default_ns = namespaces.index(plant.namespace_uri)
            self.stats.namespace_index = default_ns
        nodes: dict[tuple[str, str], ua.NodeId] = {}
        for key, ref in self._refs.items():
            if ref.ns is not None:
                index = ref.ns
            elif ref.nsu is not None:
                if ref.nsu not in namespaces:
                    raise self._refuse(
                        OpcUaNodeError,
                        f"{key[1]} ({ref.text}): namespace {ref.nsu!r} is not on the server",
                    )
                index = namespaces.index(ref.nsu)
            else:
                index = default_ns
            nodes[key] = ua.NodeId.from_string(f"ns={index};{ref.ident}")
        # one Read: DataType of every node; Value and UserAccessLevel of the write nodes
        probe: list[tuple[tuple[str, str], ua.AttributeIds]] = []
        for key in nodes:
            probe.append((key, ua.AttributeIds.DataType))
            if key[0] == "w":
                probe.append((key, ua.AttributeIds.Value))
                probe.append((key, ua.AttributeIds.UserAccessLevel))
        params = ua.ReadParameters(
            TimestampsToReturn=ua.TimestampsToReturn.Neither,
            NodesToRead=[ua.ReadValueId(NodeId=nodes[k], AttributeId=a) for k, a in probe],
        )
        try:
            async with asyncio.timeout(self._connect_timeout):
                results = await client.uaclient.read(params)
        except TimeoutError:
            raise self._refuse(FieldbusTimeout, "no answer to the node type read") from None
        except Exception as exc:
            raise self._refuse(FieldbusError, f"cannot read the node types: {exc!r}") from None
        got = {(k, a): dv for (k, a), dv in zip(probe, results, strict=False)}
        bad: list[str] = []
        write_types: dict[str, ua.VariantType] = {}
        not_writable: list[str] = []
        for key in nodes:
            kind, name = key
            dtype = got.get((key, ua.AttributeIds.DataType))
            if dtype is None or not dtype.StatusCode.is_good():
                code = status_name(dtype.StatusCode.value) if dtype is not None else "no answer"
                bad.append(f"{name} ({self._refs[key].text}): {code}")
                continue
            if kind != "w":
                continue
            vtype = _variant_type(dtype.Value.Value, got.get((key, ua.AttributeIds.Value)))
            if vtype is None:
                bad.append(
                    f"{name} ({self._refs[key].text}): data type {dtype.Value.Value} "
                    "cannot take a number"
                )
                continue
            write_types[name] = vtype
            access = got.get((key, ua.AttributeIds.UserAccessLevel))
            if (
                access is not None
                and access.StatusCode.is_good()
                and isinstance(access.Value.Value, int)
                and not access.Value.Value & ua.AccessLevel.CurrentWrite
            ):
                not_writable.append(f"{name} ({self._refs[key].text})")
        if bad:
            raise self._refuse(OpcUaNodeError, f"nodes not usable: {'; '.join(bad)}")
        if not_writable:
            _log.warning(
                "OPC UA %s: not writable for this session (UserAccessLevel): %s; "
                "writes to them will be refused",
                self._where,
                ", ".join(not_writable),
            )
        read_names = tuple(p.name for p in self._reads)
        read_params = ua.ReadParameters(
            TimestampsToReturn=ua.TimestampsToReturn.Neither,
            NodesToRead=[
                ua.ReadValueId(NodeId=nodes[("r", n)], AttributeId=ua.AttributeIds.Value)
                for n in read_names
            ],
        )
        return _Session(
            client=client,
            read_names=read_names,
            read_params=read_params,
            write_nodes={n: nodes[("w", n)] for n in self._writes},
            write_types=write_types,
        )

    async def _dispose(self, client: Client) -> None:
        """Close a client's session politely (bounded), then make sure it is dead."""
        try:
            if client.uaclient.state is UaClientState.CONNECTED:
                async with asyncio.timeout(self._timeout):
                    await client.disconnect()
        except asyncio.CancelledError as exc:
            if cancel_requested():
                raise
            _log.debug("OPC UA %s: stray cancellation while closing: %r", self._where, exc)
        except Exception as exc:  # never let cleanup raise (TimeoutError included)
            _log.debug("OPC UA %s: error while closing: %r", self._where, exc)
        finally:
            _kill(client)

    def _discard_session(self) -> None:
        session, self._session = self._session, None
        if session is None:
            return
        _kill_later = session.client
        if _kill_later.uaclient.state is not UaClientState.CONNECTED:
            _kill(_kill_later)
            return
        task = asyncio.get_running_loop().create_task(self._dispose(_kill_later))
        self._background.add(task)
        task.add_done_callback(self._background.discard)

    def _drop(self, reason: str) -> None:
        """Give up the session after a fault; schedule the reconnection."""
        self._discard_session()
        self.stats.last_error = reason
        self._link.dropped(reason)

    def _recovered(self) -> None:
        self._link.recovered()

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
            self._drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from None
        except Exception as exc:
            reason = f"{what} failed: {exc!r}"
            self._drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from exc

    def _timed_out(self, what: str) -> FieldbusError:
        """Book a call that was not answered within ``timeout_s``; the error to raise."""
        if self._closed:
            return NotConnectedError(f"OPC UA {self._where}: adapter closed")
        self.stats.timeouts += 1
        reason = f"no answer to {what} within {self._timeout:g} s"
        self._drop(reason)
        return FieldbusTimeout(f"OPC UA {self._where}: {reason}")

    async def _call(self, what: str, session: _Session, params: Any) -> Any:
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
            self._drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from None
        except ua.UaStatusCodeError as exc:
            name = status_name(exc.code)
            if name in _SESSION_LOST:
                reason = f"{what} failed: {name} (session lost)"
                self._drop(reason)
                raise FieldbusError(f"OPC UA {self._where}: {reason}") from None
            self.stats.rtt_last_s = time.perf_counter() - t0
            return _WholeRefusal(name)
        except Exception as exc:  # ConnectionError, UaError, anything asyncua may raise
            if self._closed:
                raise NotConnectedError(f"OPC UA {self._where}: adapter closed") from None
            text = str(exc) or type(exc).__name__
            reason = f"{what} failed: {text}"
            if isinstance(exc, ConnectionError):
                reason = f"connection lost during {what} ({text})"
            self._drop(reason)
            raise FieldbusError(f"OPC UA {self._where}: {reason}") from exc
        self.stats.rtt_last_s = time.perf_counter() - t0
        return results


@dataclass(frozen=True)
class _WholeRefusal:
    status: str


class _Refused(Exception):  # noqa: N818 (internal carrier, never escapes)
    """Carries a translated connection failure out of the attempt."""

    def __init__(self, error: FieldbusError, reason: str) -> None:
        super().__init__(reason)
        self.error = error
        self.reason = reason


_SERVICE_FAULT = ua.FourByteNodeId(ua.ObjectIds.ServiceFault_Encoding_DefaultBinary)


def _service_fault_code(body: Buffer) -> int | None:
    """The ServiceResult of a message body that is a ServiceFault, else None."""
    try:
        data = body.copy()
        if nodeid_from_binary(data) != _SERVICE_FAULT:
            return None
        return int(struct_from_binary(ua.ResponseHeader, data).ServiceResult.value)
    except Exception:  # not decodable: let asyncua handle it as before
        return None


def _report_channel_faults(client: Client) -> None:
    """Make a ServiceFault answer to OpenSecureChannel a status error of the handshake.

    asyncua 2.1 decodes any answer to OpenSecureChannel as an OpenSecureChannelResponse.
    Servers it did not write (node-opcua, PLCs) refuse a channel, e.g. for an untrusted
    client certificate, with a ServiceFault (``BadSecurityChecksFailed``): asyncua then
    logs a traceback (NotEnoughData) and fails the handshake with a bare
    ``AssertionError``. Raised from the protocol's message hook instead, the status
    reaches asyncua's own error path (one log line, the pending request fails with it)
    and :meth:`OpcUaAdapter._session_refusal` gives the hint about our certificate.
    """
    uaclient = client.uaclient
    make = uaclient._make_protocol

    def make_protocol() -> Any:
        protocol = make()
        process = protocol._process_received_message

        def checked(msg: Any) -> None:
            if isinstance(msg, ua.Message) and isinstance(
                msg.SecurityHeader(), ua.AsymmetricAlgorithmHeader
            ):
                code = _service_fault_code(msg.body())
                if code is not None:
                    raise ua.UaStatusCodeError(code)
            process(msg)

        protocol._process_received_message = checked
        return protocol

    uaclient._make_protocol = make_protocol


def _kill(client: Client) -> None:
    """Stop a client's background tasks and close its socket, without any request."""
    try:
        client.uaclient.request_disconnect()
        for attr in ("_supervisor_task", "_stale_watchdog_task", "_renew_channel_task"):
            task = getattr(client, attr, None)
            if isinstance(task, asyncio.Task) and not task.done():
                task.cancel()
        client.disconnect_socket()
    except Exception as exc:  # never let cleanup raise
        _log.debug("OPC UA: error while discarding a client: %r", exc)


def _variant_type(dtype: Any, value: ua.DataValue | None) -> ua.VariantType | None:
    """Built-in type to write a node with: from its DataType, else from its value."""
    if (
        isinstance(dtype, ua.NodeId)
        and dtype.NamespaceIndex == 0
        and isinstance(dtype.Identifier, int)
        and 1 <= dtype.Identifier <= 11
    ):
        return ua.VariantType(dtype.Identifier)
    if value is not None and value.Value is not None:
        vt = value.Value.VariantType
        if vt in _WRITABLE_TYPES and not value.Value.is_array:
            return vt
    return None


def _encode(name: str, v: float, vtype: ua.VariantType) -> ua.Variant:
    if vtype is _VT.Double:
        return ua.Variant(v, vtype)
    if vtype is _VT.Float:
        if not abs(v) <= _FLOAT32_MAX:
            raise OpcUaCommandError(name, f"{v!r} does not fit a Float")
        return ua.Variant(v, vtype)
    if vtype is _VT.Boolean:
        if v not in (0.0, 1.0):
            raise OpcUaCommandError(name, f"{v!r} is neither 0 nor 1 for a Boolean")
        return ua.Variant(v == 1.0, vtype)
    lo, hi = _INT_RANGES[vtype]
    n = round_half_away(v)
    if not lo <= n <= hi:
        raise OpcUaCommandError(name, f"{v!r} (as {n}) does not fit {vtype.name} [{lo}, {hi}]")
    return ua.Variant(n, vtype)


def _decode(dv: ua.DataValue) -> SignalValue:
    status = dv.StatusCode
    code = status.value if status is not None else 0
    if status is not None and status.is_bad():
        return SignalValue(math.nan, Quality.BAD, status_name(code))
    variant = dv.Value
    raw = variant.Value if variant is not None else None
    if variant is None or raw is None:
        return SignalValue(math.nan, Quality.BAD, "no value")
    if variant.is_array or isinstance(raw, list | tuple):
        return SignalValue(
            math.nan, Quality.BAD, f"not a scalar ({variant.VariantType.name} array)"
        )
    if isinstance(raw, bool):
        value = 1.0 if raw else 0.0
    elif isinstance(raw, int | float):
        value = float(raw)
    else:
        return SignalValue(math.nan, Quality.BAD, f"not a number ({variant.VariantType.name})")
    if not math.isfinite(value):
        return SignalValue(math.nan, Quality.BAD, f"not a finite number ({raw!r})")
    if status is not None and status.is_uncertain():
        return SignalValue(value, Quality.UNCERTAIN, status_name(code))
    return SignalValue(value)

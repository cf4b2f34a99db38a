"""OPC UA server of a plant (the only module of the emulators importing asyncua).

Every signal of the map is a typed variable (``Double`` for float32 signals, ``UInt16``
for words, ``Boolean`` for the alarm reset) with the string node id ``<plant>.<name>``
in the namespace ``urn:apc-gateway:plant-emulator:<plant>``, under the object
``Objects/<plant>``. Published signals are read-only (AccessLevel CurrentRead), commands,
setpoints, the mode request, the heartbeat and the alarm reset are writable.

Values are served live: each variable has an attribute value callback that asks the
`PlantRunner` on every Read, so OPC UA and Modbus always show the same plant state.
(The consequence: data-change subscriptions only report the value at creation; poll
with Read, as the gateway does.)

Writes are checked in a ``PreWrite`` server callback before asyncua touches the address
space, for the whole request: a read-only signal is refused with ``BadNotWritable``, a
value out of range, NaN or infinite with ``BadOutOfRange``; the request is then answered
with a ServiceFault carrying that status and nothing of it is applied (all or nothing,
like a Modbus multi-register write). A value of the wrong built-in type gets asyncua's
per-item ``BadTypeMismatch``. Valid values reach the runner through the variables'
value setters.

Security (`OpcUaSecurity`): only ``Basic256Sha256`` / ``SignAndEncrypt`` endpoints, the
server certificate and key, a directory of trusted client certificates (an untrusted
client certificate is refused with ``BadCertificateUntrusted`` when the session is
created), user name and password identity tokens only (anonymous and wrong passwords are
refused with ``BadIdentityTokenRejected`` / ``BadUserAccessDenied``). No ``NoSecurity``
endpoint exists in that mode. Without it the server offers only ``NoSecurity`` with
anonymous access (for tests on loopback). The built-in remote admin user is disabled in
both modes, so access levels always apply.

Faults: ``delay`` and ``silence`` hold Read and Write requests that touch plant
variables (silence: until it ends, so clients time out); ``exception`` makes those reads
return ``BadDeviceFailure`` values and those writes fail with ``BadDeviceFailure``;
``drop`` closes every client connection.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from asyncua import Server, ua
from asyncua.common.callback import CallbackType, ServerItemCallback
from asyncua.common.utils import ServiceError
from asyncua.crypto import uacrypto
from asyncua.crypto.permission_rules import User, UserRole
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.server.address_space import NodeData
from asyncua.server.user_managers import UserManager
from cryptography import x509

from .plant_runner import PlantRunner
from .signal_map import DataType, ReadOnlySignalError, Signal, SignalError

__all__ = ["OpcUaPlantServer", "OpcUaSecurity", "application_uri_for"]

_log = logging.getLogger(__name__)

_VARIANT = {
    DataType.FLOAT32: ua.VariantType.Double,
    DataType.UINT16: ua.VariantType.UInt16,
    DataType.BOOL: ua.VariantType.Boolean,
}


def application_uri_for(plant: str) -> str:
    """Default OPC UA application URI of a plant's server."""
    return f"urn:apc-gateway:plant-emulator:{plant}:server"


@dataclass(frozen=True)
class OpcUaSecurity:
    """Settings of the secure (Basic256Sha256 SignAndEncrypt) OPC UA mode.

    Attributes
    ----------
    certificate : Path
        Server certificate (PEM or DER). Its SubjectAltName URI, if any, becomes the
        server's application URI.
    private_key : Path
        The certificate's private key (PEM or DER, unencrypted).
    trusted_certificates : Path
        Directory of trusted client certificates (``*.pem`` / ``*.der``).
    users : mapping of str to str
        User name -> password.
    """

    certificate: Path
    private_key: Path
    trusted_certificates: Path
    users: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for what, p in (("certificate", self.certificate), ("private key", self.private_key)):
            if not Path(p).is_file():
                raise FileNotFoundError(f"OPC UA {what} {str(p)!r} does not exist")
        if not Path(self.trusted_certificates).is_dir():
            raise NotADirectoryError(
                f"OPC UA trust store {str(self.trusted_certificates)!r} is not a directory"
            )
        if not self.users:
            raise ValueError("the secure OPC UA mode needs at least one user")


class _PasswordUserManager(UserManager):
    """Accept exactly the configured user names with their passwords, on secure channels.

    asyncua lets a client open a ``None`` secure channel (needed for GetEndpoints) and
    create and activate a session on it even when no ``NoSecurity`` endpoint is offered;
    the user manager is the hook that sees the channel: ``certificate`` is the peer
    certificate of the secure channel, empty on a ``None`` channel, so such a session
    is refused here.
    """

    def __init__(self, users: Mapping[str, str]) -> None:
        self._users = dict(users)

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        if not certificate:  # None, or b"" from asyncua on a None channel
            _log.warning("OPC UA login of %r refused: not on a secured channel", username)
            return None
        expected = self._users.get(username or "")
        if expected is None or password is None:
            _log.warning("OPC UA login refused: unknown user %r", username)
            return None
        if not hmac.compare_digest(expected.encode(), str(password).encode()):
            _log.warning("OPC UA login refused: wrong password for %r", username)
            return None
        return User(role=UserRole.User, name=username)


class OpcUaPlantServer:
    """Serve a `PlantRunner` over OPC UA.

    Parameters
    ----------
    runner : PlantRunner
    endpoint : str
        ``opc.tcp://HOST:PORT/PATH``; binds to HOST only; PORT 0 picks a free port (see
        `endpoint`).
    security : OpcUaSecurity, optional
        Secure mode; default NoSecurity with anonymous access.
    """

    def __init__(
        self, runner: PlantRunner, endpoint: str, *, security: OpcUaSecurity | None = None
    ) -> None:
        url = urlparse(endpoint)
        if url.scheme != "opc.tcp" or not url.hostname or url.port is None:
            raise ValueError(
                f"OPC UA endpoint must be opc.tcp://HOST:PORT[/PATH], got {endpoint!r}"
            )
        self.runner = runner
        self._url = url
        self.security = security
        self._server: Server | None = None
        self._ns = -1
        self._by_node: dict[str, Signal] = {}

    # --------------------------------------------------------------- lifecycle
    @property
    def endpoint(self) -> str:
        """The endpoint URL, with the real port once started."""
        port = self._url.port
        if self._server is not None and self._server.bserver is not None:
            port = self._server.bserver.port
        return self._url._replace(netloc=f"{self._url.hostname}:{port}").geturl()

    @property
    def namespace_index(self) -> int:
        """Index of the plant namespace (valid after `start`)."""
        return self._ns

    async def start(self) -> None:
        """Build the address space and start listening.

        Raises
        ------
        OSError
            The endpoint cannot be bound.
        """
        plant = self.runner.plant.name
        sec = self.security
        _probe_bind(self._url.hostname or "", self._url.port or 0)  # fail before the slow init
        server = Server(user_manager=_PasswordUserManager(sec.users) if sec else None)
        await server.init()
        server.set_endpoint(self._url.geturl())
        server.set_server_name(f"apc-gateway plant emulator ({plant})")
        server.allow_remote_admin(False)
        app_uri = application_uri_for(plant)
        if sec is not None:
            await server.load_certificate(str(sec.certificate))
            await server.load_private_key(str(sec.private_key))
            app_uri = _certificate_uri(server.iserver.certificate) or app_uri
            server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
            server.set_identity_tokens([ua.UserNameIdentityToken])
            server.set_certificate_validator(await _trust_list_validator(sec.trusted_certificates))
        else:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
            server.set_identity_tokens([ua.AnonymousIdentityToken])
        await server.set_application_uri(app_uri)
        sm = self.runner.signal_map
        self._ns = await server.register_namespace(sm.namespace_uri)
        await self._build_address_space(server)
        server.subscribe_server_callback(CallbackType.PreRead, self._pre_read)
        server.subscribe_server_callback(CallbackType.PreWrite, self._pre_write)
        try:
            await server.start()
        except OSError as exc:
            raise OSError(f"OPC UA: cannot listen on {self._url.netloc}: {exc}") from exc
        self._server = server
        self.runner.add_drop_listener(self.drop_connections)
        _log.info(
            "OPC UA server on %s (%s), namespace %s = ns=%d",
            self.endpoint,
            "Basic256Sha256 SignAndEncrypt, user+password" if sec else "NoSecurity, anonymous",
            sm.namespace_uri,
            self._ns,
        )

    async def _build_address_space(self, server: Server) -> None:
        ns = self._ns
        plant = self.runner.plant.name
        obj = await server.nodes.objects.add_object(
            ua.NodeId(plant, ns), ua.QualifiedName(plant, ns)
        )
        for sig in self.runner.signal_map:
            vtype = _VARIANT[sig.dtype]
            nodeid = ua.NodeId(sig.node, ns)
            var = await obj.add_variable(
                nodeid,
                ua.QualifiedName(sig.name, ns),
                ua.Variant(self._python_value(sig), vtype),
                varianttype=vtype,
            )
            unit = f" [{sig.unit}]" if sig.unit else ""
            await var.write_attribute(
                ua.AttributeIds.Description,
                ua.DataValue(ua.Variant(ua.LocalizedText(f"{sig.description}{unit} ({sig.role})"))),
            )
            if sig.writable:
                await var.set_writable()
            self._by_node[sig.node] = sig
            server.set_attribute_value_callback(nodeid, self._reader(sig, vtype))
            server.set_attribute_value_setter(nodeid, self._writer(sig))

    def _python_value(self, sig: Signal) -> float | int | bool:
        v = self.runner.read(sig.name)
        if sig.dtype is DataType.FLOAT32:
            return float(v)
        if sig.dtype is DataType.BOOL:
            return bool(v)
        return int(v)

    async def stop(self) -> None:
        """Close every session and the listener."""
        self.runner.remove_drop_listener(self.drop_connections)
        if self._server is not None:
            server, self._server = self._server, None
            await server.stop()
            _log.info("OPC UA server stopped")

    def drop_connections(self) -> None:
        """Close every client connection (the listener stays open)."""
        if self._server is None:
            return
        transports = list(self._server.iserver.asyncio_transports)
        for tr in transports:
            tr.close()
        _log.info("OPC UA: dropped %d client connection(s)", len(transports))

    # ------------------------------------------------------------ value hooks
    def _reader(self, sig: Signal, vtype: ua.VariantType) -> Any:
        runner = self.runner

        def read(_nodeid: ua.NodeId, _attr: ua.AttributeIds) -> ua.DataValue:
            now = datetime.now(UTC)
            if runner.comm_faults().exception_code is not None:
                return ua.DataValue(
                    StatusCode=ua.StatusCode(ua.StatusCodes.BadDeviceFailure),
                    ServerTimestamp=now,
                )
            return ua.DataValue(
                ua.Variant(self._python_value(sig), vtype),
                SourceTimestamp=now,
                ServerTimestamp=now,
            )

        return read

    def _writer(self, sig: Signal) -> Any:
        runner = self.runner

        def write(_node: NodeData, _attr: ua.AttributeIds, value: ua.DataValue) -> None:
            v = value.Value.Value if value.Value is not None else None
            try:
                runner.write(sig.name, v)
            except ReadOnlySignalError as exc:
                raise ua.uaerrors.BadNotWritable() from exc
            except SignalError as exc:
                raise ua.uaerrors.BadOutOfRange() from exc

        return write

    def _plant_nodes(self, nodeids: list[ua.NodeId]) -> list[Signal | None]:
        return [
            self._by_node.get(n.Identifier) if n.NamespaceIndex == self._ns else None
            for n in nodeids
        ]

    async def _hold_for_faults(self) -> None:
        comm = self.runner.comm_faults()
        if comm.delay > 0:
            await asyncio.sleep(comm.delay)
        while self.runner.comm_faults().silent:
            await asyncio.sleep(min(self.runner.comm_faults().silence_remaining, 0.05) or 0.01)

    async def _pre_read(self, event: ServerItemCallback, _dispatcher: Any) -> None:
        if not event.is_external:
            return
        sigs = self._plant_nodes([rv.NodeId for rv in event.request_params.NodesToRead])
        if any(s is not None for s in sigs):
            await self._hold_for_faults()

    async def _pre_write(self, event: ServerItemCallback, _dispatcher: Any) -> None:
        if not event.is_external:
            return
        items = event.request_params.NodesToWrite
        sigs = self._plant_nodes([wv.NodeId for wv in items])
        if not any(s is not None for s in sigs):
            return
        await self._hold_for_faults()
        if self.runner.comm_faults().exception_code is not None:
            raise ua.uaerrors.BadDeviceFailure()
        for wv, sig in zip(items, sigs, strict=True):
            if sig is None or wv.AttributeId != ua.AttributeIds.Value:
                continue
            if not sig.writable:
                _log.debug("OPC UA write of read-only %s refused", sig.name)
                raise ua.uaerrors.BadNotWritable()
            variant = wv.Value.Value if wv.Value is not None else None
            if variant is None or variant.VariantType != _VARIANT[sig.dtype]:
                _log.debug("OPC UA write of %s with %s refused", sig.name, variant)
                raise ua.uaerrors.BadTypeMismatch()
            try:
                self.runner.validate(sig.name, variant.Value)
            except SignalError as exc:
                _log.debug("OPC UA write refused: %s", exc)
                raise ua.uaerrors.BadOutOfRange() from exc


def _probe_bind(host: str, port: int) -> None:
    """Raise OSError now if ``host:port`` cannot be bound (asyncua would log a traceback)."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, addr = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(addr)
    except OSError as exc:
        raise OSError(f"OPC UA: cannot listen on {host}:{port}: {exc.strerror or exc}") from exc


async def _trust_list_validator(directory: Path) -> Any:
    """Certificate validator: time, URI, key usage and membership of the trust list.

    asyncua's `CertificateValidator` with a `TrustStore` of the directory; a directory
    without certificates trusts nobody (cryptography refuses an empty store).
    """
    store = TrustStore([Path(directory)], [])
    try:
        await store.load()
    except ValueError:  # no certificate in the directory
        _log.warning("OPC UA trust store %s is empty: every client is refused", directory)

        async def refuse_all(_cert: x509.Certificate, _app: ua.ApplicationDescription) -> None:
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)

        return refuse_all
    return CertificateValidator(
        CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT,
        store,
    )


def _certificate_uri(cert: x509.Certificate | None) -> str | None:
    """The first URI of a certificate's SubjectAltName, if any."""
    if cert is None:
        return None
    if not isinstance(cert, x509.Certificate):
        cert = uacrypto.x509_from_der(cert)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        return None
    uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else None

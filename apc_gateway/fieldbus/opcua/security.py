"""Security material and endpoint choice of the OPC UA adapter.

Endpoints are listed first (GetEndpoints on an unsecured channel, as every OPC UA client
does) and the one matching ``policy`` / ``mode`` is chosen; there is never a fallback to a
weaker mode or to NoSecurity. The server certificate of that endpoint is checked *before*
a secure channel is opened: equal to the pinned file (``server_certificate``) or accepted
by asyncua's ``CertificateValidator`` with a ``TrustStore`` of ``trust_dir``. The private
key and the password are read through :mod:`apc_gateway.secrets` at every attempt. Every
refusal is a :class:`~.errors.Refused` carrying an :class:`~.errors.OpcUaSecurityError`
that says what was refused and why; docs/opcua.md lists the messages.
"""

from __future__ import annotations

import asyncio
import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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

from ..base import FieldbusError, FieldbusTimeout, NotConnectedError
from .errors import CERT_REFUSED, USER_REFUSED, OpcUaSecurityError, Refused, Refuser
from .lib import (
    CertificateValidator,
    CertificateValidatorOptions,
    Client,
    SecurityPolicyBasic256Sha256,
    ServiceError,
    TrustStore,
    kill,
    status_name,
    ua,
)

__all__ = [
    "NONE_POLICY",
    "Material",
    "check_server_certificate",
    "check_token_policy",
    "choose_endpoint",
    "describe_endpoints",
    "first_cert",
    "load_material",
    "session_refusal",
    "transport_refusal",
]

VALIDATION_HINTS = {
    "BadCertificateTimeInvalid": "it has expired or is not valid yet",
    "BadCertificateUriInvalid": "its subjectAltName lacks the server's application URI",
    "BadCertificateUseNotAllowed": "its key usage or extended key usage (serverAuth) "
    "does not allow it for an OPC UA server",
    "BadCertificateInvalid": "it lacks the subjectAltName, keyUsage or extendedKeyUsage extension",
    "BadCertificateUntrusted": "neither it nor a CA that signed it is in the trust directory",
    "BadCertificateRevoked": "it is revoked",
}
NONE_POLICY = "http://opcfoundation.org/UA/SecurityPolicy#None"


def first_cert(der: bytes) -> bytes:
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


def describe_endpoints(endpoints: Sequence[Any]) -> str:
    """What the server offers, e.g. ``"None, Basic256Sha256 SignAndEncrypt"``."""
    seen: list[str] = []
    for ep in endpoints:
        label = f"{_policy_name(ep.SecurityPolicyUri)} {_mode_name(ep.SecurityMode)}"
        if _policy_name(ep.SecurityPolicyUri) == "None":
            label = "None"
        if label not in seen:
            seen.append(label)
    return ", ".join(seen) or "nothing"


@dataclass
class Material:
    """Local security material, loaded at each connection attempt."""

    certificate: x509.Certificate
    key: rsa.RSAPrivateKey
    pinned: x509.Certificate | None
    pinned_path: Path | None
    trust_dir: Path | None
    trust_store: TrustStore | None
    trusted: list[x509.Certificate]
    password: str | None


async def load_material(sec: OpcUaSecurity, base_dir: Path, refuse: Refuser) -> Material:
    """Read the local security material (certificate, key, password, trust) for one attempt.

    Relative paths are resolved against ``base_dir`` (the loop file's directory); the
    key and the password through :mod:`apc_gateway.secrets`.

    Raises
    ------
    Refused
        Carrying an :class:`OpcUaSecurityError` that says what cannot be used and why.
    """
    base = base_dir

    def resolve(p: str) -> Path:
        path = Path(p).expanduser()
        return path if path.is_absolute() else base / path

    cert_path = resolve(sec.certificate)
    try:
        cert = load_certificate(cert_path)
    except CertificateError as exc:
        raise refuse(OpcUaSecurityError, f"client certificate: {exc}") from None
    problems = client_certificate_problems(cert, sec)
    if problems:
        raise refuse(OpcUaSecurityError, f"client certificate {cert_path}: {'; '.join(problems)}")
    try:
        key_data = read_secret_bytes(sec.private_key, base_dir=base, what="OPC UA private key")
        key = load_private_key(key_data, source="OPC UA private key")
    except (SecretError, CertificateError) as exc:
        raise refuse(OpcUaSecurityError, f"cannot use the private key: {exc}") from None
    if not key_matches(key, cert):
        raise refuse(
            OpcUaSecurityError,
            f"the private key does not belong to the certificate {cert_path}",
        )
    password = None
    if sec.password is not None:
        try:
            password = read_secret(sec.password, base_dir=base, what="OPC UA password")
        except SecretError as exc:
            raise refuse(OpcUaSecurityError, f"cannot read the password: {exc}") from None
    pinned = pinned_path = trust_dir = store = None
    trusted: list[x509.Certificate] = []
    if sec.server_certificate is not None:
        pinned_path = resolve(sec.server_certificate)
        try:
            pinned = load_certificate(pinned_path)
        except CertificateError as exc:
            raise refuse(OpcUaSecurityError, f"pinned server certificate: {exc}") from None
    else:
        assert sec.trust_dir is not None  # the config demands one of the two
        trust_dir = resolve(sec.trust_dir)
        if not trust_dir.is_dir():
            raise refuse(OpcUaSecurityError, f"trust_dir {trust_dir}: not a directory")
        for p in sorted(trust_dir.iterdir()):
            if p.suffix.lower() in (".pem", ".der"):
                try:
                    trusted.append(load_certificate(p))
                except CertificateError as exc:
                    raise refuse(OpcUaSecurityError, f"trust_dir: {exc}") from None
        if not trusted:
            raise refuse(
                OpcUaSecurityError,
                f"trust_dir {trust_dir} holds no certificate (*.pem, *.der): "
                "no server can be trusted",
            )
        store = TrustStore([trust_dir], [])
        try:
            await store.load()
        except Exception as exc:
            raise refuse(OpcUaSecurityError, f"trust_dir {trust_dir}: cannot load: {exc}") from None
    return Material(
        certificate=cert,
        key=key,
        pinned=pinned,
        pinned_path=pinned_path,
        trust_dir=trust_dir,
        trust_store=store,
        trusted=trusted,
        password=password,
    )


async def choose_endpoint(plant: OpcUaPlant, timeout_s: float, refuse: Refuser) -> Any:
    """The server's endpoint matching ``plant.security`` (GetEndpoints, unsecured channel).

    There is never a fallback to a weaker mode or to NoSecurity.

    Raises
    ------
    Refused
        No matching endpoint (:class:`OpcUaSecurityError`), or the server cannot be
        reached or does not answer (see :func:`transport_refusal`).
    """
    sec = plant.security
    probe = Client(plant.endpoint, timeout=timeout_s)
    try:
        endpoints = await probe.connect_and_get_server_endpoints()
    except asyncio.CancelledError:
        kill(probe)
        raise
    except Exception as exc:
        kill(probe)
        raise transport_refusal(exc, "GetEndpoints", timeout_s, refuse) from None
    offered = describe_endpoints(endpoints)
    tcp = [ep for ep in endpoints if str(ep.EndpointUrl).startswith("opc.tcp")]
    if sec is None:
        for ep in tcp:
            if ep.SecurityPolicyUri == NONE_POLICY:
                return ep
        raise refuse(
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
            if plant.require_security
            else "the server offers only NoSecurity and [plant.security] is configured: "
            "refusing to connect without security (there is no fallback)"
        )
    else:
        why = (
            f"the server offers no {sec.policy} {sec.mode} endpoint (it offers: {offered}); "
            "refusing to connect (there is no fallback to another mode)"
        )
    raise refuse(OpcUaSecurityError, why)


async def check_server_certificate(
    endpoint: Any, sec: OpcUaSecurity, material: Material, refuse: Refuser
) -> x509.Certificate:
    """The certificate of ``endpoint``, checked before any secure channel is opened.

    Equal to the pinned file (``server_certificate``), or accepted by asyncua's
    ``CertificateValidator`` with a ``TrustStore`` of ``trust_dir`` (validity,
    application URI, key usage, serverAuth, trusted directly or through a CA in it).

    Raises
    ------
    Refused
        Carrying an :class:`OpcUaSecurityError` that names the certificate and why.
    """
    raw = endpoint.ServerCertificate
    if not raw:
        raise refuse(OpcUaSecurityError, "the server's secure endpoint carries no certificate")
    der = first_cert(bytes(raw))
    try:
        cert = load_certificate_bytes(der, source="server certificate")
    except CertificateError as exc:
        raise refuse(OpcUaSecurityError, str(exc)) from None
    if material.pinned is not None:
        pinned_der = material.pinned.public_bytes(serialization.Encoding.DER)
        if der != pinned_der:
            raise refuse(
                OpcUaSecurityError,
                "server certificate not trusted: it is not the pinned certificate "
                f"{material.pinned_path} (server: {describe_certificate(cert)}; pinned: "
                f"{describe_certificate(material.pinned)})",
            )
        now = dt.datetime.now(dt.UTC)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise refuse(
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
        raise refuse(
            OpcUaSecurityError,
            "server certificate not trusted: neither it nor its issuer is in "
            f"trust_dir {material.trust_dir} (server: {describe_certificate(cert)})",
        )
    validator = CertificateValidator(
        CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_SERVER,
        material.trust_store,
    )
    try:
        await validator.validate(cert, endpoint.Server)
    except ServiceError as exc:
        name = status_name(exc.code)
        hint = VALIDATION_HINTS.get(name, "")
        if name == "BadCertificateUriInvalid":
            hint += f" {endpoint.Server.ApplicationUri!r}"
        raise refuse(
            OpcUaSecurityError,
            f"server certificate not trusted: {name}"
            + (f" ({hint})" if hint else "")
            + f" (server: {describe_certificate(cert)}; trust_dir {material.trust_dir})",
        ) from None
    return cert


def check_token_policy(endpoint: Any, user: str | None, refuse: Refuser) -> None:
    """Refuse an endpoint that does not take our kind of identity token."""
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
        raise refuse(OpcUaSecurityError, why)


def transport_refusal(
    exc: BaseException, during: str, timeout_s: float, refuse: Refuser
) -> Refused:
    """The refusal for a failure to reach or hear the server ``during`` a step."""
    if isinstance(exc, ConnectionRefusedError):
        return refuse(NotConnectedError, "connection refused")
    if isinstance(exc, TimeoutError):
        return refuse(FieldbusTimeout, f"no answer to {during} within {timeout_s:g} s")
    if isinstance(exc, ua.UaStatusCodeError):
        return refuse(FieldbusError, f"{during} refused: {status_name(exc.code)}")
    if isinstance(exc, OSError):
        return refuse(NotConnectedError, f"cannot reach the server: {exc}")
    return refuse(FieldbusError, f"{during} failed: {exc!r}")


def session_refusal(
    exc: BaseException,
    sec: OpcUaSecurity | None,
    user: str | None,
    material: Material | None,
    timeout_s: float,
    refuse: Refuser,
) -> Refused:
    """The refusal for a failed secure channel / session handshake, with its hint.

    Our user (:data:`~.errors.USER_REFUSED`), our certificate
    (:data:`~.errors.CERT_REFUSED`, with what to add where), or the transport.
    """
    if isinstance(exc, ua.UaStatusCodeError):
        name = status_name(exc.code)
        if name in USER_REFUSED:
            if user:
                why = (
                    f"the server refused the user {user!r}: {name} "
                    "(wrong user name or password, or the user may not log in)"
                )
            else:
                why = f"the server refused an anonymous session: {name}"
            return refuse(OpcUaSecurityError, why)
        if name in CERT_REFUSED and sec is not None and material is not None:
            if name == "BadSecurityChecksFailed":  # what most non-asyncua servers say
                name += ": the server gives no reason, most often it does not trust us"
            return refuse(
                OpcUaSecurityError,
                f"the server refused our client certificate: {name} (add "
                f"{sec.certificate} to the server's trusted certificates; its "
                f"subjectAltName URI must equal application_uri {sec.application_uri!r}; "
                f"{describe_certificate(material.certificate)})",
            )
        if name in CERT_REFUSED:
            return refuse(OpcUaSecurityError, f"the server refused the channel: {name}")
        return refuse(FieldbusError, f"session refused: {name}")
    if isinstance(exc, ua.UaError) and "certificate" in str(exc).lower():
        return refuse(OpcUaSecurityError, f"session refused: {exc}")
    refusal = transport_refusal(exc, "the session handshake", timeout_s, refuse)
    if sec is not None and isinstance(exc, AssertionError):  # asyncua: no channel
        reason = (
            f"the server did not open the {sec.policy} {sec.mode} channel; it may have "
            f"refused our client certificate (add {sec.certificate} to the server's "
            "trusted certificates)"
        )
        return Refused(OpcUaSecurityError(f"OPC UA {refuse.where}: {reason}"), reason)
    if sec is not None and isinstance(exc, OSError | TimeoutError):
        reason = (
            f"{refusal.reason} (with {sec.policy} {sec.mode}: the server may have refused "
            "our certificate or the channel)"
        )
        return Refused(type(refusal.error)(f"OPC UA {refuse.where}: {reason}"), reason)
    return refusal

"""X.509 certificates of the gateway as an OPC UA client (``cryptography`` only).

:func:`create_client_certificate` makes the self-signed application instance certificate
an OPC UA client needs for the Basic256Sha256 security policy (OPC 10000-6, 6.2.2):

- RSA 2048, SHA-256 signature, X.509 v3, serial number random;
- subject ``CN=<common_name>, O=<organization>``;
- subjectAltName: the **application URI** (``URI:``), which must equal the
  ``ApplicationUri`` the client announces (``plant.security.application_uri``), and the
  host name (``DNS:``, or ``IP:`` for an address);
- keyUsage (critical): digitalSignature, nonRepudiation, keyEncipherment,
  dataEncipherment, as asyncua's ``CertificateValidator`` (and most servers) demand;
- extendedKeyUsage: clientAuth; basicConstraints (critical): not a CA;
  subjectKeyIdentifier and authorityKeyIdentifier.

The file format follows the suffix: ``.der`` is DER, anything else PEM (``.pem``). The
gateway reads both for every file (it looks at the content); asyncua itself decides by
the suffix (``.pem`` is PEM, anything else DER). The private key is PKCS#8, unencrypted,
written with mode 0600 (it is read through :mod:`apc_gateway.secrets`, which refuses a
key readable by others).

:func:`check_certificates` checks the certificate files a loop file names, for the CLI
to refuse to start with clear messages before connecting.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import ipaddress
import os
import tempfile
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from apc_gateway.config.models import LoopConfig, OpcUaSecurity
from apc_gateway.secrets import SecretError, read_secret_bytes

__all__ = [
    "CertificateError",
    "application_uris",
    "check_certificates",
    "client_certificate_problems",
    "create_client_certificate",
    "describe_certificate",
    "fingerprint",
    "key_matches",
    "load_certificate",
    "load_certificate_bytes",
    "load_private_key",
]

_KEY_SIZE = 2048


class CertificateError(ValueError):
    """A certificate or key file that cannot be used."""


def _is_pem(data: bytes) -> bool:
    return data.lstrip()[:11] == b"-----BEGIN "


def load_certificate_bytes(data: bytes, *, source: str = "certificate") -> x509.Certificate:
    """Parse a certificate, PEM or DER (decided by the content).

    Parameters
    ----------
    data : bytes
    source : str
        Where it came from, for the message.

    Returns
    -------
    cryptography.x509.Certificate

    Raises
    ------
    CertificateError
        Not a certificate.
    """
    try:
        if _is_pem(data):
            return x509.load_pem_x509_certificate(data)
        return x509.load_der_x509_certificate(data)
    except ValueError as exc:
        raise CertificateError(f"{source}: not an X.509 certificate (PEM or DER): {exc}") from None


def load_certificate(path: Path) -> x509.Certificate:
    """Read a certificate file, PEM or DER.

    Parameters
    ----------
    path : Path

    Returns
    -------
    cryptography.x509.Certificate

    Raises
    ------
    CertificateError
        Missing, unreadable or not a certificate.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise CertificateError(f"{path}: no such file") from None
    except OSError as exc:
        raise CertificateError(f"{path}: cannot read: {exc.strerror}") from None
    return load_certificate_bytes(data, source=str(path))


def load_private_key(data: bytes, *, source: str = "private key") -> rsa.RSAPrivateKey:
    """Parse an unencrypted RSA private key, PEM or DER (PKCS#1 or PKCS#8).

    Parameters
    ----------
    data : bytes
    source : str
        Where it came from, for the message.

    Returns
    -------
    RSAPrivateKey

    Raises
    ------
    CertificateError
        Not an unencrypted RSA key.
    """
    try:
        if _is_pem(data):
            key = serialization.load_pem_private_key(data, password=None)
        else:
            key = serialization.load_der_private_key(data, password=None)
    except TypeError:
        raise CertificateError(f"{source}: the key is encrypted (give it unencrypted)") from None
    except ValueError as exc:
        raise CertificateError(f"{source}: not a private key (PEM or DER): {exc}") from None
    if not isinstance(key, rsa.RSAPrivateKey):
        raise CertificateError(f"{source}: not an RSA key (Basic256Sha256 needs RSA)")
    return key


def fingerprint(cert: x509.Certificate) -> str:
    """SHA-256 fingerprint as ``AB:CD:...`` (as ``openssl x509 -fingerprint -sha256``)."""
    digest = hashlib.sha256(cert.public_bytes(serialization.Encoding.DER)).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


def application_uris(cert: x509.Certificate) -> list[str]:
    """The URIs of a certificate's subjectAltName (empty if it has none)."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        return []
    return list(san.value.get_values_for_type(x509.UniformResourceIdentifier))


def describe_certificate(cert: x509.Certificate) -> str:
    """One line for messages: subject, validity end and SHA-256 fingerprint."""
    return (
        f"subject {cert.subject.rfc4514_string()!r}, valid until "
        f"{cert.not_valid_after_utc:%Y-%m-%d}, SHA-256 {fingerprint(cert)}"
    )


def create_client_certificate(
    cert_path: Path,
    key_path: Path,
    *,
    application_uri: str,
    hostname: str = "localhost",
    days: int = 365,
    common_name: str = "apc-gateway",
    organization: str = "apc-gateway",
    overwrite: bool = False,
) -> None:
    """Create a self-signed OPC UA client certificate and its private key.

    Parameters
    ----------
    cert_path : Path
        Certificate file; DER if the suffix is ``.der``, else PEM.
    key_path : Path
        Private key file (PKCS#8, unencrypted); DER if the suffix is ``.der``, else
        PEM. Written with mode 0600 (never readable by others, not even briefly).
    application_uri : str
        The client's application URI (``plant.security.application_uri``), put into the
        subjectAltName.
    hostname : str
        Host name for the subjectAltName (an IP address becomes an ``IP:`` entry).
    days : int
        Validity from now, days (backdated by one hour against clock skew).
    common_name, organization : str
        Subject CN and O.
    overwrite : bool
        Replace existing files (default: refuse).

    Raises
    ------
    FileExistsError
        A file exists and ``overwrite`` is false.
    ValueError
        Empty URI or host name, or ``days`` < 1.
    """
    cert_path, key_path = Path(cert_path), Path(key_path)
    if not application_uri or ":" not in application_uri:
        raise ValueError(
            f"application_uri must be a URI (e.g. urn:site:apc-gateway), got {application_uri!r}"
        )
    if not hostname:
        raise ValueError("hostname must not be empty")
    if days < 1:
        raise ValueError(f"days must be >= 1, got {days}")
    if not overwrite:
        for p in (cert_path, key_path):
            if p.exists():
                raise FileExistsError(f"{p} exists (pass overwrite=True to replace it)")
    key = rsa.generate_private_key(public_exponent=65537, key_size=_KEY_SIZE)
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, organization),
        ]
    )
    try:
        host: x509.GeneralName = x509.IPAddress(ipaddress.ip_address(hostname))
    except ValueError:
        host = x509.DNSName(hostname)
    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(
            x509.SubjectAlternativeName([x509.UniformResourceIdentifier(application_uri), host]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=True,  # nonRepudiation
                key_encipherment=True,
                data_encipherment=True,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(ski, critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False
        )
        .sign(key, hashes.SHA256())
    )
    der = key_path.suffix.lower() == ".der"
    key_bytes = key.private_bytes(
        serialization.Encoding.DER if der else serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    cert_encoding = (
        serialization.Encoding.DER
        if cert_path.suffix.lower() == ".der"
        else serialization.Encoding.PEM
    )
    _write_atomic(key_path, key_bytes, 0o600)
    _write_atomic(cert_path, cert.public_bytes(cert_encoding), 0o644)


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """Write a file via a temporary file in the same directory created with ``mode``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")  # mode 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _resolve(base_dir: Path, p: str) -> Path:
    path = Path(p).expanduser()
    return path if path.is_absolute() else Path(base_dir) / path


def check_certificates(cfg: LoopConfig, base_dir: Path) -> list[str]:
    """Check the certificate files of a loop file's ``[plant.security]``; return problems.

    Checks: the client certificate parses, is valid now, carries
    ``application_uri`` in its subjectAltName and the key usages OPC UA needs, and
    matches the private key (when that is readable: its own problems are
    :func:`apc_gateway.secrets.check_secrets`' business); the pinned server certificate
    parses, or ``trust_dir`` is a directory with at least one certificate.

    Parameters
    ----------
    cfg : LoopConfig
    base_dir : Path
        The loop file's directory.

    Returns
    -------
    list of str
        One message per problem, naming the key in the loop file.
    """
    security: OpcUaSecurity | None = getattr(cfg.plant, "security", None)
    if security is None:
        return []
    problems: list[str] = []
    where = "plant.security.certificate"
    cert: x509.Certificate | None = None
    cert_path = _resolve(base_dir, security.certificate)
    try:
        cert = load_certificate(cert_path)
    except CertificateError as exc:
        problems.append(f"{where}: {exc}")
    if cert is not None:
        problems += [f"{where}: {p}" for p in client_certificate_problems(cert, security)]
        try:
            key_data = read_secret_bytes(
                security.private_key, base_dir=base_dir, what="OPC UA private key"
            )
        except SecretError:
            key_data = None  # reported by check_secrets
        if key_data is not None:
            try:
                key = load_private_key(key_data)
            except CertificateError as exc:
                problems.append(f"plant.security.private_key: {exc}")
            else:
                if not key_matches(key, cert):
                    problems.append(
                        "plant.security.private_key: does not belong to the certificate "
                        f"{cert_path}"
                    )
    if security.server_certificate is not None:
        try:
            load_certificate(_resolve(base_dir, security.server_certificate))
        except CertificateError as exc:
            problems.append(f"plant.security.server_certificate: {exc}")
    elif security.trust_dir is not None:
        trust = _resolve(base_dir, security.trust_dir)
        if not trust.is_dir():
            problems.append(f"plant.security.trust_dir: {trust}: not a directory")
        else:
            found = [p for p in trust.iterdir() if p.suffix.lower() in (".pem", ".der")]
            if not found:
                problems.append(
                    f"plant.security.trust_dir: {trust}: no certificate (*.pem, *.der) in it"
                )
            for p in found:
                try:
                    load_certificate(p)
                except CertificateError as exc:
                    problems.append(f"plant.security.trust_dir: {exc}")
    return problems


def client_certificate_problems(cert: x509.Certificate, security: OpcUaSecurity) -> list[str]:
    """What an OPC UA server would object to in our client certificate (empty: nothing).

    Parameters
    ----------
    cert : cryptography.x509.Certificate
    security : OpcUaSecurity
        For ``application_uri``.

    Returns
    -------
    list of str
    """
    problems: list[str] = []
    now = dt.datetime.now(dt.UTC)
    if cert.not_valid_after_utc < now:
        problems.append(f"expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC")
    if cert.not_valid_before_utc > now:
        problems.append(f"not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    uris = application_uris(cert)
    if security.application_uri not in uris:
        problems.append(
            f"its subjectAltName URIs {uris} do not include the application_uri "
            f"{security.application_uri!r} (servers refuse it: BadCertificateUriInvalid)"
        )
    try:
        ku = cert.extensions.get_extension_for_class(x509.KeyUsage).value
        missing = [
            name
            for name, ok in (
                ("digitalSignature", ku.digital_signature),
                ("nonRepudiation", ku.content_commitment),
                ("keyEncipherment", ku.key_encipherment),
                ("dataEncipherment", ku.data_encipherment),
            )
            if not ok
        ]
        if missing:
            problems.append(f"keyUsage lacks {', '.join(missing)}")
    except x509.ExtensionNotFound:
        problems.append("no keyUsage extension")
    try:
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        if ExtendedKeyUsageOID.CLIENT_AUTH not in eku:
            problems.append("extendedKeyUsage lacks clientAuth")
    except x509.ExtensionNotFound:
        pass  # no restriction (RFC 5280, 4.2.1.12)
    return problems


def key_matches(key: rsa.RSAPrivateKey, cert: x509.Certificate) -> bool:
    """Whether ``key`` is the private key of ``cert``."""
    pub = cert.public_key()
    return (
        isinstance(pub, rsa.RSAPublicKey)
        and pub.public_numbers() == key.public_key().public_numbers()
    )

"""Self-signed X.509 certificates for OPC UA applications (tests and local setups).

OPC UA identifies an application by the URI in its certificate's SubjectAltName, which
must equal the ``ApplicationUri`` the application announces. The certificates made here
carry that URI, the host names and IP addresses, the key usages Basic256Sha256 needs
(digital signature, non-repudiation, key and data encipherment) and both the server and
client extended key usages, so one helper serves servers and clients alike.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["CertificatePair", "make_self_signed_certificate"]


@dataclass(frozen=True)
class CertificatePair:
    """Paths of a certificate and its private key (both PEM)."""

    certificate: Path
    private_key: Path


def make_self_signed_certificate(
    directory: Path | str,
    name: str,
    *,
    application_uri: str,
    hostnames: Sequence[str] | None = None,
    ip_addresses: Sequence[str] = ("127.0.0.1",),
    days: int = 365,
    key_size: int = 2048,
) -> CertificatePair:
    """Create a self-signed RSA certificate and key for an OPC UA application.

    Parameters
    ----------
    directory : Path or str
        Where to write ``<name>.pem`` and ``<name>.key.pem`` (created if missing).
    name : str
        Common name and file stem.
    application_uri : str
        The application URI, put into the SubjectAltName.
    hostnames : sequence of str, optional
        DNS names for the SubjectAltName; default ``localhost`` and this host's name
        (asyncua warns when a server certificate lacks the host name).
    ip_addresses : sequence of str
        IP addresses for the SubjectAltName.
    days : int
        Validity from now (backdated by one day against clock skew).
    key_size : int
        RSA modulus length, bits (Basic256Sha256 accepts 2048-4096).

    Returns
    -------
    CertificatePair
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    key = rsa.generate_private_key(public_exponent=65537, key_size=key_size)
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, name),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "apc-gateway"),
        ]
    )
    now = dt.datetime.now(dt.UTC)
    san: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    if hostnames is None:
        hostnames = sorted({"localhost", socket.gethostname()})
    san += [x509.DNSName(h) for h in hostnames]
    san += [x509.IPAddress(ipaddress.ip_address(a)) for a in ip_addresses]
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=1))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=True,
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
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    cert_path = directory / f"{name}.pem"
    key_path = directory / f"{name}.key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.TraditionalOpenSSL,
            serialization.NoEncryption(),
        )
    )
    key_path.chmod(0o600)
    return CertificatePair(cert_path, key_path)

"""Secrets (files with strict modes, environment variables) and client certificates.

That an OPC UA server accepts a certificate made by ``create_client_certificate`` is
tested against the emulator's secure server in
``tests/fieldbus/test_opcua_adapter.py::test_created_client_certificate_is_accepted_by_the_server``
and ``tests/integration/test_gateway_opcua.py`` (the shipped secure loop file).
"""

from __future__ import annotations

import datetime as dt
import os
import stat
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from apc_gateway.certs import (
    CertificateError,
    application_uris,
    check_certificates,
    create_client_certificate,
    load_certificate,
    load_private_key,
)
from apc_gateway.config import load_loop_config
from apc_gateway.config.models import SecretRef
from apc_gateway.secrets import (
    SecretError,
    SecretNotFoundError,
    SecretPermissionError,
    check_secrets,
    read_secret,
    read_secret_bytes,
)

ROOT = Path(__file__).resolve().parents[1]
SECURE = ROOT / "configs" / "quadtank-opcua-secure.toml"
URI = "urn:example-site:apc-gateway"


def secret_file(path: Path, content: str | bytes, mode: int) -> Path:
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    path.chmod(mode)
    return path


# -------------------------------------------------------------------------- secrets
def test_a_secret_file_readable_by_others_is_refused_with_the_fix(tmp_path: Path) -> None:
    key = secret_file(tmp_path / "opcua.key", "secret\n", 0o644)
    with pytest.raises(SecretPermissionError) as info:
        read_secret(SecretRef(file=str(key)), base_dir=tmp_path, what="OPC UA password")
    assert str(info.value) == (
        f"{key}: readable by group or others (mode 0644); run: chmod 600 {key}"
    )
    assert isinstance(info.value, PermissionError) and isinstance(info.value, SecretError)
    assert info.value.what == "OPC UA password"


@pytest.mark.parametrize(
    ("mode", "problem"),
    [
        (0o640, "readable by group or others"),
        (0o604, "readable by group or others"),
        (0o620, "writable by group or others"),
        (0o610, "accessible by group or others"),
    ],
)
def test_any_group_or_other_permission_is_refused(tmp_path: Path, mode: int, problem: str) -> None:
    secret_file(tmp_path / "k", "x", mode)
    with pytest.raises(SecretPermissionError, match=f"{problem} \\(mode {mode:04o}\\)"):
        read_secret_bytes(SecretRef(file="k"), base_dir=tmp_path)


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_an_owner_only_file_is_read(tmp_path: Path, mode: int) -> None:
    secret_file(tmp_path / "pw", "s3cret pass\n", mode)
    ref = SecretRef(file="pw")  # relative: against base_dir (the loop file's directory)
    assert read_secret(ref, base_dir=tmp_path, what="OPC UA password") == "s3cret pass"
    assert read_secret_bytes(ref, base_dir=tmp_path) == b"s3cret pass\n"


def test_only_one_final_line_break_is_stripped(tmp_path: Path) -> None:
    secret_file(tmp_path / "pw", " a b \r\n", 0o600)
    assert read_secret(SecretRef(file="pw"), base_dir=tmp_path) == " a b "


def test_missing_file_and_empty_file_are_clear(tmp_path: Path) -> None:
    with pytest.raises(SecretNotFoundError) as info:
        read_secret(SecretRef(file="nope.key"), base_dir=tmp_path, what="OPC UA private key")
    assert str(info.value) == f"{tmp_path / 'nope.key'}: no such file (the OPC UA private key)"
    assert isinstance(info.value, FileNotFoundError)
    secret_file(tmp_path / "empty", "\n", 0o600)
    with pytest.raises(SecretError, match="empty"):
        read_secret(SecretRef(file="empty"), base_dir=tmp_path)
    (tmp_path / "dir").mkdir(mode=0o700)
    with pytest.raises(SecretError, match="not a regular file"):
        read_secret(SecretRef(file="dir"), base_dir=tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_unreadable_file_is_a_permission_error(tmp_path: Path) -> None:
    secret_file(tmp_path / "k", "x", 0o000)
    with pytest.raises(SecretPermissionError, match="cannot be read by this user"):
        read_secret(SecretRef(file="k"), base_dir=tmp_path)


def test_environment_variable_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("APC_TEST_PW", "from-env")
    ref = SecretRef(env="APC_TEST_PW")
    assert read_secret(ref, base_dir=Path(), what="OPC UA password") == "from-env"
    monkeypatch.delenv("APC_TEST_PW")
    with pytest.raises(SecretNotFoundError) as info:
        read_secret(ref, base_dir=Path(), what="OPC UA password")
    assert str(info.value) == (
        "environment variable APC_TEST_PW is not set (it should hold the OPC UA password)"
    )
    monkeypatch.setenv("APC_TEST_PW", "")
    with pytest.raises(SecretError, match="environment variable APC_TEST_PW is empty"):
        read_secret(ref, base_dir=Path())


def test_check_secrets_lists_every_problem_of_a_loop_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = load_loop_config(SECURE)
    monkeypatch.delenv("APC_OPCUA_PASSWORD", raising=False)
    problems = check_secrets(cfg, tmp_path)  # no pki/ here, no password in the environment
    assert problems == [
        f"plant.security.private_key: {tmp_path / 'pki' / 'client-key.pem'}: no such file "
        "(the OPC UA private key)",
        "plant.security.password: environment variable APC_OPCUA_PASSWORD is not set "
        "(it should hold the OPC UA password)",
    ]
    (tmp_path / "pki").mkdir()
    create_client_certificate(
        tmp_path / "pki" / "client-cert.der",
        tmp_path / "pki" / "client-key.pem",
        application_uri="urn:apc-gateway:client",
    )
    monkeypatch.setenv("APC_OPCUA_PASSWORD", "pw")
    assert check_secrets(cfg, tmp_path) == []
    (tmp_path / "pki" / "client-key.pem").chmod(0o644)
    [problem] = check_secrets(cfg, tmp_path)
    assert "readable by group or others (mode 0644); run: chmod 600" in problem
    assert check_secrets(load_loop_config(ROOT / "configs" / "quadtank-modbus.toml"), ROOT) == []


# ----------------------------------------------------------------------------- certs
def test_created_certificate_is_what_an_opcua_client_needs(tmp_path: Path) -> None:
    cert_path, key_path = tmp_path / "pki" / "client-cert.der", tmp_path / "pki" / "client-key.pem"
    create_client_certificate(
        cert_path, key_path, application_uri=URI, hostname="gw01.plant.local", days=30
    )
    raw = cert_path.read_bytes()
    assert not raw.startswith(b"-----")  # .der -> DER
    cert = x509.load_der_x509_certificate(raw)
    assert cert.version is x509.Version.v3
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.UniformResourceIdentifier) == [URI]
    assert san.get_values_for_type(x509.DNSName) == ["gw01.plant.local"]
    assert application_uris(cert) == [URI]
    ku = cert.extensions.get_extension_for_class(x509.KeyUsage)
    assert ku.critical
    assert ku.value.digital_signature and ku.value.content_commitment
    assert ku.value.key_encipherment and ku.value.data_encipherment
    assert not ku.value.key_cert_sign
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    bc = cert.extensions.get_extension_for_class(x509.BasicConstraints)
    assert bc.critical and not bc.value.ca
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "apc-gateway"
    assert cert.issuer == cert.subject  # self-signed
    life = cert.not_valid_after_utc - cert.not_valid_before_utc
    assert dt.timedelta(days=30) <= life <= dt.timedelta(days=30, hours=1)
    # the key: PKCS#8 PEM, owner-only, RSA 2048, belongs to the certificate
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    pem = key_path.read_bytes()
    assert pem.startswith(b"-----BEGIN PRIVATE KEY-----")
    key = load_private_key(pem)
    assert key.key_size == 2048
    assert cert.public_key().public_numbers() == key.public_key().public_numbers()
    cert.verify_directly_issued_by(cert)  # the signature checks out (SHA-256)
    assert read_secret_bytes(SecretRef(file=str(key_path)), base_dir=tmp_path) == pem


def test_format_follows_the_suffix_and_an_ip_host_is_an_ip_entry(tmp_path: Path) -> None:
    create_client_certificate(
        tmp_path / "c.pem", tmp_path / "k.der", application_uri=URI, hostname="10.0.0.7"
    )
    assert (tmp_path / "c.pem").read_bytes().startswith(b"-----BEGIN CERTIFICATE-----")
    key = serialization.load_der_private_key((tmp_path / "k.der").read_bytes(), password=None)
    cert = load_certificate(tmp_path / "c.pem")
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.7"]
    assert cert.public_key().public_numbers() == key.public_key().public_numbers()


def test_existing_files_are_not_overwritten_unless_asked(tmp_path: Path) -> None:
    cert, key = tmp_path / "c.der", tmp_path / "k.pem"
    create_client_certificate(cert, key, application_uri=URI)
    first = cert.read_bytes()
    with pytest.raises(FileExistsError, match="exists"):
        create_client_certificate(cert, key, application_uri=URI)
    create_client_certificate(cert, key, application_uri=URI, overwrite=True)
    assert cert.read_bytes() != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.der", "k.pem"]  # no temp left
    with pytest.raises(ValueError, match="must be a URI"):
        create_client_certificate(tmp_path / "x.der", tmp_path / "x.pem", application_uri="")


def test_check_certificates_of_the_secure_loop_file(tmp_path: Path) -> None:
    cfg = load_loop_config(SECURE)
    problems = check_certificates(cfg, tmp_path)
    assert problems == [
        f"plant.security.certificate: {tmp_path / 'pki' / 'client-cert.der'}: no such file",
        f"plant.security.server_certificate: {tmp_path / 'pki' / 'server-cert.der'}: no such file",
    ]
    pki = tmp_path / "pki"
    # a certificate for another application URI: servers refuse it
    create_client_certificate(
        pki / "client-cert.der", pki / "client-key.pem", application_uri="urn:someone:else"
    )
    create_client_certificate(
        pki / "server-cert.der", pki / "other-key.pem", application_uri="urn:server"
    )
    [problem] = check_certificates(cfg, tmp_path)
    assert "do not include the application_uri 'urn:apc-gateway:client'" in problem
    create_client_certificate(
        pki / "client-cert.der",
        pki / "client-key.pem",
        application_uri="urn:apc-gateway:client",
        overwrite=True,
    )
    assert check_certificates(cfg, tmp_path) == []
    # a key that is not the certificate's
    (pki / "client-key.pem").write_bytes((pki / "other-key.pem").read_bytes())
    [problem] = check_certificates(cfg, tmp_path)
    assert problem.startswith("plant.security.private_key: does not belong to the certificate")


def test_garbage_is_not_a_certificate(tmp_path: Path) -> None:
    (tmp_path / "c.der").write_bytes(b"\x30\x03junk")
    with pytest.raises(CertificateError, match=r"not an X\.509 certificate"):
        load_certificate(tmp_path / "c.der")

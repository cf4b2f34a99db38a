"""The HMI over plain HTTP(S): no route but the login page works without a session, every
POST needs the session's CSRF token, roles are enforced and refusals audited, the login is
throttled, TLS, and the loopback rule. A real `apc-gateway hmi` process on 127.0.0.1."""

from __future__ import annotations

import datetime
import ipaddress
import json
from pathlib import Path
from urllib.parse import urlencode

import pytest
from hmi_procs import Http, Procs, free_port, hmi, users_file

from apc_gateway.cli import main
from apc_gateway.hmi.app import ROUTES

PARAMS = {"site": "lab", "loop": "tank1", "name": "app.css"}
USERS = {
    "ann": ("operator", "operator-pass"),
    "vic": ("viewer", "viewer-pass1"),
    "tom": ("operator", "tom-password"),
}


def _path(template: str) -> str:
    for key, value in PARAMS.items():
        template = template.replace("{" + key + "}", value)
    return template


@pytest.fixture(scope="module")
def running_hmi(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("hmi-http")
    procs = Procs(tmp_path)
    users = users_file(tmp_path / "users.json", USERS)
    nobody = f"tcp/127.0.0.1:{free_port()}"  # no gateway: the HMI retries, pages still work
    try:
        port = hmi(procs, users, tmp_path / "state", "--connect", nobody)
        yield port, procs
    finally:
        procs.stop_all()


def test_nothing_works_without_a_login(running_hmi):
    port, _procs = running_hmi
    anon = Http(port)
    checked = 0
    for template, _endpoint, methods in ROUTES:
        path = _path(template)
        for method in methods:
            if path == "/login":
                continue
            body = b"{}" if method == "POST" else None
            headers = {"Content-Type": "application/json"} if body else {}
            status, hdrs, data = anon.request(method, path, body, headers)
            checked += 1
            if method == "GET" and not path.startswith("/api/"):
                assert status == 303, (method, path, status)
                assert hdrs["location"].startswith("/login?next=")
            else:
                assert status == 401, (method, path, status, data[:200])
                assert b"event:" not in data
    assert checked == len([1 for t, _, ms in ROUTES for m in ms if t != "/login"]) == 18
    # the live stream, explicitly: refused, not a stream
    status, hdrs, _ = anon.get("/api/stream?site=lab&loop=tank1")
    assert status == 401 and "text/event-stream" not in hdrs.get("content-type", "")
    # a forged or stale session cookie is no session
    anon.cookies["apc_hmi_session"] = "forged"
    assert anon.get("/api/session")[0] == 401
    assert anon.get("/")[0] == 303


def test_login_csrf_roles_audit_and_logout(running_hmi):
    port, procs = running_hmi
    web = Http(port)
    status, hdrs, page = web.get("/login")
    assert status == 200 and b'name="password"' in page
    assert "default-src 'none'" in hdrs["content-security-policy"]
    # the login form itself needs its pre-session token
    form = urlencode({"user": "ann", "password": "operator-pass", "csrf": "x"}).encode()
    status, _, page = web.request(
        "POST", "/login", form, {"Content-Type": "application/x-www-form-urlencoded"}
    )
    assert status == 403 and b"expired" in page
    assert "apc_hmi_session" not in web.cookies
    with pytest.raises(AssertionError):
        web.login("ann", "wrong-password")
    csrf = web.login("ann", "operator-pass")
    cookie = next(c for c in web.set_cookie_headers if c.startswith("apc_hmi_session="))
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Secure" not in cookie
    status, hdrs, page = web.get("/")
    assert status == 200 and b"Fleet overview" in page
    assert "script-src 'self'" in hdrs["content-security-policy"]
    assert hdrs["x-frame-options"] == "DENY" and hdrs["x-content-type-options"] == "nosniff"
    session = web.json("/api/session")
    assert session["user"] == "ann" and session["role"] == "operator"
    assert session["fabric"].startswith(("unreachable", "connecting"))

    # every POST needs the session's CSRF token (and JSON, and no foreign Origin)
    posts = [_path(t) for t, _, ms in ROUTES if "POST" in ms and t not in ("/login", "/logout")]
    assert len(posts) == 6
    for path in posts:
        assert web.post_json(path, {}, None)[0] == 403, path
        assert web.post_json(path, {}, "wrong")[0] == 403, path
        status, _, _ = web.post_json(path, {}, csrf, {"Origin": "http://evil.example"})
        assert status == 403, path
        status, _, _ = web.request(
            "POST", path, b"mode=AUTO", {"X-CSRF-Token": csrf, "Content-Type": "text/plain"}
        )
        assert status == 415, path
    status, _, body = web.post_json(
        "/api/loops/lab/tank1/setpoint", {"output": "y1", "value": "6"}, csrf
    )
    assert status == 400 and b"finite number" in body
    status, _, body = web.post_json("/api/loops/lab/tank1/mode", {"mode": "auto"}, csrf)
    assert status == 400
    status, _, body = web.request(
        "POST",
        "/api/loops/lab/tank1/mode",
        b"{" + b" " * 9000 + b"}",
        {"X-CSRF-Token": csrf, "Content-Type": "application/json"},
    )
    assert status == 413
    # authorised and well formed: it goes to the console path (no fabric here: 503)
    status, _, body = web.post_json(
        "/api/loops/lab/tank1/setpoint", {"output": "y1", "value": 6.0}, csrf
    )
    assert status == 503 and b"no connection to the fabric" in body
    # an operator may not reset the covariance (engineer): refused and audited
    status, _, body = web.post_json("/api/loops/lab/tank1/reset-covariance", {}, csrf)
    assert status == 403 and b"needs engineer" in body

    # a viewer: refused and audited, nothing sent
    viewer = Http(port)
    vcsrf = viewer.login("vic", "viewer-pass1")
    status, _, body = viewer.post_json(
        "/api/loops/lab/tank1/setpoint", {"output": "y1", "value": 6.0}, vcsrf
    )
    assert status == 403 and b"your role (viewer)" in body
    records = viewer.json("/api/audit?seconds=600")["records"]
    refused = [r for r in records if r["kind"] == "hmi_refused"]
    vic = next(r for r in refused if r["who"] == "vic@hmi")
    assert vic["what"] == "setpoint y1" and vic["outcome"] == "refused"
    assert vic["site"] == "lab" and vic["loop"] == "tank1" and vic["new"]["value"] == 6.0
    assert any(r["who"] == "ann@hmi" and r["what"] == "reset_covariance" for r in refused)
    kinds = [r["kind"] for r in records]
    assert "hmi_login_failed" in kinds and kinds.count("hmi_login") == 2
    log = procs.log("hmi")
    assert "AUDIT " in log and '"kind":"hmi_refused"' in log and "Traceback" not in log

    # the live stream with a session
    status, hdrs, first = web.get("/api/stream", read=False, timeout=5)
    assert status == 200 and hdrs["content-type"].startswith("text/event-stream")
    assert first.startswith(b"retry: 3000") and b"event: fabric" in first

    # logout needs the token too; afterwards the cookie is worth nothing
    old = dict(web.cookies)
    status, _, _ = web.request(
        "POST", "/logout", b"csrf=wrong", {"Content-Type": "application/x-www-form-urlencoded"}
    )
    assert status == 403
    status, hdrs, _ = web.request(
        "POST",
        "/logout",
        urlencode({"csrf": csrf}).encode(),
        {"Content-Type": "application/x-www-form-urlencoded"},
    )
    assert status == 303 and hdrs["location"] == "/login"
    stale = Http(port)
    stale.cookies = old
    assert stale.get("/api/session")[0] == 401
    assert stale.post_json("/api/loops/lab/tank1/mode", {"mode": "AUTO"}, csrf)[0] == 401


def test_failed_logins_are_throttled(running_hmi):
    port, _ = running_hmi
    web = Http(port)
    statuses = []
    for _ in range(7):
        _, _, page = web.get("/login")
        token = page.decode().split('name="csrf" value="', 1)[1].split('"', 1)[0]
        form = urlencode({"user": "tom", "password": "nope-nope", "csrf": token}).encode()
        status, _, body = web.request(
            "POST", "/login", form, {"Content-Type": "application/x-www-form-urlencoded"}
        )
        statuses.append(status)
    # five failures lock the name out; the address may lock first: the wrong password of
    # the test before stays counted for 127.0.0.1 (a login clears only the name's count)
    assert statuses[:4] == [401] * 4 and 429 in statuses[4:6] and statuses[6] == 429, statuses
    # the right password is refused too while the lock-out lasts
    _, _, page = web.get("/login")
    token = page.decode().split('name="csrf" value="', 1)[1].split('"', 1)[0]
    form = urlencode({"user": "tom", "password": "tom-password", "csrf": token}).encode()
    status, _, body = web.request(
        "POST", "/login", form, {"Content-Type": "application/x-www-form-urlencoded"}
    )
    assert status == 429 and b"Too many failed logins" in body


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = tmp / "hmi.crt", tmp / "hmi.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    key_path.chmod(0o600)
    return cert_path, key_path


def test_tls_secure_cookies_and_hsts(tmp_path):
    procs = Procs(tmp_path)
    users = users_file(tmp_path / "users.json", USERS)
    cert, key = _self_signed(tmp_path)
    try:
        port = hmi(
            procs,
            users,
            tmp_path / "state",
            *("--cert", str(cert), "--key", str(key)),
            *("--connect", f"tcp/127.0.0.1:{free_port()}"),
            tls=True,
        )
        web = Http(port, tls=True)
        web.login("ann", "operator-pass")
        cookie = next(c for c in web.set_cookie_headers if c.startswith("apc_hmi_session="))
        assert "Secure" in cookie and "HttpOnly" in cookie
        status, hdrs, _ = web.get("/")
        assert status == 200 and hdrs["strict-transport-security"].startswith("max-age=")
        with pytest.raises(OSError):  # no plain HTTP on the TLS port
            Http(port).get("/login", timeout=3)
    finally:
        procs.stop_all()


def _run(capsys, *args: str) -> tuple[int, str]:
    code = main(list(args))
    return code, capsys.readouterr().err


def test_bad_starts_are_refused_with_a_message(tmp_path, capsys):
    users = users_file(tmp_path / "users.json", USERS)
    state = str(tmp_path / "state")
    port = str(free_port())
    code, err = _run(
        capsys, "hmi", "--users", str(users), "--listen", f"0.0.0.0:{port}", "--state-dir", state
    )
    assert code == 2
    assert "refusing to listen on 0.0.0.0 without TLS" in err and "--cert" in err
    code, err = _run(capsys, "hmi", "--users", str(users), "--listen", "127.0.0.1")
    assert code == 2 and "expected HOST:PORT" in err
    code, err = _run(capsys, "hmi", "--users", str(tmp_path / "none.json"), "--state-dir", state)
    assert code == 2 and "no such users file" in err and "hmi-user add" in err
    users.chmod(0o644)
    code, err = _run(capsys, "hmi", "--users", str(users), "--state-dir", state)
    assert code == 2 and "readable by others" in err and "chmod 600" in err
    users.chmod(0o600)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": "apc-gateway/hmi-users/1", "users": {"x": {}}}))
    bad.chmod(0o600)
    code, err = _run(capsys, "hmi", "--users", str(bad), "--state-dir", state)
    assert code == 2 and "expected exactly 'role' and 'hash'" in err
    code, err = _run(
        capsys, "hmi", "--users", str(users), "--cert", str(users), "--listen", f"0.0.0.0:{port}"
    )
    assert code == 2 and "--cert and --key go together" in err
    code, err = _run(
        capsys,
        *("hmi", "--users", str(users), "--state-dir", state),
        *("--db", str(tmp_path / "nohistorian.sqlite")),
    )
    assert code == 2 and "no such file" in err
    code, err = _run(capsys, "hmi", "--users", str(users), "--session-hours", "0")
    assert code == 2 and "--session-hours" in err

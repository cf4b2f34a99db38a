"""Logging in and out, and the checks every other route goes through.

* :func:`login_page` / :func:`login` / :func:`logout`: the only routes open without a
  session are ``GET /login`` and ``POST /login`` (itself protected by a pre-session
  CSRF token, :mod:`apc_gateway.hmi.sessions`).
* :func:`page`, :func:`api` and :func:`action` wrap every other route: no session means a
  303 to ``/login`` (pages) or a 401 (API, streams); an action (POST) also needs the
  session's CSRF token in ``X-CSRF-Token``, a same-origin ``Origin`` when the browser
  sends one, a JSON body, and the role the action names. A refusal for want of a role
  is an audit record.
"""

from __future__ import annotations

import asyncio
import functools
import html
import json
import logging
import secrets
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Final
from urllib.parse import parse_qs, quote, urlsplit

from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response

from .journal import Journal
from .sessions import LOGIN_COOKIE, SESSION_COOKIE, LoginThrottle, Session, SessionStore, same_token
from .users import User, UserStore, has_role

__all__ = [
    "MAX_BODY_BYTES",
    "AuthContext",
    "Caller",
    "action",
    "api",
    "login",
    "login_page",
    "logout",
    "page",
    "public_origin",
    "read_body",
]

_log = logging.getLogger(__name__)

MAX_BODY_BYTES: Final = 8192
"""Largest accepted request body."""

Handler = Callable[..., Awaitable[Response]]


class BodyTooLargeError(ValueError):
    """The request body exceeds :data:`MAX_BODY_BYTES`."""


@dataclass
class AuthContext:
    """What the auth routes need: users, sessions, throttle, journal, cookie flags."""

    users: UserStore
    sessions: SessionStore
    throttle: LoginThrottle
    journal: Journal
    secure: bool
    on_audit: Callable[[dict[str, Any]], None] | None = None
    on_session_end: Callable[[str], None] | None = None
    origin: str | None = None
    """The browsers' origin behind a reverse proxy (``--public-url``), e.g.
    ``https://hmi.example``; ``None``: the request's own scheme and Host."""

    def end_session(self, sid: str | None) -> Session | None:
        """End a session, and with it its live streams (at once, not at their next message)."""
        session = self.sessions.end(sid)
        if session is not None and self.on_session_end is not None:
            self.on_session_end(session.id)
        return session

    def audit(self, kind: str, who: str, what: str, **kw: Any) -> dict[str, Any]:
        """An HMI audit record (journal + log + the live audit page)."""
        record = self.journal.audit(kind, who, what, **kw)
        if self.on_audit is not None:
            self.on_audit(record)
        return record


@dataclass(frozen=True)
class Caller:
    """The logged-in user of a request."""

    session: Session
    user: User

    @property
    def by(self) -> str:
        """The commands' ``by`` (audit trail): ``<user>@hmi``."""
        return f"{self.user.name}@hmi"


def _ctx(request: Request) -> AuthContext:
    return request.app.state.auth  # type: ignore[no-any-return]


def _peer(request: Request) -> str:
    return request.client.host if request.client else "?"


def caller(request: Request) -> Caller | None:
    """The request's session and user, or ``None`` (no, expired or orphaned session)."""
    ctx = _ctx(request)
    session = ctx.sessions.get(request.cookies.get(SESSION_COOKIE))
    if session is None:
        return None
    user = ctx.users.get(session.user)
    if user is None:  # removed from the users file: the session ends
        ctx.end_session(session.id)
        return None
    return Caller(session, user)


async def read_body(request: Request, limit: int = MAX_BODY_BYTES) -> bytes:
    """The request body, at most `limit` bytes (raises :class:`BodyTooLargeError`)."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise BodyTooLargeError(f"request body over {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise BodyTooLargeError(f"request body over {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def public_origin(url: str) -> str:
    """The origin browsers send for `url` (``--public-url``): ``scheme://host[:port]``.

    Raises
    ------
    ValueError
        If `url` is not an http(s) URL with a host and without a path.
    """
    parts = urlsplit(url.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError(f"--public-url {url!r}: expected https://HOST[:PORT]")
    if parts.path not in ("", "/") or parts.query or parts.fragment or parts.username:
        raise ValueError(f"--public-url {url!r}: only scheme, host and port (no path)")
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    default = {"http": 80, "https": 443}[parts.scheme]
    port = "" if parts.port in (None, default) else f":{parts.port}"
    return f"{parts.scheme}://{host}{port}"


def _same_origin(request: Request) -> bool:
    origin = request.headers.get("origin")
    if origin is None:  # not sent (older browsers, plain clients): CSRF token decides
        return True
    expected = _ctx(request).origin
    if expected is not None:  # behind a reverse proxy: Host and scheme are the proxy's
        return origin.lower() == expected
    parts = urlsplit(origin)
    return parts.netloc == request.headers.get("host", "") and parts.scheme == request.url.scheme


def page(handler: Handler) -> Handler:
    """A page: without a session, 303 to ``/login?next=<path>``."""

    @functools.wraps(handler)
    async def wrapper(request: Request) -> Response:
        if caller(request) is None:
            target = quote(request.url.path, safe="/")
            return RedirectResponse(f"/login?next={target}", status_code=303)
        return await handler(request)

    return wrapper


def api(handler: Callable[[Request, Caller], Awaitable[Response]]) -> Handler:
    """A read-only API route or stream: without a session, 401."""

    @functools.wraps(handler)
    async def wrapper(request: Request) -> Response:
        who = caller(request)
        if who is None:
            return _error(401, "not logged in")
        return await handler(request, who)

    return wrapper


def action(role: str, what: str) -> Callable[..., Handler]:
    """A state-changing route (POST): session, CSRF token, origin, JSON body, `role`.

    The handler gets ``(request, caller, body)`` with `body` the decoded JSON object.
    A caller without `role` gets 403 and an audit record ``hmi_refused`` naming `what`.
    """

    def wrap(handler: Callable[[Request, Caller, dict[str, Any]], Awaitable[Response]]) -> Handler:
        @functools.wraps(handler)
        async def wrapper(request: Request) -> Response:
            who = caller(request)
            if who is None:
                return _error(401, "not logged in")
            if not same_token(request.headers.get("x-csrf-token"), who.session.csrf):
                return _error(403, "missing or wrong CSRF token (reload the page)")
            if not _same_origin(request):
                return _error(403, "cross-origin request refused")
            if request.headers.get("content-type", "").split(";")[0].strip() != (
                "application/json"
            ):
                return _error(415, "expected a JSON body (Content-Type: application/json)")
            try:
                body = json.loads(await read_body(request) or b"{}")
            except BodyTooLargeError as exc:
                return _error(413, str(exc))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                return _error(400, f"malformed JSON: {exc}")
            if not isinstance(body, dict):
                return _error(400, "expected a JSON object")
            params = request.path_params
            if not has_role(who.user.role, role):
                detail = what.format(
                    **params, **{k: str(body.get(k, "?"))[:64] for k in ("output",)}
                )
                _ctx(request).audit(
                    "hmi_refused",
                    who.by,
                    detail,
                    site=params.get("site"),
                    loop=params.get("loop"),
                    new=_jsonable(body),
                    outcome="refused",
                    reason=f"role {who.user.role} may not do this (needs {role})",
                )
                return _error(403, f"your role ({who.user.role}) may not do this: needs {role}")
            return await handler(request, who, body)

        return wrapper

    return wrap


def _jsonable(body: dict[str, Any]) -> Any:
    text = json.dumps(body, default=str)
    return body if len(text) <= 500 else text[:500]


# ------------------------------------------------------------------------- login
_LOGIN_CSS: Final = """
body{font-family:system-ui,sans-serif;background:#1f2530;color:#e8ecf1;display:flex;
align-items:center;justify-content:center;min-height:100vh;margin:0}
form{background:#2a3140;padding:2rem 2.5rem;border-radius:8px;min-width:18rem}
h1{font-size:1.2rem;margin:0 0 1.2rem}label{display:block;margin:.8rem 0 .3rem}
input{width:100%;box-sizing:border-box;padding:.5rem;border-radius:4px;border:1px solid #556;
background:#1b2029;color:#fff}button{margin-top:1.2rem;width:100%;padding:.6rem;border:0;
border-radius:4px;background:#3d7be0;color:#fff;font-weight:600;cursor:pointer}
.err{color:#ff8a80;margin-top:1rem}
"""


def _safe_next(target: str | None) -> str:
    """`target` if it is a path of this site, else ``/`` (no open redirect).

    Only ``/`` followed by printable ASCII without a backslash or a space, never
    ``//``: browsers drop tabs and newlines in a URL, read a backslash as a slash and
    ``//host`` as another site.
    """
    if (
        not target
        or len(target) > 2000
        or not target.startswith("/")
        or any(not 0x21 <= ord(c) < 0x7F or c == "\\" for c in target)
    ):
        return "/"
    parts = urlsplit(target)
    if parts.scheme or parts.netloc or target.startswith("//"):
        return "/"
    return target


def login_page(request: Request, error: str = "", status: int = 200) -> Response:
    """``GET /login``: the form, with a fresh pre-session token in a cookie and the form."""
    token = secrets.token_urlsafe(32)
    nonce = secrets.token_urlsafe(16)
    nxt = html.escape(_safe_next(request.query_params.get("next")), quote=True)
    err = f'<p class="err" id="error">{html.escape(error)}</p>' if error else ""
    body = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width,initial-scale=1">
<title>apc-gateway HMI: log in</title><style nonce="{nonce}">{_LOGIN_CSS}</style></head>
<body><form method="post" action="/login"><h1>apc-gateway HMI</h1>
<input type="hidden" name="csrf" value="{token}"><input type="hidden" name="next" value="{nxt}">
<label for="user">User</label>
<input id="user" name="user" autocomplete="username" required autofocus>
<label for="password">Password</label>
<input id="password" name="password" type="password" autocomplete="current-password" required>
<button type="submit" id="login">Log in</button>{err}</form></body></html>"""
    response = HTMLResponse(body, status_code=status)
    response.headers["content-security-policy"] = (
        f"default-src 'none'; style-src 'nonce-{nonce}'; form-action 'self'; "
        "frame-ancestors 'none'; base-uri 'none'"
    )
    response.set_cookie(
        LOGIN_COOKIE,
        token,
        max_age=3600,
        path="/login",
        secure=_ctx(request).secure,
        httponly=True,
        samesite="strict",
    )
    return response


async def _form(request: Request) -> dict[str, str]:
    if request.headers.get("content-type", "").split(";")[0].strip() != (
        "application/x-www-form-urlencoded"
    ):
        raise ValueError("expected a form (application/x-www-form-urlencoded)")
    fields = parse_qs((await read_body(request)).decode("utf-8"), max_num_fields=8)
    return {k: v[0] for k, v in fields.items()}


async def login(request: Request) -> Response:
    """``POST /login``: check the pre-session token, throttle, verify, start a session."""
    ctx = _ctx(request)
    try:
        form = await _form(request)
    except (ValueError, UnicodeDecodeError, BodyTooLargeError) as exc:
        return _error(400, str(exc))
    if not same_token(form.get("csrf"), request.cookies.get(LOGIN_COOKIE)):
        return login_page(request, "The login form expired: please try again.", 403)
    name, password = form.get("user", "")[:64], form.get("password", "")[:1024]
    peer = _peer(request)
    user_key, peer_key = f"user:{name}", f"peer:{peer}"
    wait = ctx.throttle.begin(user_key, peer_key)  # counted as a failure until it succeeds
    if wait > 0:
        return login_page(request, f"Too many failed logins: wait {max(1.0, wait):.0f} s.", 429)
    user = await asyncio.to_thread(ctx.users.verify, name, password)
    if user is None:
        ctx.throttle.still_failed(user_key, peer_key)
        ctx.audit(
            "hmi_login_failed",
            f"{name[:32] or '?'} from {peer}",
            "login",
            outcome="refused",
            reason="wrong user name or password",
        )
        return login_page(request, "Wrong user name or password.", 401)
    ctx.throttle.succeeded(user_key, begun=(peer_key,))
    ctx.end_session(request.cookies.get(SESSION_COOKIE))  # a session from before: over
    session = ctx.sessions.create(user.name, peer)
    ctx.audit("hmi_login", f"{user.name}@hmi", "login", new=user.role, reason=f"from {peer}")
    response = RedirectResponse(_safe_next(form.get("next")), status_code=303)
    response.set_cookie(
        SESSION_COOKIE,
        session.id,
        path="/",
        secure=ctx.secure,
        httponly=True,
        samesite="strict",
    )
    response.delete_cookie(LOGIN_COOKIE, path="/login")
    return response


async def logout(request: Request) -> Response:
    """``POST /logout`` (form field ``csrf`` or header ``X-CSRF-Token``): end the session."""
    ctx = _ctx(request)
    who = caller(request)
    if who is None:
        return _error(401, "not logged in")
    try:
        form = await _form(request)
    except (ValueError, UnicodeDecodeError, BodyTooLargeError):
        form = {}
    token = form.get("csrf") or request.headers.get("x-csrf-token")
    if not same_token(token, who.session.csrf):
        return _error(403, "missing or wrong CSRF token (reload the page)")
    ctx.end_session(who.session.id)
    ctx.audit("hmi_logout", who.by, "logout")
    response = RedirectResponse("/login", status_code=303)
    response.delete_cookie(SESSION_COOKIE, path="/")
    return response

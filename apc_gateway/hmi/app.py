"""The HMI's web application (Starlette): pages, JSON API, the live stream, actions.

==============================================  =========  ==============================
route                                           role       what
==============================================  =========  ==============================
``GET /login``, ``POST /login``                 (none)     the login form
``POST /logout``                                viewer     end the session
``GET /``                                       viewer     fleet overview (page)
``GET /loop/{site}/{loop}``                     viewer     a loop's faceplate (page)
``GET /audit``                                  viewer     the audit log (page)
``GET /static/{name}``                          viewer     the pages' scripts and styles
``GET /api/session``                            viewer     user, role, CSRF token
``GET /api/fleet``                              viewer     every loop: mode, health, alarms
``GET /api/alarms``                             viewer     alarms (active and acknowledged)
``GET /api/loops/{site}/{loop}``                viewer     state, last telemetry, events
``GET /api/loops/{site}/{loop}/history``        viewer     trend points (``?seconds=``)
``GET /api/audit``                              viewer     audit records (``?seconds=``)
``GET /api/stream``                             viewer     Server-Sent Events (``?site=&loop=``)
``POST /api/loops/{site}/{loop}/mode``          operator   ``{"mode": "AUTO"}``
``POST /api/loops/{site}/{loop}/setpoint``      operator   ``{"output": "y1", "value": 6}``
``POST /api/loops/{site}/{loop}/limits``        operator   ``{"output", "low", "high"}``
``POST /api/loops/{site}/{loop}/ack``           operator   latched measurements (``cmd/ack``)
``POST /api/loops/{site}/{loop}/reset-covariance``  engineer  ``cmd/reset_covariance``
``POST /api/alarms/ack``                        operator   ``{"ids": [...]}``: alarms
==============================================  =========  ==============================

Every command goes through :meth:`FleetHub.command
<apc_gateway.hmi.fleet.FleetHub.command>` (the console path: the loop validates, applies
and audits it, with the HMI user as ``by``); the answer is the loop's outcome.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator
from typing import Any, Final

from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import JSONResponse, Response, StreamingResponse
from starlette.routing import Route

from apc_gateway.console.client import ConsoleError
from apc_gateway.telemetry.audit_records import audit_record
from apc_gateway.telemetry.records import MODES, validate_name

from . import assets
from .auth import AuthContext, Caller, action, api, login, login_page, logout, page
from .fleet import FleetHub
from .history import History, HistoryError, trend_point
from .journal import alarm_id

__all__ = ["MAX_STREAMS", "MAX_STREAMS_PER_SESSION", "ROUTES", "build_app"]

_log = logging.getLogger(__name__)

MAX_STREAMS: Final = 64
"""Open live streams at most (all browsers together)."""

MAX_STREAMS_PER_SESSION: Final = 8
"""Open live streams of one session at most (one user cannot take all of them)."""

_KEEPALIVE_S: Final = 15.0
_SECURITY_HEADERS: Final = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"cache-control", b"no-store"),
    (b"cross-origin-opener-policy", b"same-origin"),
]
_CSP: Final = (
    b"default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    b"connect-src 'self'; form-action 'self'; frame-ancestors 'none'; base-uri 'none'"
)


class SecurityHeaders:
    """ASGI middleware: the same protective headers on every response (HSTS with TLS)."""

    def __init__(self, app: Any, *, hsts: bool) -> None:
        self.app, self.hsts = app, hsts

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                extra = list(_SECURITY_HEADERS)
                if b"content-security-policy" not in names:
                    extra.append((b"content-security-policy", _CSP))
                if self.hsts:
                    extra.append((b"strict-transport-security", b"max-age=31536000"))
                headers += [(k, v) for k, v in extra if k not in names]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _err(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _hub(request: Request) -> FleetHub:
    return request.app.state.hub  # type: ignore[no-any-return]


def _history(request: Request) -> History:
    return request.app.state.history  # type: ignore[no-any-return]


def _target(request: Request) -> tuple[str, str]:
    p = request.path_params
    return validate_name(p["site"], "site"), validate_name(p["loop"], "loop")


def _seconds(request: Request, default: float, most: float = 31 * 86400.0) -> float:
    text = request.query_params.get("seconds", str(default))
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"seconds must be a number, got {text!r}") from None
    if not (math.isfinite(value) and 0 < value <= most):
        raise ValueError(f"seconds must be in (0, {most:g}], got {text}")
    return value


# ------------------------------------------------------------------------ pages
@page
async def overview_page(request: Request) -> Response:
    """The fleet overview."""
    return assets.page("overview.html")


@page
async def faceplate_page(request: Request) -> Response:
    """One loop's faceplate."""
    try:
        _target(request)
    except ValueError as exc:
        return _err(404, str(exc))
    return assets.page("faceplate.html")


@page
async def audit_page(request: Request) -> Response:
    """The audit log."""
    return assets.page("audit.html")


@page
async def static_file(request: Request) -> Response:
    """One of the pages' scripts or stylesheets."""
    return assets.static(request.path_params["name"])


# ------------------------------------------------------------------------ reads
@api
async def session_info(request: Request, who: Caller) -> Response:
    """Who is logged in, with which role, the session's CSRF token and open streams."""
    hub = _hub(request)
    return JSONResponse(
        {
            "user": who.user.name,
            "role": who.user.role,
            "csrf": who.session.csrf,
            "fabric": hub.fabric_status,
            "history": _history(request).where,
            "streams": sum(1 for x in hub.listeners if x.owner == who.session.id),
        }
    )


@api
async def fleet(request: Request, who: Caller) -> Response:
    """Every loop the HMI has seen."""
    hub = _hub(request)
    return JSONResponse({"fabric": hub.fabric_status, "loops": hub.fleet()})


@api
async def loop_detail(request: Request, who: Caller) -> Response:
    """One loop: its overview row, state, last telemetry and the events the hub holds."""
    try:
        site, loop = _target(request)
    except ValueError as exc:
        return _err(404, str(exc))
    hub = _hub(request)
    view = hub.views.get((site, loop))
    if view is None:
        return _err(404, f"no loop {site}/{loop} on the fabric (yet)")
    from .fleet import summary

    return JSONResponse(
        {
            "summary": summary(view, hub.acks),
            "state": view.state,
            "state_error": view.state_error,
            "telemetry": view.telemetry,
            "events": hub.events(site, loop)[-200:],
        }
    )


@api
async def loop_history(request: Request, who: Caller) -> Response:
    """Trend points of one loop: the historian's when there is one, else the gateway's."""
    try:
        site, loop = _target(request)
        seconds = _seconds(request, 600.0)
    except ValueError as exc:
        return _err(400, str(exc))
    history = _history(request)
    end = time.time()
    if history.available:
        try:
            points = await history.telemetry(site, loop, end - seconds, end + 1.0)
        except HistoryError as exc:
            return _err(503, str(exc))
        return JSONResponse({"source": history.where, "points": points})
    records = await _hub(request).replay_telemetry(site, loop)
    points = [trend_point(r) for r in records if (r.get("time") or 0) >= end - seconds]
    return JSONResponse({"source": "gateway replay buffer", "points": points})


@api
async def audit_log(request: Request, who: Caller) -> Response:
    """The loops' audit events (historian + live) and the HMI's own records, newest first."""
    try:
        seconds = _seconds(request, 86400.0)
    except ValueError as exc:
        return _err(400, str(exc))
    hub, history = _hub(request), _history(request)
    end = time.time()
    start = end - seconds
    events = {e["id"]: e for e in hub.events(None, None)}
    if history.available:
        try:
            for e in await history.events(None, None, start, end + 1.0):
                events.setdefault(alarm_id(e), e)
        except HistoryError as exc:
            _log.warning("audit log: %s", exc)
    rows = [
        row
        for e in events.values()
        if (e.get("time") or 0) >= start and (row := _audit_row(e)) is not None
    ]
    rows += [{**r, "source": "hmi"} for r in hub.journal.audit_records(start, end + 1.0)]
    rows.sort(key=lambda r: r.get("time") or 0.0, reverse=True)
    return JSONResponse({"records": rows[:2000]})


def _audit_row(event: dict[str, Any]) -> dict[str, Any] | None:
    record = audit_record(
        str(event.get("site")),
        str(event.get("loop")),
        float(event.get("time") or 0.0),
        str(event.get("kind")),
        str(event.get("message", "")),
        event.get("data") or {},
    )
    return None if record is None else {**record, "source": "loop"}


@api
async def alarms(request: Request, who: Caller) -> Response:
    """The alarms among the events the hub holds (active and acknowledged), oldest first."""
    return JSONResponse({"alarms": [e for e in _hub(request).events(None, None) if e["alarm"]]})


@api
async def stream(request: Request, who: Caller) -> Response:
    """Server-Sent Events: the overview's (no ``loop``) or one loop's live messages."""
    site = request.query_params.get("site") or None
    loop = request.query_params.get("loop") or None
    try:
        if (site is None) != (loop is None):
            raise ValueError("give both site and loop, or neither")
        if site is not None and loop is not None:
            validate_name(site, "site")
            validate_name(loop, "loop")
    except ValueError as exc:
        return _err(400, str(exc))
    hub = _hub(request)
    if len(hub.listeners) >= MAX_STREAMS:
        return _err(503, f"too many live streams open ({MAX_STREAMS})")
    mine = sum(1 for x in hub.listeners if x.owner == who.session.id)
    if mine >= MAX_STREAMS_PER_SESSION:
        return _err(429, f"too many live streams of this session ({MAX_STREAMS_PER_SESSION})")
    auth = request.app.state.auth
    listener = hub.listen(site, loop, owner=who.session.id)
    checked = [time.monotonic()]

    def still_allowed() -> bool:
        """Whether the session lives and its user is still in the users file.

        The file is looked at every :data:`_KEEPALIVE_S` at most: a stream makes no
        requests that would notice a removed user.
        """
        if not auth.sessions.alive(who.session):
            return False
        now = time.monotonic()
        if now >= checked[0] + _KEEPALIVE_S:
            checked[0] = now
            if auth.users.get(who.user.name) is None:
                auth.end_session(who.session.id)
                return False
        return True

    async def messages() -> AsyncIterator[bytes]:
        try:
            yield b"retry: 3000\n\n"
            while True:
                try:
                    item = await asyncio.wait_for(listener.queue.get(), _KEEPALIVE_S)
                except TimeoutError:
                    if not still_allowed():
                        yield b"event: end\ndata: {}\n\n"
                        return
                    yield b": keepalive\n\n"
                    continue
                if item is None or not still_allowed():
                    yield b"event: end\ndata: {}\n\n"
                    return
                kind, data = item
                try:
                    payload = json.dumps(data, separators=(",", ":"), allow_nan=False, default=str)
                except (TypeError, ValueError, RecursionError) as exc:  # never ends the stream
                    _log.warning("live stream: a %s message not sent: %s", kind, exc)
                    continue
                yield f"event: {kind}\ndata: {payload}\n\n".encode()
        finally:
            hub.unlisten(listener)

    return StreamingResponse(
        messages(),
        media_type="text/event-stream",
        headers={"x-accel-buffering": "no"},
    )


# ---------------------------------------------------------------------- actions
def _number(body: dict[str, Any], key: str, *, optional: bool = False) -> float | None:
    value = body.get(key)
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{key} must be a finite number, got {value!r}")
    return float(value)


def _output(body: dict[str, Any], *, optional: bool = False) -> str | None:
    value = body.get("output")
    if value is None and optional:
        return None
    if not isinstance(value, str) or not 0 < len(value) <= 64:
        raise ValueError(f"output must be a name, got {value!r}")
    return value


async def _send(request: Request, who: Caller, name: str, fields: dict[str, Any]) -> Response:
    try:
        site, loop = _target(request)
    except ValueError as exc:
        return _err(404, str(exc))
    try:
        result = await _hub(request).command(who.by, site, loop, name, fields)
    except ConsoleError as exc:
        return _err(503, str(exc))
    return JSONResponse({**result.as_json(), "ok": result.ok})


@action("operator", "mode")
async def set_mode(request: Request, who: Caller, body: dict[str, Any]) -> Response:
    """Request a mode (the loop's mode rules decide)."""
    mode = body.get("mode")
    if mode not in MODES:
        return _err(400, f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return await _send(request, who, "mode", {"mode": mode})


@action("operator", "setpoint {output}")
async def set_setpoint(request: Request, who: Caller, body: dict[str, Any]) -> Response:
    """Replace one output's setpoint (the loop checks its range)."""
    try:
        fields = {"output": _output(body), "value": _number(body, "value")}
    except ValueError as exc:
        return _err(400, str(exc))
    return await _send(request, who, "setpoint", fields)


@action("operator", "limits {output}")
async def set_limits(request: Request, who: Caller, body: dict[str, Any]) -> Response:
    """Set one output's operator (CV) limits: a number, ``null`` (none) or absent (kept)."""
    try:
        fields: dict[str, Any] = {"output": _output(body)}
        for key in ("low", "high"):
            if key in body:
                fields[key] = _number(body, key, optional=True)
    except ValueError as exc:
        return _err(400, str(exc))
    return await _send(request, who, "limits", fields)


@action("operator", "ack measurements")
async def ack_measurements(request: Request, who: Caller, body: dict[str, Any]) -> Response:
    """Acknowledge latched measurements (one output, or all): the loop's ``cmd/ack``."""
    try:
        output = _output(body, optional=True)
    except ValueError as exc:
        return _err(400, str(exc))
    return await _send(request, who, "ack", {} if output is None else {"output": output})


@action("engineer", "reset_covariance")
async def reset_covariance(request: Request, who: Caller, body: dict[str, Any]) -> Response:
    """Reset the estimator's covariance."""
    return await _send(request, who, "reset_covariance", {})


@action("operator", "alarm acknowledgement")
async def ack_alarms(request: Request, who: Caller, body: dict[str, Any]) -> Response:
    """Acknowledge alarms by id; answers which were acknowledged now and which not."""
    ids = body.get("ids")
    if not (isinstance(ids, list) and 0 < len(ids) <= 500 and all(isinstance(i, str) for i in ids)):
        return _err(400, "ids must be a list of 1 to 500 alarm ids")
    hub = _hub(request)
    done, skipped = [], {}
    for key in ids:
        event = hub.find_event(key)
        if event is None:
            skipped[key] = "no such event"
        elif not hub.decorate(event)["alarm"]:
            skipped[key] = "not an alarm"
        elif await asyncio.to_thread(hub.acknowledge, event, who.by) is None:
            skipped[key] = "already acknowledged"
        else:
            done.append(key)
    status = 200 if done or not skipped else 409
    return JSONResponse({"acknowledged": done, "skipped": skipped}, status_code=status)


# -------------------------------------------------------------------------- app
ROUTES: Final = (
    ("/login", login_page, ["GET"]),
    ("/login", login, ["POST"]),
    ("/logout", logout, ["POST"]),
    ("/", overview_page, ["GET"]),
    ("/loop/{site}/{loop}", faceplate_page, ["GET"]),
    ("/audit", audit_page, ["GET"]),
    ("/static/{name}", static_file, ["GET"]),
    ("/api/session", session_info, ["GET"]),
    ("/api/fleet", fleet, ["GET"]),
    ("/api/alarms", alarms, ["GET"]),
    ("/api/loops/{site}/{loop}", loop_detail, ["GET"]),
    ("/api/loops/{site}/{loop}/history", loop_history, ["GET"]),
    ("/api/audit", audit_log, ["GET"]),
    ("/api/stream", stream, ["GET"]),
    ("/api/loops/{site}/{loop}/mode", set_mode, ["POST"]),
    ("/api/loops/{site}/{loop}/setpoint", set_setpoint, ["POST"]),
    ("/api/loops/{site}/{loop}/limits", set_limits, ["POST"]),
    ("/api/loops/{site}/{loop}/ack", ack_measurements, ["POST"]),
    ("/api/loops/{site}/{loop}/reset-covariance", reset_covariance, ["POST"]),
    ("/api/alarms/ack", ack_alarms, ["POST"]),
)
"""Every route: (path, endpoint, methods)."""


def build_app(
    auth: AuthContext, hub: FleetHub, history: History, *, hsts: bool = False
) -> Starlette:
    """The application; the lifespan starts and stops the hub."""

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        await hub.start()
        try:
            yield
        finally:
            await hub.stop()

    app = Starlette(
        routes=[Route(path, fn, methods=methods) for path, fn, methods in ROUTES],
        middleware=[Middleware(SecurityHeaders, hsts=hsts)],
        lifespan=lifespan,
    )
    app.state.auth = auth
    app.state.hub = hub
    app.state.history = history
    auth.on_audit = hub.broadcast_audit
    auth.on_session_end = hub.end_streams
    return app

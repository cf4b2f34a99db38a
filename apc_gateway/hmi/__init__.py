"""The web HMI: fleet overview, faceplates, alarms and the audit log in a browser.

:mod:`~apc_gateway.hmi.users` (users file, roles, argon2), :mod:`~apc_gateway.hmi.sessions`
(server-side sessions, CSRF, login throttle), :mod:`~apc_gateway.hmi.auth` (login and the
checks of every route), :mod:`~apc_gateway.hmi.journal` (alarm acknowledgements and the
HMI's audit records), :mod:`~apc_gateway.hmi.fleet` (the live view of the fabric, through
the console), :mod:`~apc_gateway.hmi.history` (the historian's store),
:mod:`~apc_gateway.hmi.app` (routes), :mod:`~apc_gateway.hmi.server` (uvicorn, TLS, the
loopback rule), :mod:`~apc_gateway.hmi.cli` (``apc-gateway hmi``, ``hmi-user``). It talks
to the loops only through :mod:`apc_gateway.console` and :mod:`apc_gateway.historian`.
Importing this package imports neither starlette nor zenoh. See ``docs/hmi.md``.
"""

__all__: list[str] = []

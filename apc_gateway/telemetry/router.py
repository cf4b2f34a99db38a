"""``apc-gateway router``: the Zenoh router of a fleet (a Python session in router mode).

Gateways on other machines open their telemetry session as Zenoh *clients* of the router
(``[telemetry] mode = "client"``, ``connect = ["tcp/ROUTER:7447"]``, ``listen = []``);
``tail``, the historian and the HMI connect to it the same way and see every loop of
every gateway: telemetry, events, liveliness tokens, state queries and (where the
access control allows) commands are routed through it. Where zenohd is installed it can
play the same part with the same configuration file.

Measured here (eclipse-zenoh 1.10.2, loopback): after the router is killed and started
again on the same endpoint, client sessions reconnect by themselves within about a
second and re-declare their liveliness tokens and subscriptions; a client session
cannot be *opened* while no router answers. See ``docs/performance.md`` (the fleet) and
``docs/zenoh-security.md`` (``deploy/zenoh/router-tls-acl.json5``: TLS, mTLS, access
control for gateways, operators and viewers).

This module imports :mod:`zenoh` itself (the import contract names it beside the sink):
a router is a process role of its own, not a telemetry sink.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass
from typing import Any

import zenoh

from .zenoh_sink import TelemetryError, check_endpoint, clean_zenoh_error, load_config_file

__all__ = ["RouterSettings", "ZenohRouter", "run_router"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RouterSettings:
    """Where the router listens and what it loads.

    Attributes
    ----------
    listen : tuple of str
        Endpoints to listen on (default every interface, TCP port 7447); with a
        `config_file` and ``listen=None`` the file's.
    connect : tuple of str
        Other routers to connect to (a router mesh); empty by default.
    config_file : str or None
        A Zenoh JSON5 file (TLS, mTLS, access control), loaded first; relative
        certificate paths are resolved against its directory.
    multicast_scouting : bool
        Announce the router by UDP multicast (off: clients are given its address).
    """

    listen: tuple[str, ...] | None = ("tcp/0.0.0.0:7447",)
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False

    def __post_init__(self) -> None:
        for what in ("listen", "connect"):
            value = getattr(self, what)
            if value is None:
                continue
            if isinstance(value, str):
                raise ValueError(f"{what} must be a sequence of endpoints, not {value!r}")
            for ep in value:
                check_endpoint(ep, what)
            object.__setattr__(self, what, tuple(value))
        if self.listen is None and self.config_file is None:
            raise ValueError("a router needs listen endpoints (or a config_file with some)")

    def describe(self) -> str:
        """One line naming the endpoints (for logs)."""
        parts = ["mode=router"]
        if self.listen:
            parts.append("listen=" + ",".join(self.listen))
        if self.connect:
            parts.append("connect=" + ",".join(self.connect))
        if self.config_file:
            parts.append(f"config={self.config_file}")
        return " ".join(parts)


class ZenohRouter:
    """An open router session; :meth:`close` it (or use ``with``).

    Raises
    ------
    TelemetryError
        If the session cannot be opened (a port taken, a bad config file).
    """

    def __init__(self, settings: RouterSettings) -> None:
        self.settings = settings
        try:
            config = (
                load_config_file(settings.config_file)
                if settings.config_file is not None
                else zenoh.Config()
            )
            config.insert_json5("mode", json.dumps("router"))
            if settings.listen is not None:
                config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
            if settings.connect:
                config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
            config.insert_json5(
                "scouting/multicast/enabled", json.dumps(settings.multicast_scouting)
            )
            self._session: Any = zenoh.open(config)
        except zenoh.ZError as exc:
            raise TelemetryError(
                f"cannot open the zenoh router ({settings.describe()}): {clean_zenoh_error(exc)}"
            ) from exc
        self.zid = str(self._session.zid())
        logger.info("zenoh router %s up (%s)", self.zid, settings.describe())

    def close(self) -> None:
        """Close the session (idempotent)."""
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except zenoh.ZError as exc:  # pragma: no cover - best effort
                logger.warning("closing the zenoh router failed: %s", exc)
            logger.info("zenoh router %s closed", self.zid)

    def __enter__(self) -> ZenohRouter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_router(settings: RouterSettings, stop: threading.Event) -> None:
    """Run a router until `stop` is set.

    Raises
    ------
    TelemetryError
        If the router cannot be opened.
    """
    with ZenohRouter(settings):
        stop.wait()

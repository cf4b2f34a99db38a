"""Serving the HMI: the listen address rule, TLS, uvicorn, signals.

The HMI listens on loopback (``127.0.0.1:8080``) unless told otherwise. A non-loopback
address needs a certificate and a key (``--cert``, ``--key``): passwords and session
cookies never cross a network in clear text. With TLS the cookies are ``Secure`` and every
response carries HSTS.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import ssl
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ListenError", "ServeOptions", "check_listen", "is_loopback", "parse_listen", "serve"]

_log = logging.getLogger(__name__)


class ListenError(ValueError):
    """The listen address, the certificate or the key is unusable (the message says why)."""


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8443`` for IPv6) -> ``(host, port)``."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ListenError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]"), int(port)


def is_loopback(host: str) -> bool:
    """Whether `host` is a loopback address (``localhost`` counts)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_listen(host: str, cert: Path | None, key: Path | None) -> ssl.SSLContext | None:
    """The TLS context for this address (None: plain HTTP on loopback).

    Raises
    ------
    ListenError
        A non-loopback address without TLS, one of cert/key without the other, or a
        certificate and key that do not load.
    """
    if (cert is None) != (key is None):
        raise ListenError("--cert and --key go together (the certificate and its private key)")
    if cert is None or key is None:
        if not is_loopback(host):
            raise ListenError(
                f"refusing to listen on {host} without TLS: passwords and session cookies "
                "would cross the network in clear text. Give --cert FILE --key FILE, or "
                "listen on 127.0.0.1 (behind a TLS reverse proxy on this host)"
            )
        return None
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(str(cert), str(key))
    except FileNotFoundError as exc:
        raise ListenError(f"--cert/--key: no such file: {exc.filename}") from None
    except (ssl.SSLError, OSError) as exc:
        raise ListenError(f"--cert {cert} / --key {key}: cannot load them: {exc}") from None
    return context


@dataclass(frozen=True)
class ServeOptions:
    """Where and how to serve."""

    host: str
    port: int
    cert: Path | None = None
    key: Path | None = None
    access_log: bool = False


async def serve(app: object, options: ServeOptions, stop: asyncio.Event) -> None:
    """Serve `app` until `stop` is set (uvicorn; the app's lifespan runs inside).

    Raises
    ------
    OSError
        If the address cannot be bound.
    """
    import uvicorn

    config = uvicorn.Config(
        app,  # type: ignore[arg-type]
        host=options.host,
        port=options.port,
        ssl_certfile=str(options.cert) if options.cert else None,
        ssl_keyfile=str(options.key) if options.key else None,
        ssl_version=ssl.PROTOCOL_TLS_SERVER,
        log_config=None,  # our logging configuration
        access_log=options.access_log,
        proxy_headers=False,  # nothing in front of us is trusted to name the client
        server_header=False,
        timeout_graceful_shutdown=3,
        lifespan="on",
        ws="none",
    )

    class _Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:  # the caller handles the signals
            yield

    server = _Server(config)

    async def stopper() -> None:
        await stop.wait()
        server.should_exit = True

    watcher = asyncio.create_task(stopper())
    try:
        await server.serve()
    except SystemExit:  # uvicorn's start-up failure (it logged why)
        pass
    finally:
        watcher.cancel()
    if not server.started:
        raise OSError(f"cannot serve on {options.host}:{options.port} (see the log above)")

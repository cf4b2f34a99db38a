"""``apc-gateway hmi`` (serve the web HMI) and ``apc-gateway hmi-user`` (the users file).

Exit codes: 0 stopped by SIGTERM/SIGINT, or the users file was written; 1 the HMI could
not serve (the address is taken); 2 a usage error: an argument, the users file, the
certificate, a non-loopback address without TLS, a missing extra.
"""

from __future__ import annotations

import argparse
import getpass
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any

__all__ = [
    "add_hmi_parsers",
    "default_state_dir",
    "default_users_file",
    "run_hmi",
    "run_hmi_user",
]

_log = logging.getLogger(__name__)


def default_users_file() -> Path:
    """``$CONFIGURATION_DIRECTORY/hmi-users.json`` (systemd) or under ``$XDG_CONFIG_HOME``."""
    conf = os.environ.get("CONFIGURATION_DIRECTORY", "").split(":")[0]
    if conf:
        return Path(conf) / "hmi-users.json"
    xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(xdg) / "apc-gateway" / "hmi-users.json"


def default_state_dir() -> Path:
    """``$STATE_DIRECTORY`` (systemd) or ``$XDG_STATE_HOME/apc-gateway``."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state)
    xdg = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(xdg) / "apc-gateway"


def add_hmi_parsers(sub: Any) -> None:
    """Add ``hmi`` and ``hmi-user`` to the subparsers of ``apc-gateway``."""
    h = sub.add_parser(
        "hmi",
        help="serve the web HMI: fleet overview, faceplates, alarms, audit log (docs/hmi.md)",
        description="Serve the web HMI on loopback (127.0.0.1:8080) unless --listen says "
        "otherwise; a non-loopback address needs --cert and --key. Needs the extra "
        "'hmi' (pip install 'apc-gateway[hmi]'). Runs until SIGTERM/SIGINT.",
    )
    h.add_argument(
        "--users",
        type=Path,
        metavar="FILE",
        help=f"users file (default {default_users_file()}; apc-gateway hmi-user add)",
    )
    h.add_argument(
        "--listen",
        default="127.0.0.1:8080",
        metavar="HOST:PORT",
        help="address to serve on (default 127.0.0.1:8080; non-loopback needs TLS)",
    )
    h.add_argument("--cert", type=Path, metavar="FILE", help="TLS certificate chain (PEM)")
    h.add_argument("--key", type=Path, metavar="FILE", help="TLS private key (PEM)")
    h.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint of a gateway or router (default tcp/127.0.0.1:7447; repeatable)",
    )
    h.add_argument(
        "--config",
        metavar="FILE",
        help="zenoh client configuration (TLS, identity: deploy/zenoh/operator.json5)",
    )
    where = h.add_mutually_exclusive_group()
    where.add_argument(
        "--db", type=Path, metavar="FILE", help="the historian's SQLite file (trends, audit)"
    )
    where.add_argument("--postgres", metavar="DSN", help="the historian's PostgreSQL database")
    h.add_argument(
        "--state-dir",
        type=Path,
        metavar="DIR",
        help=f"where hmi.sqlite keeps acknowledgements and the HMI's audit records "
        f"(default {default_state_dir()})",
    )
    h.add_argument(
        "--session-hours",
        type=float,
        default=8.0,
        metavar="H",
        help="a session ends after H hours without a request (default 8)",
    )
    h.add_argument(
        "--public-url",
        metavar="URL",
        help="the address browsers use behind a TLS reverse proxy on this host, e.g. "
        "https://hmi.example: POSTs must come from that origin, and with https the "
        "cookies are Secure",
    )
    h.add_argument("--access-log", action="store_true", help="log every HTTP request")

    u = sub.add_parser(
        "hmi-user",
        help="add, remove or list the users of the web HMI (hashed passwords, file mode 0600)",
    )
    usub = u.add_subparsers(dest="user_command", required=True, parser_class=type(u))
    add = usub.add_parser(
        "add",
        help="add a user or replace one's password and role (password from stdin or a prompt)",
    )
    add.add_argument("name", metavar="NAME")
    add.add_argument("--role", required=True, choices=("viewer", "operator", "engineer"))
    rm = usub.add_parser("remove", help="remove a user")
    rm.add_argument("name", metavar="NAME")
    ls = usub.add_parser("list", help="list the users and their roles")
    for p in (add, rm, ls):
        p.add_argument("--users", type=Path, metavar="FILE", help=f"default {default_users_file()}")


def _fail(prog: str, message: str) -> int:
    print(f"apc-gateway {prog}: {message}", file=sys.stderr)
    return 2


def _read_password(name: str) -> str:
    if not sys.stdin.isatty():
        line = sys.stdin.readline()
        return line[:-1] if line.endswith("\n") else line
    first = getpass.getpass(f"password for {name}: ")
    if getpass.getpass("again: ") != first:
        raise ValueError("the two passwords differ")
    return first


def run_hmi_user(args: argparse.Namespace) -> int:
    """``apc-gateway hmi-user add|remove|list``."""
    from .users import UsersFileError, UserStore, remove_user, write_user

    path = args.users or default_users_file()
    try:
        if args.user_command == "add":
            try:
                password = _read_password(args.name)
            except (ValueError, EOFError) as exc:
                return _fail("hmi-user", str(exc) or "no password given")
            new = write_user(path, args.name, args.role, password)
            print(f"{'added' if new else 'updated'} {args.name} ({args.role}) in {path} (0600)")
        elif args.user_command == "remove":
            remove_user(path, args.name)
            print(f"removed {args.name} from {path}")
        else:
            for user in UserStore(path).describe():
                print(f"{user['name']}\t{user['role']}")
    except UsersFileError as exc:
        return _fail("hmi-user", str(exc))
    except OSError as exc:
        return _fail("hmi-user", f"{path}: {exc.strerror or exc}")
    return 0


def run_hmi(args: argparse.Namespace) -> int:
    """``apc-gateway hmi``: check everything, then serve until SIGTERM/SIGINT."""
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        return _fail("hmi", f"needs the extra 'hmi': pip install 'apc-gateway[hmi]' ({exc})")
    from .auth import AuthContext, public_origin
    from .fleet import FleetHub
    from .history import History, HistoryError
    from .journal import Journal, JournalError
    from .server import ListenError, ServeOptions, check_listen, parse_listen, serve
    from .sessions import LoginThrottle, SessionStore
    from .users import UsersFileError, UserStore

    if not (0 < args.session_hours <= 24 * 30):
        return _fail("hmi", f"--session-hours must be in (0, 720], got {args.session_hours}")
    try:
        host, port = parse_listen(args.listen)
        tls = check_listen(host, args.cert, args.key)
    except ListenError as exc:
        return _fail("hmi", str(exc))
    try:
        origin = None if args.public_url is None else public_origin(args.public_url)
    except ValueError as exc:
        return _fail("hmi", str(exc))
    users_path = args.users or default_users_file()
    try:
        users = UserStore(users_path)
    except UsersFileError as exc:
        return _fail("hmi", str(exc))
    if len(users) == 0:
        return _fail("hmi", f"{users_path}: no users (apc-gateway hmi-user add NAME --role R)")
    if args.config is not None and not Path(args.config).is_file():
        return _fail("hmi", f"--config {args.config}: no such file")
    state_dir = args.state_dir or default_state_dir()
    try:
        state_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        journal = Journal(state_dir / "hmi.sqlite")
    except (OSError, JournalError) as exc:
        return _fail("hmi", f"--state-dir {state_dir}: {exc}")
    try:
        history = History(args.db, args.postgres)
    except HistoryError as exc:
        journal.close()
        return _fail("hmi", str(exc))
    connect = tuple(args.connect or ())
    if not connect and args.config is None:
        connect = ("tcp/127.0.0.1:7447",)
    hub = FleetHub(connect, args.config, journal)
    auth = AuthContext(
        users=users,
        sessions=SessionStore(idle_s=args.session_hours * 3600.0),
        throttle=LoginThrottle(),
        journal=journal,
        secure=tls is not None or (origin or "").startswith("https:"),
        origin=origin,
    )
    import asyncio  # here, not at the top: `apc-gateway health` must stay light

    from .app import build_app

    app = build_app(auth, hub, history, hsts=tls is not None)
    options = ServeOptions(host, port, args.cert, args.key, args.access_log)
    scheme = "https" if tls is not None else "http"

    async def main_async() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        _log.info(
            "HMI on %s://%s:%d/ (users %s, %d of them; history: %s; fabric %s)",
            scheme,
            host,
            port,
            users_path,
            len(users),
            history.where,
            args.config or ", ".join(connect),
        )
        await serve(app, options, stop)

    try:
        asyncio.run(main_async())
    except OSError as exc:
        print(f"apc-gateway hmi: {exc}", file=sys.stderr)
        return 1
    finally:
        history.close()
        journal.close()
    return 0

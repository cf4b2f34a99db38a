"""``apc-gateway historian`` (record) and ``apc-gateway export`` (a loop's data file).

Exit codes: 0 done (the historian: stopped by SIGTERM/SIGINT); 1 the writer failed; 2 bad
arguments, an unusable database or no gateway reachable.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["add_historian_parsers", "default_database", "parse_time", "run_export", "run_historian"]

_log = logging.getLogger(__name__)


def default_database() -> Path:
    """``$STATE_DIRECTORY/historian.sqlite`` (systemd) or under ``$XDG_STATE_HOME``."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state) / "historian.sqlite"
    xdg = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(xdg) / "apc-gateway" / "historian.sqlite"


def _days(text: str) -> float | None:
    if text.lower() in ("none", "forever", "0"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be a number of days or 'forever', got {text!r}"
        ) from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _store_options(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--db", type=Path, metavar="FILE", help=f"SQLite file (default {default_database()})"
    )
    where.add_argument(
        "--postgres",
        metavar="DSN",
        help="PostgreSQL connection string, e.g. postgresql://historian@db/apc (password "
        "from PGPASSFILE or PGPASSWORD)",
    )


def add_historian_parsers(sub: Any) -> None:
    """Add ``historian`` and ``export`` to the subparsers of ``apc-gateway``."""
    h = sub.add_parser(
        "historian",
        help="record the telemetry and events of every loop on the fabric (SQLite or PostgreSQL)",
        description="Subscribe to apc/*/*/telemetry and apc/*/*/events and store them; "
        "gaps in seq are filled from the gateways' replay buffers or recorded. Runs until "
        "SIGTERM/SIGINT.",
    )
    _store_options(h)
    h.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="zenoh endpoint of a gateway or router (default tcp/127.0.0.1:7447; repeatable)",
    )
    h.add_argument(
        "--config",
        metavar="FILE",
        help="zenoh client configuration (TLS, identity: deploy/zenoh/viewer.json5)",
    )
    h.add_argument(
        "--retention-days",
        type=_days,
        default=90.0,
        metavar="D",
        help="keep telemetry D days (default 90; 'forever')",
    )
    h.add_argument(
        "--events-retention-days",
        type=_days,
        default=730.0,
        metavar="D",
        help="keep events and gap reports D days (default 730; 'forever')",
    )
    h.add_argument(
        "--downsample-after-days",
        type=_days,
        default=7.0,
        metavar="D",
        help="thin telemetry older than D days to one record per --downsample-s "
        "(default 7; 'forever' = never)",
    )
    h.add_argument(
        "--downsample-s",
        type=float,
        default=60.0,
        metavar="S",
        help="bucket of the thinned telemetry (default 60 s)",
    )
    h.add_argument(
        "--stats-every",
        type=float,
        default=60.0,
        metavar="S",
        help="log the write rate every S seconds (default 60)",
    )

    e = sub.add_parser("export", help="write a loop's history as a data file (CSV with units)")
    e.add_argument("target", metavar="SITE/LOOP")
    _store_options(e)
    e.add_argument(
        "--from",
        dest="start",
        required=True,
        metavar="TIME",
        help="start: ISO 8601 (2026-01-01T10:00Z), unix seconds, or an age (-1h, -30m)",
    )
    e.add_argument("--to", dest="end", default="now", metavar="TIME", help="end (default now)")
    e.add_argument("--out", type=Path, required=True, metavar="FILE", help="the CSV data file")
    e.add_argument("--events", type=Path, metavar="FILE", help="also write the events (JSON lines)")


def parse_time(text: str, now: float) -> float:
    """Unix seconds from ISO 8601, unix seconds, ``now`` or an age (``-90s``, ``-2h``, ``-1d``)."""
    text = text.strip()
    if text == "now":
        return now
    m = re.fullmatch(r"-(\d+(?:\.\d+)?)([smhd])", text)
    if m:
        return now - float(m.group(1)) * {"s": 1, "m": 60, "h": 3600, "d": 86400}[m.group(2)]
    try:
        value = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(value):
            raise ValueError(f"{text!r} is not a time (a finite number of unix seconds)")
        return value
    try:
        stamp = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(
            f"{text!r} is not a time (ISO 8601, unix seconds, now, or -30m/-2h/-1d)"
        ) from None
    if stamp.tzinfo is None:
        stamp = stamp.astimezone()  # local time
    return stamp.timestamp()


def _open_store(args: argparse.Namespace, *, create: bool) -> Any:
    from .store import StoreError

    try:
        if args.postgres:
            from .postgres_store import PostgresStore

            return PostgresStore(args.postgres)
        from .sqlite_store import SqliteStore

        path = args.db or default_database()
        if not create and not path.is_file():
            raise StoreError(f"{path}: no such database")
        if create and args.db is None:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        return SqliteStore(path)
    except (StoreError, OSError) as exc:
        raise _Exit(f"{exc}") from None


class _Exit(Exception):  # noqa: N818 - carries the one-line message of exit 2
    pass


def run_historian(args: argparse.Namespace) -> int:
    """``apc-gateway historian``: record until SIGTERM/SIGINT."""
    from apc_gateway.console.fabric import Fabric
    from apc_gateway.telemetry.zenoh_sink import TelemetryError, ZenohSettings

    from .recorder import Recorder, RetentionPolicy

    prog = "apc-gateway historian"
    if not (math.isfinite(args.downsample_s) and args.downsample_s > 0):
        print(f"{prog}: --downsample-s must be > 0", file=sys.stderr)
        return 2
    if args.config is not None and not Path(args.config).is_file():
        print(f"{prog}: --config {args.config}: no such file", file=sys.stderr)
        return 2
    try:
        connect = tuple(args.connect or ())
        if not connect and args.config is None:
            connect = ("tcp/127.0.0.1:7447",)
        settings = ZenohSettings(mode="client", connect=connect, listen=(), config_file=args.config)
    except ValueError as exc:
        print(f"{prog}: --connect: {exc}", file=sys.stderr)
        return 2
    try:
        store = _open_store(args, create=True)
    except _Exit as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        fabric = Fabric(settings)
    except TelemetryError as exc:
        store.close()
        print(f"{prog}: cannot reach a gateway: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    policy = RetentionPolicy(
        telemetry_days=args.retention_days,
        events_days=args.events_retention_days,
        downsample_after_days=args.downsample_after_days,
        downsample_s=args.downsample_s,
    )
    recorder = Recorder(store, fabric, retention=policy)
    _log.info("historian recording apc/*/*/telemetry and apc/*/*/events into %s", store.where)
    try:
        recorder.start()
        last, stored = time.monotonic(), 0
        while not stop.wait(0.2):
            if not recorder.running:
                break
            if time.monotonic() - last >= args.stats_every:
                st = recorder.stats
                rate = (st.stored - stored) / (time.monotonic() - last)
                _log.info(
                    "historian: %.1f records/s stored (%d total, %d replayed, %d gaps, "
                    "%d duplicates, %d dropped)",
                    rate,
                    st.stored,
                    st.replayed,
                    st.gaps,
                    st.duplicates,
                    st.queue_dropped,
                )
                last, stored = time.monotonic(), st.stored
    finally:
        recorder.stop()
        fabric.close()
        store.close()
    if recorder.error is not None:
        print(f"{prog}: the writer failed: {recorder.error}", file=sys.stderr)
        return 1
    st = recorder.stats
    _log.info("historian stopped: %d records stored, %d gaps", st.stored, st.gaps)
    return 0


def run_export(args: argparse.Namespace) -> int:
    """``apc-gateway export SITE/LOOP --from T --to T --out FILE``."""
    import json

    from apc_gateway.console.client import parse_target
    from apc_gateway.datafile import from_telemetry, write_datafile

    from .store import StoreError

    prog = "apc-gateway export"
    now = time.time()
    try:
        target = parse_target(args.target)
        start, end = parse_time(args.start, now), parse_time(args.end, now)
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if end <= start:
        print(f"{prog}: --to must be after --from", file=sys.stderr)
        return 2
    try:
        store = _open_store(args, create=False)
    except _Exit as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        assert target.site is not None and target.loop is not None
        records = store.telemetry(target.site, target.loop, start, end)
        info = store.loop_info(target.site, target.loop)
        events = store.events(target.site, target.loop, start, end) if args.events else []
    except StoreError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    finally:
        store.close()
    if not records:
        print(f"{prog}: no telemetry of {target} between the two times", file=sys.stderr)
        return 1
    limits = info.get("limits") or {}
    units = {
        n: v.get("unit", "")
        for part in ("outputs", "inputs")
        for n, v in (limits.get(part) or {}).items()
    }
    iso = lambda t: dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds")  # noqa: E731
    meta = {
        "site": target.site or "",
        "loop": target.loop or "",
        "source": f"historian export {iso(start)} .. {iso(end)}",
        "records": str(len(records)),
    }
    if info.get("period_s") is not None:
        meta["period_s"] = f"{info['period_s']:g}"
    try:
        write_datafile(args.out, from_telemetry(records, units=units, meta=meta))
        if args.events:
            args.events.write_text("".join(json.dumps(e) + "\n" for e in events), encoding="utf-8")
    except OSError as exc:
        print(f"{prog}: cannot write: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(records)} records of {target} to {args.out}")
    return 0

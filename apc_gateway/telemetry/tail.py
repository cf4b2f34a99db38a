"""``apc-gateway tail``: print live telemetry and events of running loops.

One line per record (shortened here)::

    14:03:07.412  plant1/tanks  AUTO   y h1 6.012/6.500 h2 5.980/6.000  u v1 3.120 ...  0.41 ms
    14:03:07.530  plant1/tanks  EVENT  warning covariance_reset: prediction error 0.82 > 0.5
    14:03:09.001  plant1/tanks  ALIVE  (alive: plant1/tanks)

Events are highlighted (colour on a terminal, ``***`` otherwise); a gap in a stream's
``seq`` is shown as ``[n missed]``. With ``json_lines`` (``tail --json``) every record is
printed as it came, one JSON object a line, with ``stream`` (``telemetry``, ``events``,
``alive``) and ``missed`` added, for scripts. ``tail --csv`` is a recording to stdout
(:mod:`apc_gateway.console.record`). Samples arrive on zenoh threads and are handed to
the asyncio loop with ``loop.call_soon_threadsafe``; parsing and printing happen there.

For the command line: ``return asyncio.run(tail(...))`` (an exit status); settings from
``ZenohSettings.loopback_client(port)`` or ``ZenohSettings(mode="client",
connect=(endpoint,))`` (:mod:`apc_gateway.telemetry.zenoh_sink`).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import json
import sys
import time
from collections.abc import Mapping
from typing import Any, TextIO

from .records import PayloadError, decode_record, printable, telemetry_problem, validate_name
from .zenoh_sink import ZenohListener, ZenohSettings

__all__ = ["HEADER", "format_alive", "format_event", "format_telemetry", "tail"]

_INBOX_SIZE = 10_000
_LABEL_WIDTH = 18

HEADER = (
    f"# {'time':<12}  {'site/loop':<{_LABEL_WIDTH}} {'mode':<8} "
    "y NAME measured/setpoint  u NAME as received (read-back)  e prediction error  latency"
)
"""The column header ``tail`` prints first (events: ``EVENT severity kind: message``)."""

_RESET = "\x1b[0m"
_COLOURS = {"info": "\x1b[36m", "warning": "\x1b[33;1m", "error": "\x1b[31;1m"}


def _clock(t: Any) -> str:
    """Local wall-clock time ``HH:MM:SS.mmm`` of a unix time (``--`` if unusable)."""
    try:
        return _dt.datetime.fromtimestamp(float(t)).strftime("%H:%M:%S.%f")[:-3]
    except (TypeError, ValueError, OverflowError, OSError):
        return "--:--:--.---"


def _num(x: Any, fmt: str = ".4g") -> str:
    if isinstance(x, bool) or not isinstance(x, int | float):
        return "-"
    try:
        return format(x, fmt)
    except (OverflowError, ValueError):  # an integer too large for a float
        return "-"


def _signals(values: Any, fmt: str = ".4g") -> str:
    if not isinstance(values, Mapping) or not values:
        return "-"
    return " ".join(f"{name} {_num(v, fmt)}" for name, v in values.items())


def format_telemetry(record: Mapping[str, Any], missed: int = 0) -> str:
    """One line for a telemetry record.

    Parameters
    ----------
    record : Mapping
        A decoded ``apc-gateway/telemetry/1`` record (missing fields print as ``-``).
    missed : int
        Records missed before this one in its stream (shown when > 0).

    Returns
    -------
    str
        Time, site/loop, mode, ``y`` as measured/setpoint per output, ``u``, prediction
        error per output, latency (ms); no newline.
    """
    y = record.get("y") if isinstance(record.get("y"), Mapping) else {}
    ysp = record.get("ysp") if isinstance(record.get("ysp"), Mapping) else {}
    names = list(y) + [n for n in ysp if n not in y]
    outputs = " ".join(f"{n} {_num(y.get(n))}/{_num(ysp.get(n))}" for n in names) or "-"
    label = f"{record.get('site', '?')}/{record.get('loop', '?')}"
    line = (
        f"{_clock(record.get('time'))}  {label:<{_LABEL_WIDTH}} {record.get('mode', '?'):<8} "
        f"y {outputs}  u {_signals(record.get('u'))}  "
        f"e {_signals(record.get('prediction_error'), '+.1e')}  "
        f"{_num(record.get('latency_ms'), '.2f')} ms"
    )
    quality = record.get("quality")
    bad = [n for n, q in quality.items() if q != "GOOD"] if isinstance(quality, Mapping) else []
    if bad:
        line += "  !quality " + ",".join(bad)
    if missed > 0:
        line += f"  [{missed} missed]"
    return printable(line)


def format_event(event: Mapping[str, Any], missed: int = 0, *, colour: bool = False) -> str:
    """One highlighted line for an event.

    Parameters
    ----------
    event : Mapping
        A decoded ``apc-gateway/event/1`` record.
    missed : int
        Events missed before this one (shown when > 0).
    colour : bool
        ANSI colour by severity (else the line is marked with ``***``).

    Returns
    -------
    str
        No newline.
    """
    severity = str(event.get("severity", "?"))
    label = f"{event.get('site', '?')}/{event.get('loop', '?')}"
    text = f"{severity} {event.get('kind', '?')}: {event.get('message', '')}"
    data = event.get("data")
    if isinstance(data, Mapping) and data:
        details = json.dumps(data, separators=(",", ":"), ensure_ascii=False)
        text += f"  {details if len(details) <= 120 else details[:117] + '...'}"
    if missed > 0:
        text += f"  [{missed} missed]"
    text, label = printable(text), printable(label)
    head = f"{_clock(event.get('time'))}  {label:<{_LABEL_WIDTH}} EVENT    "
    if colour:
        return f"{head}{_COLOURS.get(severity, '')}{text}{_RESET}"
    return f"{head}*** {text}"


def format_alive(site: str, loop: str, alive: bool, now: float, alive_set: set[str]) -> str:
    """One line for a loop appearing or going away, with the loops alive now."""
    label = f"{site}/{loop}"
    state = "ALIVE" if alive else "GONE"
    others = ", ".join(sorted(alive_set)) or "none"
    return f"{_clock(now)}  {label:<{_LABEL_WIDTH}} {state:<8} (alive: {others})"


async def tail(
    settings: ZenohSettings,
    site: str | None = None,
    loop: str | None = None,
    *,
    out: TextIO = sys.stdout,
    max_records: int | None = None,
    duration: float | None = None,
    colour: bool | None = None,
    json_lines: bool = False,
) -> int:
    """Print live telemetry and events of ``apc/<site or *>/<loop or *>``.

    Parameters
    ----------
    settings : ZenohSettings
        How to reach the gateways, e.g. ``ZenohSettings.loopback_client()``.
    site, loop : str, optional
        Only this site / loop (``None``: all).
    out : TextIO
        Where lines go (flushed after each line).
    max_records : int, optional
        Stop after this many telemetry records and events (liveliness lines don't
        count).
    duration : float, optional
        Stop after this many seconds.
    colour : bool, optional
        ANSI colours for events; default: whether `out` is a terminal.
    json_lines : bool
        One JSON object a line (the record with ``stream`` and ``missed``) instead of text.

    Returns
    -------
    int
        Exit status for the command line: 0 (it stopped after `max_records` or
        `duration`). Errors raise instead.

    Raises
    ------
    TelemetryError
        If the zenoh session cannot be opened.
    ValueError
        If a name, `max_records` or `duration` is invalid.
    """
    for name, what in ((site, "site"), (loop, "loop")):
        if name is not None:
            validate_name(name, what)
    if max_records is not None and (isinstance(max_records, bool) or max_records < 1):
        raise ValueError(f"max_records must be >= 1, got {max_records!r}")
    if duration is not None and not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration!r}")
    if colour is None:
        isatty = getattr(out, "isatty", None)
        colour = bool(isatty()) if callable(isatty) else False

    aloop = asyncio.get_running_loop()
    inbox: asyncio.Queue[tuple[Any, ...]] = asyncio.Queue(maxsize=_INBOX_SIZE)
    overflow = 0

    def enqueue(item: tuple[Any, ...]) -> None:  # asyncio thread
        nonlocal overflow
        try:
            inbox.put_nowait(item)
        except asyncio.QueueFull:
            overflow += 1

    def from_zenoh(item: tuple[Any, ...]) -> None:  # zenoh threads
        with contextlib.suppress(RuntimeError):  # RuntimeError: the asyncio loop is closed
            aloop.call_soon_threadsafe(enqueue, item)

    def emit(line: str) -> None:
        out.write(line + "\n")
        out.flush()

    listener = ZenohListener(
        settings,
        lambda stream, s, lp, payload: from_zenoh(("record", stream, s, lp, payload)),
        lambda s, lp, alive: from_zenoh(("alive", s, lp, alive)),
        site=site,
        loop=loop,
    )
    printed = 0
    alive_set: set[str] = set()
    last_seq: dict[tuple[str, str, str], int] = {}
    deadline = None if duration is None else aloop.time() + duration
    try:
        tkey, ekey, _ = listener.key_exprs
        if not json_lines:
            emit(f"# tail {tkey} {ekey} ({settings.describe()})")
            emit(HEADER)
        while max_records is None or printed < max_records:
            timeout = None if deadline is None else deadline - aloop.time()
            if timeout is not None and timeout <= 0:
                break
            try:
                item = await asyncio.wait_for(inbox.get(), timeout)
            except TimeoutError:
                break
            if item[0] == "alive":
                _, s, lp, alive = item
                (alive_set.add if alive else alive_set.discard)(f"{s}/{lp}")
                if json_lines:
                    emit(json.dumps({"stream": "alive", "site": s, "loop": lp, "alive": alive}))
                else:
                    emit(format_alive(s, lp, alive, time.time(), alive_set))
                continue
            _, stream, s, lp, payload = item
            try:
                record = decode_record(payload)
                problem = telemetry_problem(record) if stream == "telemetry" else None
                if problem is not None:
                    raise PayloadError(problem)
            except PayloadError as exc:
                where = printable(f"{s}/{lp}")
                if json_lines:
                    print(f"malformed {stream} sample from {where}: {exc}", file=sys.stderr)
                else:
                    emit(f"?? malformed {stream} sample from {where}: {exc}")
                continue
            missed = 0
            seq = record.get("seq")
            if isinstance(seq, int):
                key = (s, lp, stream)
                previous = last_seq.get(key)
                if previous is not None and seq > previous + 1:
                    missed = seq - previous - 1
                last_seq[key] = seq
            if json_lines:
                emit(json.dumps({"stream": stream, "missed": missed, **record}))
            elif stream == "events":
                emit(format_event(record, missed, colour=colour))
            else:
                emit(format_telemetry(record, missed))
            printed += 1
        if overflow:
            note = f"# {overflow} samples dropped: printing could not keep up"
            print(note, file=sys.stderr) if json_lines else emit(note)
    finally:
        listener.close()
    return 0

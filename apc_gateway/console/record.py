"""``apc-gateway record``: a running gateway's telemetry to data files (CSV with units).

One file per loop (``docs/datafile.md``), the format the step test and the historian's
export write, so ``apc-gateway identify`` reads a recording like a step test. The columns
come from the loop's first record; units, ``period_s`` and ``speed`` from the loop's state
(one query when the loop is first seen). A row is written as each record arrives; the file
is flushed every 50 rows and closed when the recording stops, so a recording that is cut
off is still valid up to its last complete row.

``seq`` is checked per loop: a jump (records lost between the gateway and here) is counted
and reported, never filled in silently, and the rows keep their real ``seq`` so that
``identify`` refuses the gap; a lower ``seq`` is a restart of the gateway.

With an output path ending in ``.parquet`` the recording is written as CSV next to it
(``PATH.csv``) and converted at the end with pyarrow (the ``parquet`` extra): the columns
as in the CSV header (``y.y1 [V]``), the metadata in the schema's metadata.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from apc_gateway.datafile import (
    FORMAT_LINE,
    DataFileError,
    DataFileWriter,
    read_datafile,
    telemetry_columns,
    telemetry_row,
)
from apc_gateway.telemetry.records import (
    PayloadError,
    decode_record,
    telemetry_problem,
    validate_name,
)

from .fabric import Fabric

__all__ = [
    "LoopRecording",
    "RecordError",
    "RecordStats",
    "Recording",
    "check_out",
    "out_path",
    "write_parquet",
]

_log = logging.getLogger(__name__)

_FLUSH_EVERY = 50


class RecordError(ValueError):
    """A recording cannot be made as asked (an output path, a missing extra)."""


@dataclass
class LoopRecording:
    """What was recorded of one loop.

    Attributes
    ----------
    site, loop : str
    path : Path or None
        The file (None: written to a stream).
    rows : int
    missed : int
        Records lost: the sum of the ``seq`` jumps.
    restarts : int
        Times ``seq`` went down (the gateway restarted).
    first_seq, last_seq : int or None
    """

    site: str
    loop: str
    path: Path | None
    rows: int = 0
    missed: int = 0
    restarts: int = 0
    first_seq: int | None = None
    last_seq: int | None = None


@dataclass
class RecordStats:
    """What a recording did, per loop (key ``site/loop``)."""

    loops: dict[str, LoopRecording] = field(default_factory=dict)
    malformed: int = 0
    wall_s: float = 0.0

    @property
    def rows(self) -> int:
        """Rows written over all loops."""
        return sum(r.rows for r in self.loops.values())

    @property
    def missed(self) -> int:
        """Records lost over all loops."""
        return sum(r.missed for r in self.loops.values())


def out_path(template: str, site: str, loop: str) -> Path:
    """The file of one loop: ``{site}`` and ``{loop}`` in ``template`` replaced.

    Raises
    ------
    RecordError
        If the template has other ``{...}`` fields.
    """
    try:
        return Path(template.format(site=site, loop=loop))
    except (KeyError, IndexError, ValueError) as exc:
        raise RecordError(
            f"--out {template!r}: only {{site}} and {{loop}} may be used ({exc})"
        ) from None


def check_out(template: str, wildcard: bool) -> None:
    """Refuse an output path that cannot hold what will be recorded (before subscribing).

    Raises
    ------
    RecordError
    """
    if wildcard and not ("{site}" in template and "{loop}" in template):
        raise RecordError(
            f"--out {template!r}: several loops can match: put {{site}} and {{loop}} in the "
            "path, e.g. rec-{site}-{loop}.csv"
        )
    probe = out_path(template, "site", "loop")
    if not probe.parent.is_dir():
        raise RecordError(f"--out {template!r}: {probe.parent} is not a directory")
    if probe.is_dir():
        raise RecordError(f"--out {template!r}: {probe} is a directory, not a file")
    if probe.suffix == ".parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise RecordError(
                f"--out {template!r}: Parquet needs pyarrow: pip install 'apc-gateway[parquet]' "
                "(or record to .csv)"
            ) from None


def write_parquet(csv_path: Path, path: Path) -> None:
    """Convert a data file to Parquet (columns as headed in the CSV, metadata kept).

    Raises
    ------
    RecordError
        pyarrow is not installed.
    DataFileError
        The CSV is not a data file.
    """
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise RecordError("Parquet needs pyarrow: pip install 'apc-gateway[parquet]'") from None
    df = read_datafile(csv_path)
    arrays = {}
    for k, col in enumerate(df.columns):
        values = [row[k] for row in df.rows]
        if col.text:
            arrays[col.header()] = pa.array(values, type=pa.string())
        elif col.name == "seq":
            arrays[col.header()] = pa.array(
                [None if not math.isfinite(v) else int(v) for v in values], type=pa.int64()
            )
        else:
            arrays[col.header()] = pa.array(
                [None if not math.isfinite(v) else v for v in values], type=pa.float64()
            )
    meta = {"format": FORMAT_LINE.lstrip("# "), **df.meta}
    table = pa.table(arrays).replace_schema_metadata({k: str(v) for k, v in meta.items()})
    pq.write_table(table, path)


class Recording:
    """Subscribe to telemetry of ``site``/``loop`` and write one data file per loop.

    Parameters
    ----------
    fabric : Fabric
        An open client session (closed by the caller).
    site, loop : str or None
        ``None``: every site / loop.
    out : str or TextIO
        A path template (``{site}``, ``{loop}``) or a stream (one loop only).
    state_timeout : float
        Seconds to wait for a loop's state (units, period, speed) when it is first seen.
    clock : callable
        Monotonic seconds (tests).
    """

    def __init__(
        self,
        fabric: Fabric,
        site: str | None,
        loop: str | None,
        out: str | TextIO,
        *,
        state_timeout: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.fabric = fabric
        self.site, self.loop = site, loop
        self.out = out
        self.state_timeout = state_timeout
        self.clock = clock
        self.stats = RecordStats()
        self._inbox: queue.Queue[tuple[str, str, bytes]] = queue.Queue()
        self._writers: dict[str, Any] = {}
        self._signals: dict[str, tuple[list[str], list[str]]] = {}
        self._csv: dict[str, Path] = {}

    def run(
        self,
        *,
        duration: float | None = None,
        count: int | None = None,
        stop: threading.Event | None = None,
        on_row: Callable[[str, LoopRecording], None] | None = None,
    ) -> RecordStats:
        """Record until ``duration`` wall seconds, ``count`` rows or ``stop``.

        Parameters
        ----------
        duration : float, optional
            Wall seconds to record.
        count : int, optional
            Rows to record (over all loops).
        stop : threading.Event, optional
            Set from another thread (a signal handler) to stop.
        on_row : callable, optional
            ``on_row("site/loop", recording)`` after each row (progress).

        Returns
        -------
        RecordStats
            Rows, missed records and restarts per loop; every file is closed (and a
            Parquet file converted) before it returns.

        Raises
        ------
        RecordError
            A second loop for a stream, a bad path template.
        OSError
            A file cannot be written.
        """
        stop = stop or threading.Event()
        t0 = self.clock()
        sub = self.fabric.subscribe(
            self.site,
            self.loop,
            lambda _stream, s, lp, payload: self._inbox.put((s, lp, payload)),
            streams=("telemetry",),
        )
        try:
            while not stop.is_set():
                left = None if duration is None else duration - (self.clock() - t0)
                if left is not None and left <= 0:
                    break
                if count is not None and self.stats.rows >= count:
                    break
                try:
                    s, lp, payload = self._inbox.get(timeout=min(0.2, left or 0.2))
                except queue.Empty:
                    continue
                rec = self._take(s, lp, payload)
                if rec is not None and on_row is not None:
                    on_row(f"{s}/{lp}", rec)
        finally:
            sub.close()
            self._close()
            self.stats.wall_s = self.clock() - t0
        return self.stats

    # ---------------------------------------------------------------- inside
    def _take(self, site: str, loop: str, payload: bytes) -> LoopRecording | None:
        try:
            validate_name(site, "site")
            validate_name(loop, "loop")
            record = decode_record(payload)
            problem = telemetry_problem(record)
            if problem is not None:
                raise PayloadError(problem)
        except ValueError as exc:  # PayloadError, a key that is no site/loop name
            self.stats.malformed += 1
            _log.warning("malformed telemetry from %r/%r skipped: %s", site, loop, exc)
            return None
        key = f"{site}/{loop}"
        rec = self.stats.loops.get(key)
        if rec is None:
            rec = self._open(site, loop, record)
        seq = record.get("seq")
        if isinstance(seq, int) and not isinstance(seq, bool):
            if rec.last_seq is not None:
                if seq > rec.last_seq + 1:
                    rec.missed += seq - rec.last_seq - 1
                    _log.warning(
                        "%s: %d records missed (seq %d -> %d)",
                        key,
                        seq - rec.last_seq - 1,
                        rec.last_seq,
                        seq,
                    )
                elif seq <= rec.last_seq:
                    rec.restarts += 1
                    _log.warning(
                        "%s: seq %d after %d: the gateway restarted", key, seq, rec.last_seq
                    )
            if rec.first_seq is None:
                rec.first_seq = seq
            rec.last_seq = seq
        outputs, inputs = self._signals[key]
        self._writers[key].append(telemetry_row(record, outputs, inputs))
        rec.rows += 1
        return rec

    def _open(self, site: str, loop: str, first: Mapping[str, Any]) -> LoopRecording:
        key = f"{site}/{loop}"
        outputs = list(first.get("y") or first.get("ysp") or {})
        inputs = list(first.get("u") or {})
        units: dict[str, str] = {}
        meta: dict[str, str] = {"site": site, "loop": loop}
        state = None
        try:
            replies = self.fabric.get_state(site, loop, timeout=self.state_timeout)
            state = next((r.state for r in replies if r.state is not None), None)
        except RuntimeError as exc:  # TelemetryError: the query failed
            _log.warning("%s: no state (units, period): %s", key, exc)
        if state is not None:
            signals = state.get("signals") or {}
            for group in ("outputs", "inputs"):  # {"outputs": {name: {"unit": ...}}, ...}
                items = signals.get(group) if isinstance(signals, dict) else None
                for name, spec in (items or {}).items():
                    if isinstance(spec, dict) and spec.get("unit"):
                        units[name] = str(spec["unit"])
            for k in ("period_s", "speed"):
                if isinstance(state.get(k), int | float):
                    meta[k] = f"{state[k]:g}"
        else:
            _log.warning("%s: the loop did not answer the state query: no units or period", key)
        meta["source"] = f"apc-gateway record {time.strftime('%Y-%m-%dT%H:%M:%S%z')}"
        columns = telemetry_columns(outputs, inputs, units)
        self._signals[key] = (outputs, inputs)
        if isinstance(self.out, str):
            path = out_path(self.out, site, loop)
            target = path.with_name(path.name + ".csv") if path.suffix == ".parquet" else path
            if path.suffix == ".parquet":
                self._csv[key] = target
            self._writers[key] = DataFileWriter(target, columns, meta, flush_every=_FLUSH_EVERY)
            rec = LoopRecording(site, loop, path)
        else:
            if self._writers:
                raise RecordError("a stream holds one loop: give --site and --loop")
            self._writers[key] = DataFileWriter(self.out, columns, meta, flush_every=1)
            rec = LoopRecording(site, loop, None)
        self.stats.loops[key] = rec
        return rec

    def _close(self) -> None:
        for key, writer in self._writers.items():
            writer.close()
            csv_path = self._csv.get(key)
            rec = self.stats.loops[key]
            if csv_path is not None and rec.path is not None:
                try:
                    write_parquet(csv_path, rec.path)
                    csv_path.unlink()
                except (RecordError, DataFileError, OSError) as exc:
                    _log.error("%s: Parquet not written (the CSV %s stays): %s", key, csv_path, exc)

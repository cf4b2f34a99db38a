"""The data file format: time series of a loop as CSV with units (``docs/datafile.md``).

One format for everything that writes or reads plant data: the historian's export and the
commissioning commands (step tests, identification). A file is UTF-8 CSV::

    # apc-gateway data 1
    # site: lab
    # loop: quadtank
    # period_s: 1
    # source: historian export 2026-01-01T10:00:00Z .. 2026-01-01T11:00:00Z
    time [s],mode,y.y1 [V],y.y2 [V],ysp.y1 [V],ysp.y2 [V],u.v1 [V],u.v2 [V],quality.y1,quality.y2
    1767261600.000,AUTO,5.480,3.670,5.480,3.670,2.500,2.500,GOOD,GOOD

* ``#`` lines first: the format line, then ``key: value`` metadata (free keys; readers keep
  them in :attr:`DataFile.meta`).
* One header row: each column ``<name> [<unit>]`` (unit optional). Names are ``time``
  (unix s), ``mode``, ``seq``, or ``<role>.<signal>`` with role ``y`` (measured outputs),
  ``ysp`` (setpoints), ``u`` (inputs the plant received), ``quality`` (GOOD, UNCERTAIN,
  BAD) or ``e`` (one-step prediction error).
* Rows: numbers with ``.`` as decimal point; an empty cell is a missing value (NaN).

``pandas.read_csv(path, comment="#")`` reads it as is.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, TextIO

__all__ = [
    "FORMAT_LINE",
    "MAX_FILE_BYTES",
    "ROLES",
    "Column",
    "DataFile",
    "DataFileError",
    "DataFileWriter",
    "from_telemetry",
    "read_datafile",
    "telemetry_columns",
    "telemetry_row",
    "write_datafile",
]

FORMAT_LINE: Final = "# apc-gateway data 1"
"""The first line of every data file."""

MAX_FILE_BYTES: Final = 512 << 20
"""Largest data file read (512 MiB: a month of a small loop at 1 s)."""

ROLES: Final = ("y", "ysp", "u", "quality", "e")
"""Roles of signal columns (``<role>.<signal>``)."""

_TEXT_COLUMNS: Final = ("mode",)
_HEADER_RE = re.compile(r"^\s*([A-Za-z0-9_.:-]+)\s*(?:\[([^\]]*)\])?\s*$")


class DataFileError(ValueError):
    """A data file is malformed (the message names the file, the line and what)."""


@dataclass(frozen=True)
class Column:
    """One column: ``name`` (``time``, ``mode``, ``y.y1``, ...) and its ``unit``."""

    name: str
    unit: str = ""

    @property
    def role(self) -> str:
        """``y``, ``ysp``, ``u``, ``quality``, ``e`` or the name itself (``time``...)."""
        return self.name.split(".", 1)[0] if "." in self.name else self.name

    @property
    def signal(self) -> str | None:
        """The signal name of a ``<role>.<signal>`` column."""
        return self.name.split(".", 1)[1] if "." in self.name else None

    @property
    def text(self) -> bool:
        """Whether the column holds text (mode, quality) rather than numbers."""
        return self.name in _TEXT_COLUMNS or self.role == "quality"

    def header(self) -> str:
        """The header cell."""
        return f"{self.name} [{self.unit}]" if self.unit else self.name


@dataclass
class DataFile:
    """A loop's time series.

    Attributes
    ----------
    columns : list of Column
        The first is ``time [s]``.
    rows : list of list
        One list per row: floats (NaN for missing) or strings for text columns.
    meta : dict of str
        The ``# key: value`` lines.
    """

    columns: list[Column]
    rows: list[list[Any]] = field(default_factory=list)
    meta: dict[str, str] = field(default_factory=dict)

    def column(self, name: str) -> list[Any]:
        """The values of one column (by name, e.g. ``"y.y1"``)."""
        names = [c.name for c in self.columns]
        if name not in names:
            raise KeyError(f"no column {name!r} (columns: {', '.join(names)})")
        i = names.index(name)
        return [row[i] for row in self.rows]

    def signals(self, role: str) -> list[str]:
        """The signals of one role, in column order."""
        return [c.signal for c in self.columns if c.role == role and c.signal is not None]


def _cell(value: Any, text: bool) -> str:
    if text:
        return "" if value is None else str(value)
    if value is None:
        return ""
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    x = float(value)
    return "" if not math.isfinite(x) else repr(x)


def write_datafile(path: str | Path | TextIO, data: DataFile) -> None:
    """Write a data file (to a path, atomically enough: written whole, then renamed)."""
    buf = io.StringIO()
    buf.write(FORMAT_LINE + "\n")
    for key, value in data.meta.items():
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", key) or "\n" in str(value):
            raise DataFileError(f"metadata {key!r}: keys are words, values one line")
        buf.write(f"# {key}: {value}\n")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([c.header() for c in data.columns])
    flags = [c.text for c in data.columns]
    for row in data.rows:
        writer.writerow([_cell(v, t) for v, t in zip(row, flags, strict=True)])
    if isinstance(path, str | Path):
        target = Path(path)
        tmp = target.with_name(target.name + ".tmp")
        try:
            tmp.write_text(buf.getvalue(), encoding="utf-8")
            tmp.replace(target)
        except OSError:
            tmp.unlink(missing_ok=True)  # e.g. the target is a directory: no .tmp left behind
            raise
    else:
        path.write(buf.getvalue())


def read_datafile(path: str | Path) -> DataFile:
    """Read a data file.

    Raises
    ------
    DataFileError
        With the file, the line and what is wrong.
    """
    where = str(path)
    try:
        with Path(path).open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
        if len(raw) > MAX_FILE_BYTES:
            raise DataFileError(
                f"{where}: larger than {MAX_FILE_BYTES >> 20} MiB: split the recording"
            )
        text = raw.decode("utf-8-sig").replace("\r\n", "\n")  # a BOM (Excel) is fine
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(f"{where}: cannot read: {exc}") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != FORMAT_LINE:
        raise DataFileError(f"{where}:1: not an apc-gateway data file (expected {FORMAT_LINE!r})")
    meta: dict[str, str] = {}
    k = 1
    while k < len(lines) and lines[k].startswith("#"):
        body = lines[k][1:].strip()
        if ":" in body:
            key, _, value = body.partition(":")
            meta[key.strip()] = value.strip()
        k += 1
    try:
        rows_text = list(csv.reader(lines[k:]))
    except csv.Error as exc:  # a cell over the csv module's field limit, a stray quote
        raise DataFileError(f"{where}: not CSV: {exc}") from None
    if not rows_text:
        raise DataFileError(f"{where}:{k + 1}: the header row is missing")
    columns = []
    for cell in rows_text[0]:
        m = _HEADER_RE.match(cell)
        if m is None:
            raise DataFileError(f"{where}:{k + 1}: bad column header {cell!r} (name [unit])")
        columns.append(Column(m.group(1), (m.group(2) or "").strip()))
    if not columns or columns[0].name != "time":
        raise DataFileError(f"{where}:{k + 1}: the first column must be 'time [s]'")
    if columns[0].unit not in ("", "s"):
        raise DataFileError(
            f"{where}:{k + 1}: time is in {columns[0].unit!r}: the data format has 'time [s]'"
        )
    seen: set[str] = set()
    for col in columns:
        if col.name in seen:
            raise DataFileError(f"{where}:{k + 1}: column {col.name!r} appears twice")
        seen.add(col.name)
    rows: list[list[Any]] = []
    for n, cells in enumerate(rows_text[1:], start=k + 2):
        if len(cells) != len(columns):
            raise DataFileError(f"{where}:{n}: {len(cells)} cells, the header has {len(columns)}")
        row: list[Any] = []
        for cell, col in zip(cells, columns, strict=True):
            if col.text:
                row.append(cell)
                continue
            try:
                row.append(float(cell) if cell.strip() else math.nan)
            except ValueError:
                raise DataFileError(f"{where}:{n}: {col.name}: {cell!r} is not a number") from None
        if not math.isfinite(row[0]):
            raise DataFileError(f"{where}:{n}: time: {cells[0]!r} is not a finite number")
        rows.append(row)
    return DataFile(columns, rows, meta)


def from_telemetry(
    records: Iterable[Mapping[str, Any]],
    *,
    units: Mapping[str, str] | None = None,
    meta: Mapping[str, str] | None = None,
    outputs: Sequence[str] | None = None,
    inputs: Sequence[str] | None = None,
) -> DataFile:
    """A data file from ``apc-gateway/telemetry/1`` records (oldest first).

    Parameters
    ----------
    records : iterable of Mapping
    units : Mapping[str, str], optional
        Signal name -> unit (from the loop's state ``limits``).
    meta : Mapping[str, str], optional
    outputs, inputs : sequence of str, optional
        Signal order (default: as in the first record).

    Returns
    -------
    DataFile
    """
    recs = list(records)
    units = dict(units or {})
    first = recs[0] if recs else {}
    ys = list(outputs or first.get("y", {}))
    us = list(inputs or first.get("u", {}))
    return DataFile(
        telemetry_columns(ys, us, units),
        [telemetry_row(r, ys, us) for r in recs],
        dict(meta or {}),
    )


def telemetry_columns(
    outputs: Sequence[str], inputs: Sequence[str], units: Mapping[str, str] | None = None
) -> list[Column]:
    """The columns :func:`from_telemetry` writes for these signals (in this order).

    ``time [s], seq, mode, y.*, ysp.*, u.*, e.*, quality.*``.
    """
    units = units or {}
    cols = [Column("time", "s"), Column("seq"), Column("mode")]
    cols += [Column(f"y.{n}", units.get(n, "")) for n in outputs]
    cols += [Column(f"ysp.{n}", units.get(n, "")) for n in outputs]
    cols += [Column(f"u.{n}", units.get(n, "")) for n in inputs]
    cols += [Column(f"e.{n}", units.get(n, "")) for n in outputs]
    cols += [Column(f"quality.{n}") for n in outputs]
    return cols


def telemetry_row(
    record: Mapping[str, Any], outputs: Sequence[str], inputs: Sequence[str]
) -> list[Any]:
    """One row of :func:`telemetry_columns` from a telemetry record (missing: empty)."""
    y, ysp, u, e, q = (
        record.get(k) or {} for k in ("y", "ysp", "u", "prediction_error", "quality")
    )
    return (
        [record.get("time"), record.get("seq"), record.get("mode")]
        + [y.get(n) for n in outputs]
        + [ysp.get(n) for n in outputs]
        + [u.get(n) for n in inputs]
        + [e.get(n) for n in outputs]
        + [q.get(n, "") for n in outputs]
    )


class DataFileWriter:
    """Append rows to a data file as they come (a recording that may be cut off).

    The format line, the metadata and the header are written when the file is opened;
    each :meth:`append` writes one row and the file is flushed every ``flush_every`` rows
    and on :meth:`close`. A file cut off mid-recording is still a valid data file up to
    its last complete row.

    Parameters
    ----------
    path : str, Path or TextIO
        A file to create, or an open text stream (e.g. stdout: ``tail --csv``), which
        :meth:`close` flushes but leaves open.
    columns : list of Column
    meta : Mapping[str, str], optional
    flush_every : int
    """

    def __init__(
        self,
        path: str | Path | TextIO,
        columns: list[Column],
        meta: Mapping[str, str] | None = None,
        *,
        flush_every: int = 50,
    ) -> None:
        head = io.StringIO()
        write_datafile(head, DataFile(columns, [], dict(meta or {})))
        self.columns = columns
        self._flags = [c.text for c in columns]
        self._flush_every = max(1, flush_every)
        self._owned = isinstance(path, str | Path)
        if isinstance(path, str | Path):
            self.path: Path | None = Path(path)
            self._file: TextIO = self.path.open("w", encoding="utf-8", newline="")
        else:
            self.path = None
            self._file = path
        self._file.write(head.getvalue())
        self._file.flush()
        self._writer = csv.writer(self._file, lineterminator="\n")
        self.rows = 0

    def append(self, row: Sequence[Any]) -> None:
        """Write one row (values in column order)."""
        self._writer.writerow([_cell(v, t) for v, t in zip(row, self._flags, strict=True)])
        self.rows += 1
        if self.rows % self._flush_every == 0:
            self._file.flush()

    def close(self) -> None:
        """Flush and close (idempotent; a stream is only flushed)."""
        if not self._file.closed:
            self._file.flush()
            if self._owned:
                self._file.close()

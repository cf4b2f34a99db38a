"""A data file as identification data: the loop's signals, checked to identify a model.

:func:`identification_data` takes the loop's outputs and inputs out of a
:class:`~apc_gateway.datafile.DataFile` and refuses data that cannot identify the model,
naming why: a missing signal, another period, too few rows, a gap in time or ``seq``, a
bad quality or a missing value, or an input that does not move.

A gateway on a loaded host can miss a cycle (a slot skipped, nothing read or written):
the time column then jumps by two periods while ``seq`` goes on by one. With
``fill_gaps = k`` such gaps of up to ``k`` missed periods are filled: the inputs held (the
plant kept the last written value: nothing was written in a missed slot) and the outputs
interpolated linearly. A ``seq`` jump (records lost on the way) is never filled: what the
gateway wrote then is unknown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from apc_gateway.config.models import LoopConfig
from apc_gateway.datafile import DataFile

__all__ = ["IdentData", "IdentificationError", "identification_data", "min_samples"]


class IdentificationError(ValueError):
    """The data cannot identify the model (the message says why)."""


@dataclass(frozen=True)
class IdentData:
    """Identification data of one loop.

    Attributes
    ----------
    y : ndarray, shape (N, r)
        Outputs, their units.
    u : ndarray, shape (N, s)
        Inputs the plant received, their units (``u[k]`` acts on ``y[k + 1]``).
    outputs, inputs : tuple of str
    period_s : float
    first_row : int
        Index of the first used row in the file.
    filled : tuple of (int, int)
        Missed cycles filled in: ``(row, periods)``, the data row (from 1) after which
        ``periods`` samples were interpolated.
    """

    y: np.ndarray
    u: np.ndarray
    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    period_s: float
    first_row: int
    filled: tuple[tuple[int, int], ...] = ()

    @property
    def samples(self) -> int:
        """Rows used."""
        return int(self.y.shape[0])


def min_samples(r: int, s: int, n: int, m: int) -> int:
    """Fewest rows that identify ``r n + s m`` parameters per output and validate them."""
    return max(100, 10 * (r * n + s * m) + max(n, m) + 1)


def identification_data(
    df: DataFile,
    cfg: LoopConfig,
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    orders: tuple[int, int] | None = None,
    fill_gaps: int = 0,
) -> IdentData:
    """The loop's signals from a data file, checked.

    Parameters
    ----------
    df : DataFile
    cfg : LoopConfig
        The loop (its outputs, inputs and period).
    start_s, end_s : float, optional
        Use only the rows from/up to these plant seconds after the first row.
    orders : (int, int), optional
        Largest ``(n, m)`` to be fitted (for the length check; default the loop's).
    fill_gaps : int
        Fill gaps in time of up to this many missed periods (``seq`` without a jump): see
        the module's docstring. 0: refuse every gap.

    Returns
    -------
    IdentData

    Raises
    ------
    IdentificationError
        With what is wrong and where (row numbers count data rows from 1).
    """
    outputs = tuple(o.name for o in cfg.outputs)
    inputs = tuple(i.name for i in cfg.inputs)
    names = {c.name for c in df.columns}
    missing = [f"y.{n}" for n in outputs if f"y.{n}" not in names]
    missing += [f"u.{n}" for n in inputs if f"u.{n}" not in names]
    if missing:
        raise IdentificationError(
            f"the data has no column {', '.join(missing)} (the loop's signals: outputs "
            f"{', '.join(outputs)}, inputs {', '.join(inputs)})"
        )
    units = {c.name: c.unit for c in df.columns}
    for role, signals in (("y", cfg.outputs), ("u", cfg.inputs)):
        for sig in signals:
            got = units[f"{role}.{sig.name}"]
            if got and sig.unit and got != sig.unit:
                raise IdentificationError(
                    f"column {role}.{sig.name} is in {got!r}, the loop's {sig.name} in "
                    f"{sig.unit!r}: record in the loop's units"
                )
    T = cfg.period_s
    period = df.meta.get("period_s")
    if period is not None:
        try:
            p = float(period)
        except ValueError:
            raise IdentificationError(f"period_s: {period!r} is not a number") from None
        if not math.isclose(p, T, rel_tol=1e-6):
            raise IdentificationError(
                f"the data was sampled every {p:g} s, the loop runs every {T:g} s: record at "
                "the loop's period"
            )
    speed = _speed(df)
    t = np.array(df.column("time"), dtype=float)
    if t.size == 0:
        raise IdentificationError("the data file has no rows")
    rel = (t - t[0]) * speed
    keep = np.ones(t.size, dtype=bool)
    if start_s is not None:
        keep &= rel >= start_s - 1e-9
    if end_s is not None:
        keep &= rel <= end_s + 1e-9
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise IdentificationError("no rows between --from and --to")
    lo, hi = int(idx[0]), int(idx[-1]) + 1
    y = np.array([df.column(f"y.{n}")[lo:hi] for n in outputs], dtype=float).T
    u = np.array([df.column(f"u.{n}")[lo:hi] for n in inputs], dtype=float).T
    n, m = orders or (cfg.controller.n, cfg.controller.m)
    need = min_samples(len(outputs), len(inputs), n, m)
    if y.shape[0] < need:
        raise IdentificationError(
            f"too short: {y.shape[0]} rows, need at least {need} to fit and validate "
            f"n = {n}, m = {m} for {len(outputs)} outputs and {len(inputs)} inputs"
        )
    missed = _no_gaps(df, lo, hi, rel, T, fill_gaps)
    _good_quality(df, lo, hi, outputs, y, u, inputs)
    filled: list[tuple[int, int]] = []
    if missed:
        y, u, filled = _fill(y, u, missed, lo)
    for j, name in enumerate(inputs):
        span = float(np.ptp(u[:, j]))
        rng = cfg.inputs[j].range
        moves = int(np.count_nonzero(np.abs(np.diff(u[:, j])) > 1e-9 * (rng[1] - rng[0])))
        if span <= 1e-6 * (rng[1] - rng[0]) or moves < 4:
            raise IdentificationError(
                f"no excitation on input {name}: it "
                + (
                    "is constant"
                    if span <= 1e-6 * (rng[1] - rng[0])
                    else f"moves only {moves} times"
                )
                + f" over rows {lo + 1}..{hi} (a step test moves every input)"
            )
    return IdentData(y, u, outputs, inputs, T, lo, tuple(filled))


def _speed(df: DataFile) -> float:
    text = df.meta.get("speed", "1")
    try:
        speed = float(text)
    except ValueError:
        raise IdentificationError(f"speed: {text!r} is not a number") from None
    if not (math.isfinite(speed) and speed > 0):
        raise IdentificationError(f"speed: {text!r} must be > 0")
    return speed


def _no_gaps(
    df: DataFile, lo: int, hi: int, rel: np.ndarray, T: float, fill_gaps: int = 0
) -> dict[int, int]:
    """Refuse gaps; return the missed cycles to fill (index in the used rows -> count)."""
    names = {c.name for c in df.columns}
    if "seq" in names:
        seq = np.array(df.column("seq")[lo:hi], dtype=float)
        if np.isnan(seq).any():
            k = int(np.flatnonzero(np.isnan(seq))[0]) + lo
            raise IdentificationError(f"gap: row {k + 1} has no seq")
        jumps = np.flatnonzero(np.diff(seq) != 1)
        if jumps.size:
            k = int(jumps[0]) + lo
            raise IdentificationError(
                f"gap: seq jumps from {seq[k - lo]:.0f} to {seq[k - lo + 1]:.0f} between rows "
                f"{k + 1} and {k + 2} ({jumps.size} gaps): identify a part without gaps "
                "(--from/--to)"
            )
    dt = np.diff(rel[lo:hi])
    back = np.flatnonzero(dt <= 0)
    if back.size:
        k = int(back[0]) + lo
        raise IdentificationError(
            f"time does not increase: {df.rows[k][0]!r} s in row {k + 1}, "
            f"{df.rows[k + 1][0]!r} s in row {k + 2} ({back.size} such rows)"
        )
    periods = np.rint(dt / T).astype(int)
    on_grid = np.abs(dt - periods * T) <= 0.45 * T
    bad = np.flatnonzero((dt > 1.9 * T) | (dt <= 0))
    fillable = [
        int(k) for k in bad if on_grid[k] and 2 <= periods[k] <= fill_gaps + 1 and fill_gaps > 0
    ]
    refused = [int(k) for k in bad if int(k) not in set(fillable)]
    if refused:
        k = refused[0] + lo
        short = all(on_grid[j] and 2 <= periods[j] <= 4 for j in bad)
        need = int(periods[bad].max()) - 1
        hint = (
            f"; they are missed cycles: --fill-gaps {need} fills them"
            if short and fill_gaps < need
            else ""
        )
        raise IdentificationError(
            f"gap: {dt[k - lo]:.3g} s between rows {k + 1} and {k + 2} (period {T:g} s; "
            f"{bad.size} gaps): identify a part without gaps (--from/--to){hint}"
        )
    return {k: int(periods[k]) - 1 for k in fillable}


def _fill(
    y: np.ndarray, u: np.ndarray, missed: dict[int, int], lo: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Insert the missed samples: inputs held, outputs interpolated (see the module)."""
    ys, us, filled = [], [], []
    start = 0
    for k in sorted(missed):
        count = missed[k]
        ys.append(y[start : k + 1])
        us.append(u[start : k + 1])
        w = np.arange(1, count + 1)[:, None] / (count + 1)
        ys.append(y[k] + w * (y[k + 1] - y[k]))
        us.append(np.repeat(u[k : k + 1], count, axis=0))
        filled.append((k + lo + 1, count))
        start = k + 1
    ys.append(y[start:])
    us.append(u[start:])
    return np.concatenate(ys), np.concatenate(us), filled


def _good_quality(
    df: DataFile,
    lo: int,
    hi: int,
    outputs: tuple[str, ...],
    y: np.ndarray,
    u: np.ndarray,
    inputs: tuple[str, ...],
) -> None:
    names = {c.name for c in df.columns}
    for i, name in enumerate(outputs):
        col = f"quality.{name}"
        if col in names:
            q = df.column(col)[lo:hi]
            bad = [k for k, v in enumerate(q) if v != "GOOD"]
            if bad:
                k = bad[0] + lo
                raise IdentificationError(
                    f"bad quality: {name} is {q[bad[0]] or 'empty'} in row {k + 1} "
                    f"({len(bad)} rows): identify a part where every output is GOOD (--from/--to)"
                )
        if not np.isfinite(y[:, i]).all():
            k = int(np.flatnonzero(~np.isfinite(y[:, i]))[0]) + lo
            raise IdentificationError(f"bad quality: {name} has no value in row {k + 1}")
    for j, name in enumerate(inputs):
        if not np.isfinite(u[:, j]).all():
            k = int(np.flatnonzero(~np.isfinite(u[:, j]))[0]) + lo
            raise IdentificationError(f"bad quality: input {name} has no value in row {k + 1}")

"""Atomic persistence of a controller's state (write temp, fsync, rename, fsync dir).

The file is JSON: a header with a format version, the loop name, the model structure and
a SHA-256 of the payload, then the payload (arrays as nested lists). A missing file is a
normal cold start (:class:`FileNotFoundError`); anything else that cannot be used (a
directory, a FIFO, truncated, corrupt, of another loop, NaN or ``Infinity``, nested or
sized beyond reason, arrays of strings) is one :class:`StateFileError` saying why, never
an ``OverflowError`` or ``RecursionError``. A crash during :func:`save_state` leaves the
previous file and a ``.<name>.*.tmp`` that :func:`remove_stale_temp_files` removes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import stat
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FORMAT",
    "MAX_STATE_BYTES",
    "StateFileError",
    "load_state",
    "remove_stale_temp_files",
    "save_state",
]

FORMAT = "apc-gateway/state/1"

MAX_STATE_BYTES = 128 << 20
"""Largest state file read: the covariance of 64 outputs and inputs of order 10 is ~40 MB."""

_MAX_DEPTH = 16
_DTYPES = ("float64", "float32", "int64", "int32", "bool")


class StateFileError(ValueError):
    """A state file cannot be used or written (the message says why)."""


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_jsonable(v) for v in obj]
    return obj


def _array(obj: dict, where: str) -> np.ndarray:
    dtype = obj.get("dtype", "float64")
    if dtype not in _DTYPES:
        raise StateFileError(f"{where}: array of dtype {str(dtype)[:40]!r}")
    try:
        arr = np.array(obj["__ndarray__"], dtype=dtype)
    except (TypeError, ValueError, OverflowError) as exc:
        raise StateFileError(f"{where}: not an array of numbers ({str(exc)[:80]})") from None
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise StateFileError(f"{where}: holds NaN or infinite values")
    return arr


def _from_jsonable(obj: Any, where: str = "payload", depth: int = 0) -> Any:
    if depth > _MAX_DEPTH:
        raise StateFileError(f"{where}: nested more than {_MAX_DEPTH} levels deep")
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            return _array(obj, where)
        return {k: _from_jsonable(v, f"{where}.{k}", depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_jsonable(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(obj)]
    return obj


def _depth_ok(text: str) -> bool:
    """Whether the JSON text nests at most ``_MAX_DEPTH + 4`` levels (before parsing it)."""
    depth = worst = 0
    for m in re.finditer(r'"(?:[^"\\]|\\.)*"|[\[{]|[\]}]', text):
        tok = m.group()
        if tok in "[{":
            depth += 1
            worst = max(worst, depth)
            if worst > _MAX_DEPTH + 4:
                return False
        elif tok in "]}":
            depth -= 1
    return True


def _refuse_constant(name: str) -> float:
    raise StateFileError(f"holds {name}")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise StateFileError(f"holds the number {text[:40]}, beyond a float")
    return value


def _parse(text: str, what: str) -> Any:
    if not _depth_ok(text):
        raise StateFileError(f"{what} is nested more than {_MAX_DEPTH} levels deep")
    try:
        return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        raise StateFileError(f"truncated or corrupt ({exc.msg} at byte {exc.pos})") from None
    except StateFileError as exc:
        raise StateFileError(f"{what} {exc}") from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of 5000 digits
        raise StateFileError(f"{what} cannot be read ({str(exc)[:80]})") from None


def save_state(path: Path, loop: str, state: Mapping[str, Any]) -> None:
    """Write ``state`` atomically to ``path`` (mode 0600).

    The previous file stays intact until the new one is complete and on disk; whatever
    fails, no temporary file is left behind (except after a crash of the process).

    Parameters
    ----------
    path : Path
        Destination; its directory must exist.
    loop : str
        Loop name, checked on load.
    state : Mapping
        JSON-able mapping with numpy arrays allowed (e.g. ``MimoApc.state()``).

    Raises
    ------
    StateFileError
        The state holds NaN, infinity or a value JSON cannot hold (nothing is written).
    OSError
        The file cannot be written (the previous one is kept).
    """
    try:
        payload = json.dumps(_to_jsonable(state), separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError, RecursionError) as exc:
        raise StateFileError(f"{path}: state not saved: {str(exc)[:120]}") from None
    digest = hashlib.sha256(payload.encode()).hexdigest()
    doc = json.dumps({"format": FORMAT, "loop": loop, "sha256": digest, "payload": payload})
    directory = path.parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(doc)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _read(path: Path) -> str:
    """The text of a regular file of at most :data:`MAX_STATE_BYTES` (never blocks on a FIFO)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise
    except IsADirectoryError:
        raise StateFileError(f"{path}: is a directory, not a state file") from None
    except OSError as exc:
        raise StateFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise StateFileError(f"{path}: is a directory, not a state file")
        if not stat.S_ISREG(info.st_mode):
            raise StateFileError(f"{path}: not a regular file")
        if info.st_size > MAX_STATE_BYTES:
            raise StateFileError(f"{path}: {info.st_size} bytes, more than a state can be")
        with os.fdopen(fd, "rb") as fh:
            fd = -1
            data = fh.read(MAX_STATE_BYTES + 1)
    except OSError as exc:
        raise StateFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    finally:
        if fd >= 0:
            os.close(fd)
    if len(data) > MAX_STATE_BYTES:
        raise StateFileError(f"{path}: more than {MAX_STATE_BYTES} bytes, more than a state can be")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise StateFileError(f"{path}: not a text file ({exc.reason})") from None


def load_state(path: Path, loop: str) -> dict[str, Any]:
    """Read a state written by :func:`save_state`.

    Raises
    ------
    FileNotFoundError
        No file (a normal cold start).
    StateFileError
        For every other reason the file cannot be used; the message says which.
    """
    text = _read(path)
    try:
        doc = _parse(text, "the file")
    except StateFileError as exc:
        raise StateFileError(f"{path}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StateFileError(f"{path}: not an {FORMAT} file")
    if doc.get("loop") != loop:
        raise StateFileError(f"{path}: state of loop {str(doc.get('loop'))[:60]!r}, not {loop!r}")
    payload = doc.get("payload")
    if not isinstance(payload, str):
        raise StateFileError(f"{path}: no payload")
    if hashlib.sha256(payload.encode("utf-8", "surrogatepass")).hexdigest() != doc.get("sha256"):
        raise StateFileError(f"{path}: checksum mismatch (the file was altered or damaged)")
    try:
        state = _from_jsonable(_parse(payload, "the payload"))
    except StateFileError as exc:
        raise StateFileError(f"{path}: {exc}") from None
    if not isinstance(state, dict):
        raise StateFileError(f"{path}: the payload is not a mapping")
    return state


def remove_stale_temp_files(path: Path) -> list[Path]:
    """Remove the ``.<name>.*.tmp`` files that crashed saves of ``path`` left behind.

    Call it before the first save of a run (never while a save of the same file runs).

    Parameters
    ----------
    path : Path
        The state file.

    Returns
    -------
    list of Path
        The files removed (none when the directory does not exist or holds none).
    """
    pattern = re.compile(rf"^\.{re.escape(path.name)}\.[A-Za-z0-9_]+\.tmp$")
    removed: list[Path] = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    for entry in entries:
        if not pattern.match(entry.name):
            continue
        with contextlib.suppress(OSError):
            if entry.is_file(follow_symlinks=False) or entry.is_symlink():
                os.unlink(entry.path)
                removed.append(Path(entry.path))
    return sorted(removed)

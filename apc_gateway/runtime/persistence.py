"""Atomic persistence of a controller's state (write temp, fsync, rename, fsync dir).

The file is JSON: a header with a format version, the loop name, the model structure and
a SHA-256 of the payload, then the payload (arrays as nested lists). A missing, truncated,
corrupt or mismatched file is never fatal: :func:`load_state` says why in one line and the
loop starts cold.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FORMAT", "StateFileError", "load_state", "remove_stale_temp_files", "save_state"]

FORMAT = "apc-gateway/state/1"


class StateFileError(ValueError):
    """A state file cannot be used (the message says why)."""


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


def _from_jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        if "__ndarray__" in obj:
            return np.array(obj["__ndarray__"], dtype=obj.get("dtype", "float64"))
        return {k: _from_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_jsonable(v) for v in obj]
    return obj


def save_state(path: Path, loop: str, state: Mapping[str, Any]) -> None:
    """Write ``state`` atomically to ``path`` (mode 0600).

    Parameters
    ----------
    path : Path
        Destination; its directory must exist.
    loop : str
        Loop name, checked on load.
    state : Mapping
        JSON-able mapping with numpy arrays allowed (e.g. ``MimoApc.state()``).
    """
    payload = json.dumps(_to_jsonable(state), separators=(",", ":"), allow_nan=False)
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


def load_state(path: Path, loop: str) -> dict[str, Any]:
    """Read a state written by :func:`save_state`.

    Raises
    ------
    FileNotFoundError
        No file (a normal cold start).
    StateFileError
        Truncated, corrupt, of another format or of another loop.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise StateFileError(f"{path}: not a text file ({exc.reason})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise StateFileError(
            f"{path}: truncated or corrupt ({exc.msg} at byte {exc.pos})"
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StateFileError(f"{path}: not an {FORMAT} file")
    if doc.get("loop") != loop:
        raise StateFileError(f"{path}: state of loop {doc.get('loop')!r}, not {loop!r}")
    payload = doc.get("payload")
    if not isinstance(payload, str):
        raise StateFileError(f"{path}: no payload")
    if hashlib.sha256(payload.encode()).hexdigest() != doc.get("sha256"):
        raise StateFileError(f"{path}: checksum mismatch (the file was altered or damaged)")
    return _from_jsonable(json.loads(payload))


def remove_stale_temp_files(path: Path) -> list[Path]:
    """Delete the temporary files that interrupted saves of ``path`` left behind.

    Parameters
    ----------
    path : Path
        The state file (its temporaries are ``.<name>.*.tmp`` in the same directory).

    Returns
    -------
    list of Path
        The files removed.
    """
    removed = []
    try:
        candidates = list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))
    except OSError:
        return removed
    for tmp in candidates:
        try:
            tmp.unlink()
        except OSError:
            continue
        removed.append(tmp)
    return removed

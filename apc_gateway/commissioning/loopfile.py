"""The one writer of loop files: put a ``[controller.prior]`` into one, keep the rest as is.

:func:`updated_loop_text` edits the file's text through tomlkit, which keeps comments,
layout and key order: only the ``A`` and ``B`` values (and ``n``/``m`` when the orders
change) differ afterwards; every other byte of the file is the same. A file without a
prior gets the block inserted at the end of its ``[controller]`` table.
:func:`write_loop_text` replaces the file atomically (same directory, same mode).
"""

from __future__ import annotations

import math
import os
import re
import tempfile
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import tomlkit
from tomlkit.exceptions import TOMLKitError
from tomlkit.items import InlineTable

__all__ = ["LoopFileError", "format_prior", "updated_loop_text", "write_loop_text"]


class LoopFileError(ValueError):
    """The loop file cannot be edited (not TOML, no [controller] table, ...)."""


def _number(x: float) -> str:
    if not math.isfinite(x):
        raise LoopFileError(f"refusing to write a non-finite coefficient ({x!r})")
    text = f"{x:.6g}"
    if "e" in text or "E" in text:
        text = f"{x:.6e}"
    if "." not in text and "e" not in text:
        text += ".0"
    return text


def _matrices(arr: np.ndarray) -> str:
    """A stack of matrices ``(k, r, c)`` as a TOML array, one matrix per line."""
    lines = []
    for mat in arr:
        rows = ", ".join("[" + ", ".join(_number(float(x)) for x in row) + "]" for row in mat)
        lines.append(f"  [{rows}],")
    return "[\n" + "\n".join(lines) + "\n]"


def format_prior(A: np.ndarray, B: np.ndarray, comment: Sequence[str] = ()) -> str:
    """The ``[controller.prior]`` block as TOML text (what ``identify`` prints).

    Parameters
    ----------
    A : ndarray, shape (n, r, r)
    B : ndarray, shape (m, r, s)
    comment : sequence of str
        Comment lines put above the table.

    Raises
    ------
    LoopFileError
        A coefficient is not finite.
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise LoopFileError("refusing to write a prior with non-finite coefficients")
    head = "".join(f"# {line}\n" for line in comment)
    return f"{head}[controller.prior]\nA = {_matrices(A)}\nB = {_matrices(B)}\n"


def updated_loop_text(
    text: str,
    A: np.ndarray,
    B: np.ndarray,
    *,
    n: int | None = None,
    m: int | None = None,
    comment: Sequence[str] = (),
) -> str:
    """The loop file's text with the prior ``A``, ``B`` (and orders ``n``, ``m``).

    Parameters
    ----------
    text : str
        The loop file as it is.
    A, B : ndarray
        Shapes ``(n, r, r)`` and ``(m, r, s)``.
    n, m : int, optional
        New orders (the ``[controller]`` keys are changed only when they differ).
    comment : sequence of str
        Comment lines above a block that is inserted; an existing block keeps the
        comments around it and gets them as the inline comment of ``A``.

    Returns
    -------
    str

    Raises
    ------
    LoopFileError
        The text is not TOML, has no ``[controller]`` table, or a value is not finite.
    """
    block = format_prior(A, B, comment)
    try:
        doc = tomlkit.parse(text)
        values = tomlkit.parse(f"A = {_matrices(np.asarray(A))}\nB = {_matrices(np.asarray(B))}\n")
    except TOMLKitError as exc:
        raise LoopFileError(f"not valid TOML: {exc}") from None
    ctrl = doc.get("controller")
    if not isinstance(ctrl, dict):
        raise LoopFileError("no [controller] table")
    for key, value in (("n", n), ("m", m)):
        if value is not None and ctrl.get(key) != value:
            ctrl[key] = value
    prior = ctrl.get("prior")
    if isinstance(prior, InlineTable):  # prior = { A = ..., B = ... }: one line
        prior["A"] = tomlkit.item(values["A"].unwrap())
        prior["B"] = tomlkit.item(values["B"].unwrap())
        out = tomlkit.dumps(doc)
    elif isinstance(prior, dict):
        prior["A"] = values["A"]
        prior["B"] = values["B"]
        if comment:  # the comments above the table are the user's; say where A came from
            prior["A"].comment(" ".join(comment))
        out = tomlkit.dumps(doc)
    else:
        out = _insert_block(tomlkit.dumps(doc), block)
    try:
        check = tomllib.loads(out)["controller"]["prior"]
    except (tomllib.TOMLDecodeError, KeyError, TypeError) as exc:
        raise LoopFileError(f"the edited file would not read back: {exc}") from None
    for key, want in (("A", A), ("B", B)):
        got = np.asarray(check[key], dtype=float)
        if got.shape != np.shape(want) or not np.allclose(got, want, rtol=1e-5, atol=1e-12):
            raise LoopFileError(f"the written prior's {key} does not read back as the fitted one")
    return out


_CONTROLLER = re.compile(r"^\[\s*controller\s*\]\s*(#.*)?$")
_HEADER = re.compile(r"^\s*\[")


def _insert_block(text: str, block: str) -> str:
    """Insert ``block`` at the end of the ``[controller]`` table (before the next header)."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if _CONTROLLER.match(ln)), None)
    if start is None:
        raise LoopFileError("no [controller] table header to put the prior after")
    end = next((i for i in range(start + 1, len(lines)) if _HEADER.match(lines[i])), len(lines))
    # comments and blank lines right above the next header belong to it
    while end > start + 1 and (
        not lines[end - 1].strip() or lines[end - 1].lstrip().startswith("#")
    ):
        end -= 1
    before = "".join(lines[:end])
    if not before.endswith("\n"):
        before += "\n"
    rest = "".join(lines[end:])
    gap = "\n" if rest and not rest.startswith(("\n", "\r\n")) else ""
    return before + "\n" + block + gap + rest


def write_loop_text(path: Path, text: str) -> None:
    """Replace the file with ``text`` atomically (same directory and mode).

    Raises
    ------
    OSError
    """
    mode = path.stat().st_mode & 0o7777
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise

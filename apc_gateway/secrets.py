"""Reading the secrets a loop file names (private keys, passwords), safely.

A loop file never contains a secret itself; it names where one lives with a
:class:`~apc_gateway.config.models.SecretRef`: an environment variable
(``{ env = "APC_OPCUA_PASSWORD" }``, e.g. from systemd's ``EnvironmentFile=`` or a
container secret) or a file (``{ file = "pki/client-key.pem" }``, e.g. a systemd
credential). Relative file paths are resolved against the loop file's directory.

A secret file must not be accessible to the group or to others (mode ``0600`` or
stricter, as ``ssh`` demands of private keys): a readable key is a leaked key, a writable
one can be swapped. Such a file is refused with :class:`SecretPermissionError` and a
message that says how to fix it, before anything is connected.

:func:`check_secrets` reads every secret of a loop file and returns the problems, so the
service can refuse to start with clear messages instead of failing on first connect.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from apc_gateway.config.models import LoopConfig, SecretRef

__all__ = [
    "SecretError",
    "SecretNotFoundError",
    "SecretPermissionError",
    "check_secrets",
    "read_secret",
    "read_secret_bytes",
    "secret_path",
]

#: Largest secret read (bytes): a key or a password, never a data file.
_MAX_SECRET_BYTES = 1 << 20


class SecretError(ValueError):
    """A secret cannot be used (missing, empty, unreadable, badly protected).

    Attributes
    ----------
    what : str
        What the secret is for (e.g. ``"OPC UA private key"``).
    """

    def __init__(self, message: str, *, what: str = "secret") -> None:
        super().__init__(message)
        self.what = what


class SecretNotFoundError(SecretError, FileNotFoundError):
    """A secret file does not exist (or an environment variable is not set)."""


class SecretPermissionError(SecretError, PermissionError):
    """A secret file is accessible to its group or to others, or cannot be read."""


def secret_path(ref: SecretRef, base_dir: Path) -> Path | None:
    """The file a secret lives in (relative paths against ``base_dir``), or None for env.

    Parameters
    ----------
    ref : SecretRef
    base_dir : Path
        The loop file's directory.

    Returns
    -------
    Path or None
    """
    if ref.file is None:
        return None
    path = Path(ref.file).expanduser()
    return path if path.is_absolute() else Path(base_dir) / path


def read_secret_bytes(ref: SecretRef, *, base_dir: Path, what: str = "secret") -> bytes:
    """The raw content of a secret (e.g. a PEM or DER private key).

    Parameters
    ----------
    ref : SecretRef
        ``file`` or ``env``.
    base_dir : Path
        Directory relative ``file`` paths are resolved against (the loop file's).
    what : str
        What the secret is for, for the messages (e.g. ``"OPC UA private key"``).

    Returns
    -------
    bytes
        File content unchanged, or the variable's value encoded as UTF-8.

    Raises
    ------
    SecretNotFoundError
        The variable is not set, or the file does not exist.
    SecretPermissionError
        The file is accessible to the group or others (any of the bits ``0o077``), or
        cannot be read by this process.
    SecretError
        The secret is empty, not a regular file, or larger than 1 MiB.
    """
    if ref.env is not None:
        value = os.environ.get(ref.env)
        if value is None:
            raise SecretNotFoundError(
                f"environment variable {ref.env} is not set (it should hold the {what})",
                what=what,
            )
        if not value:
            raise SecretError(
                f"environment variable {ref.env} is empty (it should hold the {what})",
                what=what,
            )
        return value.encode("utf-8")
    path = secret_path(ref, base_dir)
    assert path is not None  # SecretRef has exactly one of file / env
    return _read_file(path, what)


def read_secret(ref: SecretRef, *, base_dir: Path, what: str = "secret") -> str:
    """A text secret (e.g. a password), without the file's final line break.

    One trailing line break (LF or CR LF) is removed, as ``echo pw > file`` writes one;
    anything else (inner or leading white space) is part of the secret.

    Parameters
    ----------
    ref : SecretRef
    base_dir : Path
        Directory relative ``file`` paths are resolved against (the loop file's).
    what : str
        What the secret is for, for the messages.

    Returns
    -------
    str

    Raises
    ------
    SecretNotFoundError, SecretPermissionError, SecretError
        As for :func:`read_secret_bytes`; also when the content is not UTF-8 or is only
        a line break.
    """
    raw = read_secret_bytes(ref, base_dir=base_dir, what=what)
    where = f"environment variable {ref.env}" if ref.env else str(secret_path(ref, base_dir))
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SecretError(f"{where}: not UTF-8 text (the {what})", what=what) from None
    if text.endswith("\r\n"):
        text = text[:-2]
    elif text.endswith("\n"):
        text = text[:-1]
    if not text:
        raise SecretError(f"{where}: empty (it should hold the {what})", what=what)
    return text


def _read_file(path: Path, what: str) -> bytes:
    # Open first and check the descriptor: what is checked is what is read.
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SecretNotFoundError(f"{path}: no such file (the {what})", what=what) from None
    except PermissionError:
        raise SecretPermissionError(
            f"{path}: cannot be read by this user (uid {os.getuid()}) (the {what})", what=what
        ) from None
    except OSError as exc:
        raise SecretError(f"{path}: cannot open: {exc.strerror} (the {what})", what=what) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SecretError(f"{path}: not a regular file (the {what})", what=what)
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            if mode & 0o044:
                problem = "readable by group or others"
            elif mode & 0o022:
                problem = "writable by group or others"
            else:
                problem = "accessible by group or others"
            raise SecretPermissionError(
                f"{path}: {problem} (mode {mode:04o}); run: chmod 600 {path}", what=what
            )
        if st.st_size > _MAX_SECRET_BYTES:
            raise SecretError(
                f"{path}: {st.st_size} bytes, too large for a secret (the {what})", what=what
            )
        chunks: list[bytes] = []
        while chunk := os.read(fd, 65536):
            chunks.append(chunk)
            if sum(map(len, chunks)) > _MAX_SECRET_BYTES:
                raise SecretError(f"{path}: too large for a secret (the {what})", what=what)
    except OSError as exc:
        if isinstance(exc, SecretError):
            raise
        raise SecretError(f"{path}: cannot read: {exc.strerror} (the {what})", what=what) from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if not data:
        raise SecretError(f"{path}: empty (it should hold the {what})", what=what)
    return data


def check_secrets(cfg: LoopConfig, base_dir: Path) -> list[str]:
    """Read every secret a loop file names; return the problems (empty: all usable).

    Nothing is connected and nothing is kept: each secret is read once and dropped.

    Parameters
    ----------
    cfg : LoopConfig
    base_dir : Path
        The loop file's directory (relative secret files are resolved against it).

    Returns
    -------
    list of str
        One message per unusable secret, naming the key in the loop file, e.g.
        ``"plant.security.password: environment variable APC_OPCUA_PASSWORD is not set
        (it should hold the OPC UA password)"``.
    """
    problems: list[str] = []
    security = getattr(cfg.plant, "security", None)
    if security is None:
        return problems
    checks: list[tuple[str, SecretRef, str, bool]] = [
        ("plant.security.private_key", security.private_key, "OPC UA private key", False)
    ]
    if security.password is not None:
        checks.append(("plant.security.password", security.password, "OPC UA password", True))
    for where, ref, what, text in checks:
        try:
            if text:
                read_secret(ref, base_dir=base_dir, what=what)
            else:
                read_secret_bytes(ref, base_dir=base_dir, what=what)
        except SecretError as exc:
            problems.append(f"{where}: {exc}")
    return problems

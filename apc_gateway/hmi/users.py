"""The HMI's users file: names, roles and argon2 password hashes (JSON, mode 0600).

The file (``apc-gateway hmi-user add NAME --role ROLE`` writes it)::

    {"schema": "apc-gateway/hmi-users/1",
     "users": {"ann": {"role": "operator", "hash": "$argon2id$v=19$m=65536,t=3,p=4$..."}}}

Roles, each with the rights of the ones before it (:data:`ROLES`):

* ``viewer``: sees the overview, the faceplates, the events and the audit log;
* ``operator``: also changes modes, setpoints and operator (CV) limits, acknowledges
  alarms and latched measurements;
* ``engineer``: also resets the estimator's covariance.

Passwords are hashed with argon2id (:mod:`argon2`, argon2-cffi's defaults); the file never
holds a password. :class:`UserStore` re-reads the file when its modification time changes,
so a user added, removed or given another role counts from the next request on, without a
restart.
"""

from __future__ import annotations

import json
import logging
import os
import re
import stat
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import argon2
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

__all__ = [
    "MIN_PASSWORD_LENGTH",
    "ROLES",
    "USERS_SCHEMA",
    "User",
    "UserStore",
    "UsersFileError",
    "check_name",
    "check_role",
    "has_role",
    "hash_password",
    "remove_user",
    "write_user",
]

_log = logging.getLogger(__name__)

USERS_SCHEMA: Final = "apc-gateway/hmi-users/1"
"""Value of the file's ``schema`` field."""

ROLES: Final = ("viewer", "operator", "engineer")
"""The roles, from the least to the most rights."""

MIN_PASSWORD_LENGTH: Final = 8
"""Shortest password ``hmi-user add`` accepts."""

_NAME_RE: Final = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,31}$")
_hasher = argon2.PasswordHasher()
# a hash to verify against when the user does not exist: the same work either way, so the
# time of a refusal does not tell whether the name exists
_DUMMY_HASH: Final = _hasher.hash("apc-gateway: no such user")


class UsersFileError(ValueError):
    """The users file, a name, a role or a password is unusable (the message says why)."""


@dataclass(frozen=True)
class User:
    """One user of the HMI.

    Attributes
    ----------
    name : str
    role : {"viewer", "operator", "engineer"}
    """

    name: str
    role: str


def has_role(role: str, needed: str) -> bool:
    """Whether `role` has the rights of `needed` (engineer > operator > viewer)."""
    return role in ROLES and ROLES.index(role) >= ROLES.index(needed)


def check_name(name: str) -> str:
    """Return `name` if it is a valid user name, else raise :class:`UsersFileError`."""
    if not isinstance(name, str) or _NAME_RE.fullmatch(name) is None:
        raise UsersFileError(
            f"invalid user name {name!r}: 1 to 32 letters, digits, '_', '.' or '-', "
            "starting with a letter or digit"
        )
    return name


def check_role(role: str) -> str:
    """Return `role` if it is one of :data:`ROLES`, else raise :class:`UsersFileError`."""
    if role not in ROLES:
        raise UsersFileError(f"unknown role {role!r} (roles: {', '.join(ROLES)})")
    return role


def hash_password(password: str) -> str:
    """The argon2id hash of `password` (at least :data:`MIN_PASSWORD_LENGTH` characters)."""
    if len(password) < MIN_PASSWORD_LENGTH:
        raise UsersFileError(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    return _hasher.hash(password)


def _parse(text: str, where: str) -> dict[str, dict[str, str]]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsersFileError(f"{where}: not JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("schema") != USERS_SCHEMA:
        raise UsersFileError(f"{where}: not a users file (expected schema {USERS_SCHEMA!r})")
    users = doc.get("users")
    if not isinstance(users, dict):
        raise UsersFileError(f"{where}: 'users' must be an object")
    out: dict[str, dict[str, str]] = {}
    for name, entry in users.items():
        try:
            check_name(name)
            if not isinstance(entry, dict) or set(entry) != {"role", "hash"}:
                raise UsersFileError(f"user {name!r}: expected exactly 'role' and 'hash'")
            check_role(entry["role"])
            if not (isinstance(entry["hash"], str) and entry["hash"].startswith("$argon2")):
                raise UsersFileError(f"user {name!r}: 'hash' is not an argon2 hash")
        except UsersFileError as exc:
            raise UsersFileError(f"{where}: {exc}") from None
        out[name] = {"role": entry["role"], "hash": entry["hash"]}
    return out


def _forbidden_bits(path: Path) -> int:
    """Permission bits a users file must not have.

    Group and others, except that a systemd credential (``LoadCredential=``, in
    ``$CREDENTIALS_DIRECTORY``: read-only, mode 0440, its group the service's own) may be
    group-readable.
    """
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if creds:
        try:
            inside = Path(path).resolve().is_relative_to(Path(creds).resolve())
        except OSError:
            inside = False
        if inside:
            return stat.S_IRWXO | stat.S_IWGRP | stat.S_IXGRP
    return stat.S_IRWXG | stat.S_IRWXO


def _read(path: Path) -> dict[str, dict[str, str]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UsersFileError(
            f"{path}: no such users file (create it: apc-gateway hmi-user add NAME --role ROLE "
            f"--users {path})"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsersFileError(f"{path}: cannot read it: {exc}") from None
    return _parse(text, str(path))


def _write(path: Path, users: dict[str, dict[str, str]]) -> None:
    doc = {"schema": USERS_SCHEMA, "users": dict(sorted(users.items()))}
    text = json.dumps(doc, indent=2) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_user(path: Path, name: str, role: str, password: str) -> bool:
    """Add or replace one user in the users file (created, mode 0600); True if new.

    Raises
    ------
    UsersFileError
        A bad name, role or password, or an unusable file.
    OSError
        If the file cannot be written.
    """
    check_name(name)
    check_role(role)
    digest = hash_password(password)
    users = _read(path) if path.exists() else {}
    new = name not in users
    users[name] = {"role": role, "hash": digest}
    _write(path, users)
    return new


def remove_user(path: Path, name: str) -> None:
    """Remove one user from the users file.

    Raises
    ------
    UsersFileError
        If there is no such user or the file is unusable.
    """
    users = _read(path)
    if name not in users:
        raise UsersFileError(f"{path}: no user {name!r}")
    del users[name]
    _write(path, users)


class UserStore:
    """The users file, re-read when it changes; verifies passwords.

    Parameters
    ----------
    path : Path

    Raises
    ------
    UsersFileError
        If the file is missing, unreadable, malformed or readable by others.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._users: dict[str, dict[str, str]] = {}
        self._stamp: tuple[int, int] | None = None
        self._load(first=True)

    def _load(self, *, first: bool = False) -> None:
        try:
            st = self.path.stat()
        except OSError as exc:
            if first:
                _read(self.path)  # the message for a missing file
                raise UsersFileError(f"{self.path}: {exc.strerror or exc}") from None
            _log.error("users file %s: %s; keeping the users read before", self.path, exc)
            return
        stamp = (st.st_mtime_ns, st.st_size)
        if stamp == self._stamp:
            return
        if st.st_mode & _forbidden_bits(self.path):
            message = (
                f"{self.path}: readable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                f"chmod 600 {self.path}"
            )
            if first:
                raise UsersFileError(message)
            _log.error("%s; keeping the users read before", message)
            return
        try:
            users = _read(self.path)
        except UsersFileError as exc:
            if first:
                raise
            _log.error("%s; keeping the users read before", exc)
            return
        self._users, self._stamp = users, stamp
        if not first:
            _log.info("users file %s re-read: %d users", self.path, len(users))

    def __len__(self) -> int:
        return len(self._users)

    def get(self, name: str) -> User | None:
        """The user called `name` as the file says now, or ``None``."""
        with self._lock:
            self._load()
            entry = self._users.get(name)
        return None if entry is None else User(name, entry["role"])

    def verify(self, name: str, password: str) -> User | None:
        """The user if `password` is theirs, else ``None`` (same work for unknown names).

        Takes tens of milliseconds (argon2): call it in a thread from asyncio.
        """
        with self._lock:
            self._load()
            entry = self._users.get(name)
        digest = entry["hash"] if entry is not None else _DUMMY_HASH
        try:
            _hasher.verify(digest, password)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return None
        return None if entry is None else User(name, entry["role"])

    def describe(self) -> list[dict[str, Any]]:
        """``[{"name", "role"}]`` of every user (no hashes)."""
        with self._lock:
            self._load()
            return [{"name": n, "role": e["role"]} for n, e in sorted(self._users.items())]

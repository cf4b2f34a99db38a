"""The historian's embedded store: one SQLite file in WAL mode (the default)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from .store import SqlStore, StoreError

__all__ = ["SqliteStore"]


class SqliteStore(SqlStore):
    """The store in one SQLite file (WAL journal, ``synchronous=NORMAL``).

    In WAL mode a committed transaction survives a crash of the historian (a power cut
    may lose the last transactions, never corrupt the file); readers (an export, the HMI)
    never block the writer.

    Parameters
    ----------
    path : str or Path
        The database file (created with its parent directory's permissions).

    Raises
    ------
    StoreError
        If the file cannot be opened or is not a historian database.
    """

    engine = "sqlite"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.parent and not self.path.parent.is_dir():
            raise StoreError(f"{self.path}: directory {self.path.parent} does not exist")
        try:
            conn = sqlite3.connect(str(self.path), timeout=10.0, check_same_thread=False)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=NORMAL")
        except sqlite3.Error as exc:
            raise StoreError(f"{self.path}: cannot open the SQLite database: {exc}") from exc
        super().__init__(conn, str(self.path))

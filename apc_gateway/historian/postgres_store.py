"""The historian's fleet store: PostgreSQL through psycopg 3 (extra ``historian``)."""

from __future__ import annotations

from .store import SqlStore, StoreError

__all__ = ["PostgresStore"]


class PostgresStore(SqlStore):
    """The store in a PostgreSQL database (the same schema as SQLite).

    Parameters
    ----------
    dsn : str
        A libpq connection string or URI, e.g.
        ``postgresql://historian@db.example/apc`` (the password from ``PGPASSFILE`` or
        ``PGPASSWORD``, never the command line).

    Raises
    ------
    StoreError
        If psycopg is not installed or the server cannot be reached.
    """

    placeholder = "%s"
    engine = "postgresql"

    def __init__(self, dsn: str) -> None:
        try:
            import psycopg
        except ImportError:
            raise StoreError(
                "PostgreSQL needs psycopg: pip install 'apc-gateway[historian]'"
            ) from None
        where = _redact(dsn)
        try:
            conn = psycopg.connect(dsn, connect_timeout=10)
        except psycopg.Error as exc:
            raise StoreError(f"{where}: cannot connect: {str(exc).strip()}") from exc
        super().__init__(conn, where)


def _redact(dsn: str) -> str:
    """The DSN without a password (for messages)."""
    import re

    text = re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", dsn)
    return re.sub(r"(password\s*=\s*)\S+", r"\1***", text)

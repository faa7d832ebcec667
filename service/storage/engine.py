"""Engines for the two supported databases, chosen by URL.

SQLite (``sqlite:///path/to/file.db``) is a single file in WAL mode, so readers never block
the writer; PostgreSQL (``postgresql+psycopg://...``) serves several replicas. Both run the
same SQL; what differs is set up here:

* SQLite: sqlite3's own transaction handling is switched off and SQLAlchemy emits ``BEGIN``
  itself (the pysqlite recipe in SQLAlchemy's SQLite dialect documentation), so every
  transaction, reads included, really is one. Transactions that will write start with
  ``BEGIN IMMEDIATE``, which takes the database's write lock up front: two writers queue on
  ``busy_timeout`` instead of both reading and then failing to upgrade to a write lock
  ("database is locked").
* PostgreSQL: psycopg 3, ``pool_pre_ping``. Writers lock the study row with
  ``SELECT ... FOR UPDATE`` (see ``sql.py``); readers run in ``REPEATABLE READ`` so that a
  snapshot of a study and its trials is consistent.
"""

from __future__ import annotations

import re
import sqlite3
import time
from pathlib import Path
from typing import Any, Final

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, Connection, make_url
from sqlalchemy.exc import ArgumentError
from sqlalchemy.pool import ConnectionPoolEntry

from gmmbo.service.errors import InvalidInputError

__all__ = [
    "DEFAULT_POOL_TIMEOUT_SECONDS",
    "DEFAULT_SQLITE_BUSY_TIMEOUT_MS",
    "WRITE_TRANSACTION_OPTION",
    "create_storage_engine",
    "is_disk_full",
    "is_sqlite",
    "normalise_database_url",
    "unfixable_by_retrying",
]

#: How long a SQLite writer waits for the write lock before giving up.
DEFAULT_SQLITE_BUSY_TIMEOUT_MS: Final = 5000

#: How long a request waits for a pooled connection when all are in use (SQLAlchemy's
#: default); then it is a 503 ``database_busy``.
DEFAULT_POOL_TIMEOUT_SECONDS: Final = 30.0

#: Execution option that marks a connection's transactions as writes (SQLite: IMMEDIATE).
WRITE_TRANSACTION_OPTION: Final = "gmmbo_write_transaction"

_POSTGRES_DRIVER: Final = "postgresql+psycopg"
_POSTGRES_ALIASES: Final = frozenset({"postgresql", "postgres", "postgresql+psycopg"})
_SQLITE_ALIASES: Final = frozenset({"sqlite", "sqlite+pysqlite"})


def normalise_database_url(url: str | URL) -> URL:
    """Parse a database URL and pin the driver gmmbo uses for it.

    ``postgresql://`` and ``postgres://`` become ``postgresql+psycopg://`` (psycopg 3 rather
    than SQLAlchemy's default psycopg2); ``sqlite://`` stays the standard library's driver.

    Args:
        url: A URL such as ``sqlite:///./gmmbo.db`` or ``postgresql://user@host/db``.

    Returns:
        The parsed URL with its driver pinned.

    Raises:
        InvalidInputError: The URL does not parse, names another database, or names an
            in-memory SQLite database (each connection would see its own empty database).
    """
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise InvalidInputError(
            f"database_url: cannot parse {str(url)!r} as a database URL", field="database_url"
        ) from exc
    if parsed.drivername in _POSTGRES_ALIASES:
        return parsed.set(drivername=_POSTGRES_DRIVER)
    if parsed.drivername in _SQLITE_ALIASES:
        if parsed.database in (None, "", ":memory:") or parsed.query.get("mode") == "memory":
            raise InvalidInputError(
                "database_url: an in-memory SQLite database is not supported; "
                "name a file, e.g. sqlite:///./gmmbo.db",
                field="database_url",
            )
        return parsed.set(drivername="sqlite")
    raise InvalidInputError(
        f"database_url: unsupported database {parsed.drivername!r}; "
        "use sqlite:///path/to/file.db or postgresql://user@host/db",
        field="database_url",
    )


def is_sqlite(engine: Engine) -> bool:
    """Whether ``engine`` talks to SQLite (as opposed to PostgreSQL)."""
    return engine.dialect.name == "sqlite"


def create_storage_engine(
    url: str | URL,
    *,
    sqlite_busy_timeout_ms: int = DEFAULT_SQLITE_BUSY_TIMEOUT_MS,
    pool_timeout: float = DEFAULT_POOL_TIMEOUT_SECONDS,
) -> Engine:
    """Create an engine for gmmbo's storage; the caller owns it and must ``dispose()`` it.

    Connections with the execution option ``WRITE_TRANSACTION_OPTION`` set to true begin
    their transactions as writes (``BEGIN IMMEDIATE`` on SQLite; no difference on
    PostgreSQL, where writers lock rows explicitly).

    Args:
        url: The database URL (see ``normalise_database_url``).
        sqlite_busy_timeout_ms: How long a SQLite connection waits for a lock held by
            another connection or process before failing.
        pool_timeout: Seconds to wait for a pooled connection when every one is in use.

    Returns:
        A new engine with its own connection pool.
    """
    parsed = normalise_database_url(url)
    if not pool_timeout > 0:
        raise InvalidInputError("pool_timeout: must be positive", field="pool_timeout")
    if parsed.get_backend_name() == "postgresql":
        return create_engine(parsed, pool_pre_ping=True, pool_timeout=pool_timeout)
    if sqlite_busy_timeout_ms < 0:
        raise InvalidInputError(
            "sqlite_busy_timeout_ms: must be zero or positive", field="sqlite_busy_timeout_ms"
        )
    engine = create_engine(parsed, pool_timeout=pool_timeout)
    _install_sqlite_transaction_control(engine, sqlite_busy_timeout_ms)
    return engine


def _install_sqlite_transaction_control(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _configure_connection(
        dbapi_connection: sqlite3.Connection, _record: ConnectionPoolEntry
    ) -> None:
        # sqlite3 must not emit BEGIN on its own (it skips SELECTs); SQLAlchemy does below.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            # The busy timeout first: switching to WAL needs a lock another process may hold.
            cursor.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
            cursor.execute("PRAGMA foreign_keys = ON")
            (journal_mode,) = cursor.execute("PRAGMA journal_mode").fetchone()
            if str(journal_mode).lower() != "wal":
                _switch_to_wal(cursor, busy_timeout_ms)
            # NORMAL is durable against application crashes in WAL mode and much faster.
            cursor.execute("PRAGMA synchronous = NORMAL")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(connection: Connection) -> None:
        options: dict[str, Any] = dict(connection.get_execution_options())
        if options.get(WRITE_TRANSACTION_OPTION):
            connection.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            connection.exec_driver_sql("BEGIN")


def _switch_to_wal(cursor: sqlite3.Cursor, busy_timeout_ms: float) -> None:
    """``PRAGMA journal_mode = WAL``, retried while another connection holds the file.

    SQLite can answer "database is locked" to a journal-mode change at once, without calling
    the busy handler (seen with several processes migrating a fresh file together), so the
    busy timeout is honoured here by hand.
    """
    deadline = time.monotonic() + max(busy_timeout_ms, 1000) / 1000
    while True:
        try:
            cursor.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.02)


#: PostgreSQL's SQLSTATE for "disk_full" (class 53, insufficient resources).
_POSTGRES_DISK_FULL: Final = "53100"


def is_disk_full(error: BaseException) -> bool:
    """Whether the driver's ``error`` says the database's disk is full.

    SQLite: ``SQLITE_FULL`` ("database or disk is full"), e.g. when the WAL cannot grow;
    the statement's transaction is rolled back. PostgreSQL: SQLSTATE 53100 (``DiskFull``).

    Args:
        error: The driver's exception (``DBAPIError.orig``).
    """
    if isinstance(error, sqlite3.Error):
        code = getattr(error, "sqlite_errorcode", None)
        return (code is not None and code & 0xFF == sqlite3.SQLITE_FULL) or (
            "database or disk is full" in str(error)
        )
    return getattr(error, "sqlstate", None) == _POSTGRES_DISK_FULL


#: libpq's words for a connection to a database the server does not have.
_MISSING_DATABASE = re.compile(r'database "(?P<name>[^"]+)" does not exist')


def unfixable_by_retrying(error: BaseException, url: URL) -> str | None:
    """What to do about a database error that no retry can cure, or ``None`` for the others.

    A PostgreSQL database that does not exist (say how to create it) and a SQLite file whose
    directory does not exist; everything else (a server that is down, a lock) may pass.

    Args:
        error: The driver's exception (``OperationalError.orig``).
        url: The database's URL.
    """
    if url.get_backend_name() == "postgresql":
        missing = _MISSING_DATABASE.search(str(error))
        if missing is None:
            return None
        name = missing["name"]
        host, port = url.host or "localhost", url.port or 5432
        user = f" -U {url.username}" if url.username else ""
        return (
            f'database "{name}" does not exist on the PostgreSQL server at {host}:{port}; '
            f"create it with `createdb -h {host} -p {port}{user} {name}` (or, in psql, "
            f'`CREATE DATABASE "{name}";`): retrying will not help'
        )
    if url.database and not Path(url.database).parent.is_dir():
        return (
            f"the directory of the SQLite database {url.database} does not exist; create it "
            f"(`mkdir -p {Path(url.database).parent}`) or name a file in an existing one"
        )
    return None

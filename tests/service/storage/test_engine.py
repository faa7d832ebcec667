"""Engine set-up per backend: URL normalisation, SQLite's pragmas and locking, outages."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from sqlalchemy import text

from gmmbo.service.errors import InvalidInputError, UnavailableError
from gmmbo.service.storage import SQLStorage
from gmmbo.service.storage.engine import (
    WRITE_TRANSACTION_OPTION,
    create_storage_engine,
    normalise_database_url,
)
from tests.service.storage.storage_factories import make_policy, make_spec


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("postgresql://u:p@h:5432/db", "postgresql+psycopg://u:p@h:5432/db"),
        ("postgres://u@h/db", "postgresql+psycopg://u@h/db"),
        ("postgresql+psycopg://u@h/db", "postgresql+psycopg://u@h/db"),
        ("sqlite:///./gmmbo.db", "sqlite:///./gmmbo.db"),
        ("sqlite+pysqlite:////tmp/x.db", "sqlite:////tmp/x.db"),
    ],
)
def test_urls_are_normalised_to_the_drivers_gmmbo_uses(url: str, expected: str) -> None:
    assert normalise_database_url(url).render_as_string(hide_password=False) == expected


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("mysql://u@h/db", "unsupported database 'mysql'"),
        ("sqlite://", "in-memory"),
        ("sqlite:///:memory:", "in-memory"),
        ("not a url", "cannot parse"),
    ],
)
def test_unsupported_urls_are_refused_with_a_clear_message(url: str, needle: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        normalise_database_url(url)
    assert needle in caught.value.message
    assert caught.value.field == "database_url"


def test_sqlite_connections_use_wal_foreign_keys_and_the_busy_timeout(tmp_path: Path) -> None:
    engine = create_storage_engine(f"sqlite:///{tmp_path / 'x.db'}", sqlite_busy_timeout_ms=1234)
    try:
        with engine.connect() as connection:
            pragmas = {
                name: connection.exec_driver_sql(f"PRAGMA {name}").scalar()
                for name in ("journal_mode", "foreign_keys", "busy_timeout")
            }
    finally:
        engine.dispose()
    assert pragmas == {"journal_mode": "wal", "foreign_keys": 1, "busy_timeout": 1234}


def test_sqlite_write_transactions_take_the_write_lock_at_begin(tmp_path: Path) -> None:
    path = tmp_path / "x.db"
    engine = create_storage_engine(f"sqlite:///{path}")
    try:
        with engine.connect() as connection:
            connection.execution_options(**{WRITE_TRANSACTION_OPTION: True})
            with connection.begin():
                connection.execute(text("SELECT 1"))  # a read only, yet the lock is held
                other = sqlite3.connect(path, timeout=0, isolation_level=None)
                try:
                    with pytest.raises(sqlite3.OperationalError, match="locked"):
                        other.execute("BEGIN IMMEDIATE")
                    other.execute("BEGIN")  # readers are not blocked (WAL)
                    other.execute("SELECT 1").fetchall()
                    other.execute("COMMIT")
                finally:
                    other.close()
    finally:
        engine.dispose()


def test_a_sqlite_write_lock_held_too_long_is_unavailable(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'x.db'}"
    with SQLStorage(url, sqlite_busy_timeout_ms=0) as storage:
        storage.upgrade_schema()
        study = storage.create_study(make_spec())
        holder = sqlite3.connect(tmp_path / "x.db", isolation_level=None)
        try:
            holder.execute("BEGIN IMMEDIATE")
            with pytest.raises(UnavailableError, match="database is locked"):
                storage.attach_trial(study.id, make_policy(), {"cost": 1.0})
            assert storage.get_study(study.id).n_trials == 0  # reads still work
        finally:
            holder.execute("ROLLBACK")
            holder.close()


def test_an_unreachable_postgresql_is_unavailable() -> None:
    # Port 1 on the loopback interface: nothing listens, the connection is refused at once.
    with (
        SQLStorage("postgresql://gmmbo@127.0.0.1:1/gmmbo") as storage,
        pytest.raises(UnavailableError) as caught,
    ):
        storage.list_studies()
    assert caught.value.code == "unavailable"

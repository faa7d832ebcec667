"""Database fixtures shared by the service's tests: every backend gmmbo supports.

``database_url`` is parametrised over SQLite (a fresh file in ``tmp_path``) and the
PostgreSQL server named by ``GMMBO_TEST_POSTGRES_URL``; it yields the URL of an empty,
migrated database. On PostgreSQL one database is created per session (``gmmbo_test_<hex>``
through the ``postgres`` maintenance database), migrated once and emptied before each test;
it is dropped at the end. ``empty_database_url`` gives a never-migrated database (on
PostgreSQL: a fresh schema in the session's database).

Without ``GMMBO_TEST_POSTGRES_URL`` the PostgreSQL cases are skipped, unless
``GMMBO_REQUIRE_POSTGRES=1`` (CI), in which case they fail.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import URL
from sqlalchemy.exc import OperationalError
from sqlalchemy.pool import NullPool

from gmmbo.service.storage import SQLStorage
from gmmbo.service.storage.engine import create_storage_engine, normalise_database_url
from gmmbo.service.storage.migrations import upgrade_database
from gmmbo.service.storage.models import Base

POSTGRES_URL_VARIABLE = "GMMBO_TEST_POSTGRES_URL"
REQUIRE_POSTGRES_VARIABLE = "GMMBO_REQUIRE_POSTGRES"

BACKENDS = [
    pytest.param("sqlite", id="sqlite"),
    pytest.param("postgresql", id="postgresql", marks=pytest.mark.postgres),
]


def _autocommit_engine(url: URL) -> Engine:
    # CREATE/DROP DATABASE cannot run in a transaction; NullPool leaves no idle connection.
    return create_engine(url, isolation_level="AUTOCOMMIT", poolclass=NullPool)


def migrate(url: str) -> None:
    """Run the storage's migrations on the database at ``url``."""
    engine = create_storage_engine(url)
    try:
        upgrade_database(engine)
    finally:
        engine.dispose()


@pytest.fixture(scope="session")
def postgres_server_url() -> URL:
    """The PostgreSQL server to test against; skips (or fails, in CI) when there is none."""
    raw_url = os.environ.get(POSTGRES_URL_VARIABLE)
    if not raw_url:
        message = f"{POSTGRES_URL_VARIABLE} is not set: no PostgreSQL to test against"
        if os.environ.get(REQUIRE_POSTGRES_VARIABLE) == "1":
            pytest.fail(f"{REQUIRE_POSTGRES_VARIABLE}=1 but {message}", pytrace=False)
        pytest.skip(message)
    url = normalise_database_url(raw_url)
    engine = _autocommit_engine(url.set(database="postgres"))
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except OperationalError as exc:
        # The variable is set, so the server is expected: fail rather than skip.
        pytest.fail(f"{POSTGRES_URL_VARIABLE} is set but the server is unreachable: {exc}")
    finally:
        engine.dispose()
    return url


@pytest.fixture(scope="session")
def postgres_test_database(postgres_server_url: URL) -> Iterator[URL]:
    """A new PostgreSQL database for this test session, dropped at the end."""
    maintenance = _autocommit_engine(postgres_server_url.set(database="postgres"))
    name = f"gmmbo_test_{uuid.uuid4().hex[:12]}"
    with maintenance.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield postgres_server_url.set(database=name)
    finally:
        with maintenance.connect() as connection:
            # FORCE: a test that failed mid-way may have left a connection open.
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        maintenance.dispose()


@pytest.fixture(scope="session")
def migrated_postgres_database(postgres_test_database: URL) -> str:
    """The session's PostgreSQL database, migrated (emptied per test by ``database_url``)."""
    url = postgres_test_database.render_as_string(hide_password=False)
    migrate(url)
    return url


@pytest.fixture
def empty_postgres_schema(postgres_test_database: URL) -> Iterator[str]:
    """URL of a new, empty schema in the session's database, first on ``search_path``.

    Cheaper than a database per test (dropping a database forces a checkpoint) and just as
    empty as far as the storage and Alembic can tell; dropped after the test.
    """
    name = f"gmmbo_empty_{uuid.uuid4().hex[:12]}"
    admin = _autocommit_engine(postgres_test_database)
    with admin.connect() as connection:
        connection.execute(text(f'CREATE SCHEMA "{name}"'))
    try:
        url = postgres_test_database.update_query_dict({"options": f"-csearch_path={name}"})
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as connection:
            connection.execute(text(f'DROP SCHEMA "{name}" CASCADE'))
        admin.dispose()


def _empty_tables(url: str) -> None:
    engine = create_engine(url, poolclass=NullPool)
    tables = ", ".join(f'"{table.name}"' for table in Base.metadata.sorted_tables)
    try:
        with engine.begin() as connection:
            connection.execute(text(f"TRUNCATE {tables} RESTART IDENTITY CASCADE"))
    finally:
        engine.dispose()


@pytest.fixture(params=BACKENDS)
def database_backend(request: pytest.FixtureRequest) -> str:
    """``"sqlite"`` or ``"postgresql"``."""
    backend: str = request.param
    return backend


@pytest.fixture
def database_url(database_backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> str:
    """URL of an empty database with the newest schema, on each backend."""
    if database_backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'gmmbo.db'}"
        migrate(url)
        return url
    postgres_url: str = request.getfixturevalue("migrated_postgres_database")
    _empty_tables(postgres_url)
    return postgres_url


@pytest.fixture
def empty_database_url(
    database_backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> str:
    """URL of a database that was never migrated (no tables), on each backend."""
    if database_backend == "sqlite":
        return f"sqlite:///{tmp_path / 'empty.db'}"
    schema_url: str = request.getfixturevalue("empty_postgres_schema")
    return schema_url


@pytest.fixture
def storage(database_url: str) -> Iterator[SQLStorage]:
    """A ``SQLStorage`` on an empty, migrated database, closed after the test."""
    with SQLStorage(database_url) as opened:
        yield opened

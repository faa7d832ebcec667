"""Alembic environment of gmmbo's storage.

Normally driven by ``gmmbo.service.storage.migrations.upgrade_database``, which hands over an open
connection (already inside the transaction and holding the migration lock) through
``config.attributes["connection"]``. For development with the ``alembic`` command, set
``sqlalchemy.url`` in the config instead; ``--sql`` (offline) mode works from the URL too.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from gmmbo.service.storage.engine import create_storage_engine, normalise_database_url
from gmmbo.service.storage.models import Base

config = context.config
target_metadata = Base.metadata


def _configure_and_run(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        # SQLite cannot ALTER most things; batch mode rebuilds the table instead.
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def _run_offline() -> None:
    url = config.get_main_option("sqlalchemy.url")
    if url is None:
        raise RuntimeError("offline migrations need sqlalchemy.url in the Alembic config")
    context.configure(
        url=normalise_database_url(url),
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


def _run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure_and_run(connection)
        return
    url = config.get_main_option("sqlalchemy.url")
    if url is None:
        raise RuntimeError(
            "no connection given: call gmmbo.service.storage.migrations.upgrade_database, "
            "or set sqlalchemy.url in the Alembic config"
        )
    engine = create_storage_engine(url)
    try:
        with engine.connect() as new_connection:
            _configure_and_run(new_connection)
            new_connection.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    _run_offline()
else:
    _run_online()

"""Schema migrations of gmmbo's storage, shipped inside the package and run in code.

``upgrade_database(engine)`` brings a database to the newest schema; ``gmmbo serve`` calls
it at start-up. It needs no ``alembic.ini``: the script location is this package's
directory, so it works from a source tree and from an installed wheel alike. Several
replicas may start at once: the upgrade runs in one transaction that first takes a
database-wide lock (PostgreSQL: an advisory lock; SQLite: ``BEGIN IMMEDIATE``), so exactly
one of them migrates and the others find the schema current.

To write a new migration in development, edit ``models.py``, then autogenerate against a
database migrated to the current head and review the result::

    from alembic import command
    from gmmbo.service.storage.migrations import alembic_config

    config = alembic_config(url="sqlite:///./scratch.db")
    command.upgrade(config, "head")
    command.revision(config, message="idempotency keys", rev_id="0002", autogenerate=True)
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, text

from gmmbo.service.storage.engine import WRITE_TRANSACTION_OPTION

__all__ = ["alembic_config", "current_revision", "head_revision", "upgrade_database"]

#: Where env.py, script.py.mako and versions/ live.
SCRIPT_LOCATION: Final = Path(__file__).resolve().parent

#: PostgreSQL advisory-lock key that serialises concurrent upgrades ("gmmbo" in ASCII).
MIGRATION_LOCK_KEY: Final = 0x676D6D626F


def alembic_config(url: str | None = None) -> Config:
    """An Alembic config pointing at the migrations shipped in this package.

    Args:
        url: Database URL for the ``alembic`` commands that connect on their own (revision
            autogeneration, offline ``--sql`` mode); ``upgrade_database`` does not need it.
    """
    config = Config()
    config.set_main_option("script_location", str(SCRIPT_LOCATION))
    if url is not None:
        # ConfigParser interpolates "%"; a URL-encoded password would otherwise break.
        config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def head_revision() -> str:
    """The newest revision shipped with this version of gmmbo."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None, "the migrations directory has no revisions"
    return head


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at, or ``None`` if it was never migrated."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def upgrade_database(engine: Engine, revision: str = "head") -> None:
    """Migrate the database behind ``engine`` to ``revision`` (default: the newest).

    Harmless when the database is already there, and safe to call from several processes at
    once. Runs in one transaction: on failure nothing changes.

    Args:
        engine: An engine from ``create_storage_engine``.
        revision: Target revision.
    """
    config = alembic_config()
    with engine.connect() as connection:
        connection.execution_options(**{WRITE_TRANSACTION_OPTION: True})
        with connection.begin():
            if connection.dialect.name == "postgresql":
                # Held until commit; a second replica waits here, then finds nothing to do.
                connection.execute(
                    text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK_KEY}
                )
            config.attributes["connection"] = connection
            command.upgrade(config, revision)

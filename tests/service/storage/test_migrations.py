"""The Alembic migrations shipped in ``gmmbo.service.storage.migrations``, on every backend."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, inspect, text

from gmmbo.service.storage import SQLStorage
from gmmbo.service.storage.engine import create_storage_engine
from gmmbo.service.storage.migrations import current_revision, head_revision, upgrade_database
from gmmbo.service.storage.models import Base
from tests.service.storage.storage_factories import make_policy, make_spec


@pytest.fixture
def empty_engine(empty_database_url: str) -> Iterator[Engine]:
    engine = create_storage_engine(empty_database_url)
    yield engine
    engine.dispose()


def test_upgrade_creates_the_schema_on_an_empty_database(empty_engine: Engine) -> None:
    assert current_revision(empty_engine) is None
    assert not {"studies", "trials"} & set(inspect(empty_engine).get_table_names())

    upgrade_database(empty_engine)

    assert current_revision(empty_engine) == head_revision() == "0002"
    tables = {"studies", "trials", "idempotency_keys", "alembic_version"}
    assert tables <= set(inspect(empty_engine).get_table_names())


def test_upgrading_0001_data_keeps_it_and_marks_old_failures_reported(
    empty_database_url: str,
) -> None:
    engine = create_storage_engine(empty_database_url)
    try:
        upgrade_database(engine, "0001")
        columns = {c["name"] for c in inspect(engine).get_columns("trials")}
        assert "failure_reason" not in columns
    finally:
        engine.dispose()
    # The storage of this version writes failure_reason, so the 0001 rows are written in SQL.
    engine = create_storage_engine(empty_database_url)
    now = "2025-01-01 00:00:00"
    try:
        with engine.begin() as connection:
            connection.execute(
                text(
                    "INSERT INTO studies (id, name, owner, spec, created_at, version, "
                    "next_trial_number) VALUES (:id, 'old', NULL, :spec, :now, 2, 2)"
                ),
                {"id": "a" * 32, "spec": make_spec().model_dump_json(exclude={"name"}), "now": now},
            )
            for number, status in enumerate(["failed", "pending"]):
                connection.execute(
                    text(
                        "INSERT INTO trials (id, study_id, number, status, worker_id, policy, "
                        "source, created_at, heartbeat_at) VALUES "
                        "(:id, :study, :number, :status, 'w', :policy, 'ask', :now, :now)"
                    ),
                    {
                        "id": str(number) * 32,
                        "study": "a" * 32,
                        "number": number,
                        "status": status,
                        "policy": json.dumps(make_policy()),
                        "now": now,
                    },
                )
        upgrade_database(engine)
    finally:
        engine.dispose()

    with SQLStorage(empty_database_url) as storage:
        trials = storage.list_trials("a" * 32)
        assert [(t.number, t.status, t.failure_reason) for t in trials] == [
            (0, "failed", "reported"),
            (1, "pending", None),
        ]
        storage.finish_trial("a" * 32, "1" * 32, "completed", {"cost": 1.0})
        assert storage.get_study("a" * 32).n_completed == 1


def test_migrated_schema_matches_the_models(empty_engine: Engine) -> None:
    upgrade_database(empty_engine)

    with empty_engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        differences = compare_metadata(context, Base.metadata)

    assert differences == []


def test_upgrading_again_is_harmless_and_keeps_the_data(empty_database_url: str) -> None:
    with SQLStorage(empty_database_url) as storage:
        storage.upgrade_schema()
        study = storage.create_study(make_spec())
        storage.attach_trial(study.id, make_policy(), {"cost": 1.0})

        storage.upgrade_schema()
        upgrade_database(storage.engine)

        assert current_revision(storage.engine) == head_revision()
        assert storage.get_study(study.id).n_trials == 1


def test_concurrent_upgrades_of_an_empty_database_all_succeed(empty_database_url: str) -> None:
    # Replicas starting at once: one migrates, the others wait and find nothing to do.
    n_replicas = 3
    start = threading.Barrier(n_replicas)

    def start_replica(_: int) -> str | None:
        engine = create_storage_engine(empty_database_url)
        try:
            start.wait()
            upgrade_database(engine)
            return current_revision(engine)
        finally:
            engine.dispose()

    with ThreadPoolExecutor(max_workers=n_replicas) as pool:
        revisions = list(pool.map(start_replica, range(n_replicas)))

    assert revisions == [head_revision()] * n_replicas


def test_migrations_are_found_from_any_working_directory(
    empty_engine: Engine, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)

    upgrade_database(empty_engine)

    assert current_revision(empty_engine) == head_revision()

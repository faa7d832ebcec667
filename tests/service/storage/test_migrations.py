"""The Alembic migrations shipped in ``gmmbo.service.storage.migrations``, on every backend."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, insert, inspect, text

from gmmbo.client.schema import AttachRequest, TellRequest
from gmmbo.service.errors import InvalidInputError
from gmmbo.service.operations import request_fingerprint
from gmmbo.service.storage import IdempotencyKey, SQLStorage, TrialRecord
from gmmbo.service.storage.engine import create_storage_engine
from gmmbo.service.storage.migrations import (
    alembic_config,
    current_revision,
    head_revision,
    upgrade_database,
)
from gmmbo.service.storage.models import Base, StudyRow, TrialRow, UTCDateTime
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

    assert current_revision(empty_engine) == head_revision() == "0007"
    tables = {"studies", "trials", "idempotency_keys", "api_keys", "alembic_version"}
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


# ------------------------------------------------------------- 0002 -> 0003: keyed writes

#: ``idempotency_keys`` as revision 0002 made it: the first HTTP response, stored whole.
KEYS_0002 = sa.table(
    "idempotency_keys",
    sa.column("study_id", sa.String),
    sa.column("owner", sa.String),
    sa.column("key", sa.String),
    sa.column("route", sa.String),
    sa.column("fingerprint", sa.String),
    sa.column("response_status", sa.Integer),
    sa.column("response_body", sa.JSON),
    sa.column("created_at", UTCDateTime),
)


#: ``make_spec()`` with learned weights and full covariances, so that ``make_policy()`` can
#: be attached through the API too.
ATTACHABLE_SPEC = make_spec(
    space={
        **make_spec().space.model_dump(mode="json", exclude_none=True),
        "covariance": "full",
        "weights": "learned",
    }
)


@dataclass(frozen=True)
class Keys0002:
    """What ``seed_0002_keys`` stored: a study, its trials and two keys' first responses."""

    study_id: str
    told: TrialRecord  # completed by a keyed tell
    attached: TrialRecord  # attached by a keyed attach
    pending: str  # a trial still pending
    tell: TellRequest
    attach: AttachRequest
    bodies: dict[str, Any]  # key -> the response body 0002 stored for it


def seed_0002_keys(url: str) -> Keys0002:
    """A database at revision 0002 holding what a 0002 service stores for a keyed tell
    (``tell-0002``) and a keyed attach (``attach-0002``), written in SQL (the storage of this
    version writes the new schema)."""
    engine = create_storage_engine(url)
    try:
        upgrade_database(engine, "0002")
        study_id = "a" * 32
        at = datetime(2026, 12, 1, 12, 0, 0, tzinfo=UTC)
        told = TrialRecord(
            id="1" * 32, study_id=study_id, number=0, status="completed", worker_id="w",
            policy=make_policy(), values={"cost": 0.5}, source="ask", created_at=at,
            finished_at=at, heartbeat_at=at,
        )  # fmt: skip
        attached = TrialRecord(
            id="2" * 32, study_id=study_id, number=1, status="completed", worker_id=None,
            policy=make_policy(0.1), values={"cost": 1.0}, source="attach", created_at=at,
            finished_at=at, heartbeat_at=None,
        )  # fmt: skip
        tell = TellRequest(trial_id=told.id, values={"cost": 0.5})
        attach = AttachRequest.model_validate({"policy": make_policy(0.1), "values": {"cost": 1.0}})
        with engine.begin() as connection:
            connection.execute(
                insert(StudyRow),
                {
                    "id": study_id, "name": "old", "owner": None,
                    "spec": ATTACHABLE_SPEC.model_dump(mode="json", exclude={"name"}),
                    "created_at": at, "version": 3, "next_trial_number": 3,
                    "model_state": None, "model_state_version": None,
                },
            )  # fmt: skip
            rows = [
                {
                    "id": t.id, "study_id": study_id, "number": t.number, "status": t.status,
                    "worker_id": t.worker_id, "policy": t.policy, "values": t.values,
                    "source": t.source, "created_at": at, "finished_at": at,
                    "heartbeat_at": t.heartbeat_at, "failure_reason": None,
                }
                for t in (told, attached)
            ]  # fmt: skip
            rows.append(
                {
                    **rows[0], "id": "3" * 32, "number": 2, "status": "pending", "values": None,
                    "finished_at": None,
                }
            )  # fmt: skip
            connection.execute(insert(TrialRow), rows)
            bodies = {}
            for key, route, request, trial, status in [
                ("tell-0002", "tell", tell, told, 200),
                ("attach-0002", "attach", attach, attached, 201),
            ]:
                bodies[key] = trial.to_public().model_dump(mode="json")  # as 0002 stored it
                connection.execute(
                    insert(KEYS_0002),
                    {
                        "study_id": study_id, "owner": "", "key": key, "route": route,
                        "fingerprint": request_fingerprint(route, request),  # type: ignore[arg-type]
                        "response_status": status, "response_body": bodies[key],
                        "created_at": datetime.now(UTC),
                    },
                )  # fmt: skip
    finally:
        engine.dispose()
    return Keys0002(study_id, told, attached, "3" * 32, tell, attach, bodies)


def test_keys_stored_by_0002_answer_their_retries_after_the_upgrade(
    empty_database_url: str,
) -> None:
    seeded = seed_0002_keys(empty_database_url)

    with SQLStorage(empty_database_url) as storage:
        storage.upgrade_schema()
        tell_key = IdempotencyKey(
            "tell-0002", None, "tell", request_fingerprint("tell", seeded.tell)
        )
        attach_key = IdempotencyKey(
            "attach-0002", None, "attach", request_fingerprint("attach", seeded.attach)
        )
        told = storage.finish_trial(
            seeded.study_id, seeded.told.id, "completed", {"cost": 0.5}, idempotency_key=tell_key
        )
        attached = storage.attach_trial(
            seeded.study_id, make_policy(0.1), {"cost": 1.0}, idempotency_key=attach_key
        )
        # The same key with another request (a tell of the pending trial) is still refused.
        other = IdempotencyKey("tell-0002", None, "tell", "0" * 64)
        with pytest.raises(InvalidInputError) as caught:
            storage.finish_trial(
                seeded.study_id, seeded.pending, "failed", None, idempotency_key=other
            )

        assert told.replayed and attached.replayed
        assert told.trial.to_public().model_dump(mode="json") == seeded.bodies["tell-0002"]
        assert attached.trial.to_public().model_dump(mode="json") == seeded.bodies["attach-0002"]
        assert caught.value.code == "idempotency_key_reused"
        snapshot = storage.snapshot(seeded.study_id)
        assert [t.status for t in snapshot.trials] == ["completed", "completed", "pending"]
        assert snapshot.study.version == 3


def test_downgrading_0003_drops_the_keys_and_keeps_the_trials(empty_database_url: str) -> None:
    seeded = seed_0002_keys(empty_database_url)
    engine = create_storage_engine(empty_database_url)
    try:
        upgrade_database(engine, "0003")
        config = alembic_config()
        with engine.begin() as connection:
            config.attributes["connection"] = connection
            command.downgrade(config, "0002")
        columns = {c["name"] for c in inspect(engine).get_columns("idempotency_keys")}
        assert {"response_status", "response_body"} <= columns and "trial_id" not in columns
        upgrade_database(engine)
    finally:
        engine.dispose()
    with SQLStorage(empty_database_url) as storage:
        assert len(storage.list_trials(seeded.study_id)) == 3
        # The keys went with the downgrade: a retry now is a new request (documented).
        told = storage.finish_trial(
            seeded.study_id,
            seeded.told.id,
            "completed",
            {"cost": 0.5},
            idempotency_key=IdempotencyKey("tell-0002", None, "tell", "f" * 64),
        )
        assert not told.replayed


def _study_with_an_old_trial(url: str, revision: str, suggested_by: str | None) -> str:
    """A study whose one trial a service at ``revision`` asked (``suggested_by`` only from
    0005 on); the database is then upgraded to the head. The study's id."""
    engine = create_storage_engine(url)
    try:
        upgrade_database(engine, revision)
    finally:
        engine.dispose()
    with SQLStorage(url) as storage:  # the newest code on the old schema...
        study = storage.create_study(make_spec())
    engine = create_storage_engine(url)
    extra = ("", "") if suggested_by is None else (", suggested_by", ", :by")
    try:
        with engine.begin() as connection:  # ...and a trial as the old service wrote it
            connection.execute(
                text(
                    "INSERT INTO trials (id, study_id, number, status, worker_id, policy, "
                    f"source, created_at, heartbeat_at{extra[0]}) VALUES "
                    f"(:id, :study, 0, 'pending', 'w', :policy, 'ask', :now, :now{extra[1]})"
                ),
                {
                    "id": "b" * 32,
                    "study": study.id,
                    "policy": json.dumps(make_policy()),
                    "now": "2026-12-01 00:00:00",
                    "by": suggested_by,
                },
            )
            connection.execute(
                text("UPDATE studies SET next_trial_number = 1 WHERE id = :id"), {"id": study.id}
            )
        upgrade_database(engine)
        assert "suggested_kernel" in {c["name"] for c in inspect(engine).get_columns("trials")}
    finally:
        engine.dispose()
    return study.id


def test_trials_asked_before_0005_have_no_recorded_suggester(empty_database_url: str) -> None:
    study_id = _study_with_an_old_trial(empty_database_url, "0004", None)
    with SQLStorage(empty_database_url) as storage:
        (old,) = storage.list_trials(study_id)
        assert (old.source, old.suggested_by) == ("ask", None)
        asked = storage.insert_asked_trials(
            study_id, [make_policy()], "w2", None, suggested_by="gp"
        )
        assert [t.suggested_by for t in asked.trials] == ["gp"]
        assert [t.suggested_by for t in storage.list_trials(study_id)] == [None, "gp"]


def test_trials_asked_before_0006_keep_their_suggester_and_have_no_kernel(
    empty_database_url: str,
) -> None:
    study_id = _study_with_an_old_trial(empty_database_url, "0005", "gp")
    with SQLStorage(empty_database_url) as storage:
        storage.insert_asked_trials(
            study_id, [make_policy()], "w2", None, suggested_by="gp", suggested_kernel="trajectory"
        )
        trials = storage.list_trials(study_id)
        assert [(t.suggested_by, t.suggested_kernel) for t in trials] == [
            ("gp", None),
            ("gp", "trajectory"),
        ]


def test_trials_of_0002_have_no_noise_and_take_sems_and_episodes_after_0007(
    empty_database_url: str,
) -> None:
    study_id = _study_with_an_old_trial(empty_database_url, "0002", None)
    with SQLStorage(empty_database_url) as storage:
        (old,) = storage.list_trials(study_id)
        assert (old.sems, old.episodes) == (None, None)
        written = storage.finish_trial(
            study_id,
            old.id,
            "completed",
            {"cost": 0.5, "f1": 1.0},
            sems={"cost": 0.1},
            episodes={"f1": [0.5, 1.5]},
        )
        assert written.trial.to_public().sems == {"cost": 0.1}
        (told,) = storage.list_trials(study_id)
        assert told.to_public().episodes == {"f1": [0.5, 1.5]}
        assert told.to_public().sems == {"cost": 0.1}

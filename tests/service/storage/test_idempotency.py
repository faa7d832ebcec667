"""Idempotency keys in the storage contract, on every backend: one effect per key, the first
response replayed, a different request refused, keys scoped, pruned, and stored atomically
with their effect."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from sqlalchemy import create_engine, update
from sqlalchemy.orm import Session
from sqlalchemy.pool import NullPool

from gmmbo.service.errors import ConflictError, InvalidInputError, NotFoundError
from gmmbo.service.storage import IdempotencyKey, SQLStorage, StoredResponse, TrialRecord
from gmmbo.service.storage.models import IdempotencyKeyRow
from gmmbo.service.storage.records import thaw_json
from tests.service.storage.storage_factories import make_policy, make_spec
from tests.service.storage.test_contract import count_rows


def key(
    value: str = "key-1", *, owner: str | None = None, route: str = "tell", fingerprint: str = "a"
) -> IdempotencyKey:
    return IdempotencyKey(
        key=value,
        owner=owner,
        route=route,
        fingerprint=fingerprint * 64,
        status=201 if route == "attach" else 200,
    )


def age_keys(url: str, seconds: float) -> None:
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.begin() as connection:
            connection.execute(
                update(IdempotencyKeyRow).values(
                    created_at=datetime.now(UTC) - timedelta(seconds=seconds)
                )
            )
    finally:
        engine.dispose()


def public_json(trial: TrialRecord) -> dict[str, Any]:
    dumped: dict[str, Any] = trial.to_public().model_dump(mode="json")
    return dumped


@pytest.fixture
def short_retention(database_url: str) -> Iterator[SQLStorage]:
    with SQLStorage(database_url, idempotency_key_retention_seconds=60.0) as opened:
        yield opened


def test_a_retried_keyed_tell_replays_the_first_response(
    storage: SQLStorage, database_url: str
) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)

    first = storage.finish_trial_once(study.id, trial.id, "completed", {"cost": 0.5}, key())
    version = storage.get_study(study.id).version
    again = storage.finish_trial_once(study.id, trial.id, "completed", {"cost": 0.5}, key())

    stored = storage.get_trial(study.id, trial.id)
    assert (first.status, first.replayed, first.trial_id) == (200, False, trial.id)
    assert thaw_json(first.body) == public_json(stored)
    assert (again.status, again.replayed) == (200, True)
    assert again.body == first.body
    assert storage.get_study(study.id).version == version
    assert count_rows(database_url, "idempotency_keys") == 1


def test_a_retried_keyed_attach_attaches_once(storage: SQLStorage) -> None:
    study = storage.create_study(make_spec())
    attach = key(route="attach")

    first = storage.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, attach)
    again = storage.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, attach)

    trials = storage.list_trials(study.id)
    assert [t.id for t in trials] == [first.trial_id] == [again.trial_id]
    assert (first.status, first.replayed, again.status, again.replayed) == (201, False, 201, True)
    assert thaw_json(again.body) == public_json(trials[0])
    assert storage.get_study(study.id).n_trials == 1


def test_the_same_key_with_another_request_is_refused(storage: SQLStorage) -> None:
    study = storage.create_study(make_spec())
    asked, _ = storage.insert_asked_trials(study.id, [make_policy()] * 2, "w", None)
    storage.finish_trial_once(study.id, asked[0].id, "completed", {"cost": 0.5}, key())
    before = storage.snapshot(study.id)

    with pytest.raises(InvalidInputError) as caught:
        storage.finish_trial_once(
            study.id, asked[1].id, "completed", {"cost": 0.7}, key(fingerprint="b")
        )

    assert caught.value.field == "Idempotency-Key"
    assert caught.value.code == "idempotency_key_reused"
    assert caught.value.message.startswith("Idempotency-Key: 'key-1' was first sent")
    assert storage.snapshot(study.id) == before  # the second trial is still pending
    with pytest.raises(InvalidInputError):  # on another route too
        storage.attach_trial_once(
            study.id, make_policy(), {"cost": 1.0}, key(route="attach", fingerprint="c")
        )
    assert storage.get_study(study.id).n_trials == 2


def test_keys_are_scoped_by_study_and_owner(storage: SQLStorage, database_url: str) -> None:
    one = storage.create_study(make_spec("one"), owner="alice")
    two = storage.create_study(make_spec("two"), owner="alice")

    for study, owner in [(one, "alice"), (two, "alice"), (one, "bob"), (one, None)]:
        response = storage.attach_trial_once(
            study.id, make_policy(), {"cost": 1.0}, key(owner=owner, route="attach")
        )
        assert not response.replayed

    assert (storage.get_study(one.id).n_trials, storage.get_study(two.id).n_trials) == (3, 1)
    assert count_rows(database_url, "idempotency_keys") == 4


def test_a_failed_request_stores_no_key(storage: SQLStorage, database_url: str) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)
    storage.finish_trial(study.id, trial.id, "completed", {"cost": 0.5})

    with pytest.raises(ConflictError):
        storage.finish_trial_once(study.id, trial.id, "completed", {"cost": 0.9}, key())
    with pytest.raises(NotFoundError):
        storage.finish_trial_once(study.id, "0" * 32, "failed", None, key())

    assert count_rows(database_url, "idempotency_keys") == 0


class CrashAfterTheKey(SQLStorage):
    """Fails after the key's row was written, inside the transaction (a crash there)."""

    def _remember(
        self,
        session: Session,
        study_id: str,
        idempotency: IdempotencyKey,
        trial: TrialRecord,
        now: datetime,
    ) -> StoredResponse:
        super()._remember(session, study_id, idempotency, trial, now)
        raise RuntimeError("crash between the key and the commit")


def test_the_key_and_its_effect_are_stored_together_or_not_at_all(
    storage: SQLStorage, database_url: str
) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)
    before = storage.snapshot(study.id)

    with CrashAfterTheKey(database_url) as crashing:
        with pytest.raises(RuntimeError):
            crashing.finish_trial_once(study.id, trial.id, "completed", {"cost": 0.5}, key())
        with pytest.raises(RuntimeError):
            crashing.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, key("k2"))

    assert storage.snapshot(study.id) == before
    assert count_rows(database_url, "idempotency_keys") == 0
    # The retry after the crash does it, once.
    done = storage.finish_trial_once(study.id, trial.id, "completed", {"cost": 0.5}, key())
    assert not done.replayed and storage.get_trial(study.id, trial.id).status == "completed"


def test_concurrent_requests_with_one_key_attach_once(database_url: str) -> None:
    with (
        SQLStorage(database_url) as one,
        SQLStorage(database_url) as two,
    ):
        study = one.create_study(make_spec())
        start = threading.Barrier(8)

        def attach(index: int) -> StoredResponse:
            start.wait()
            storage = one if index % 2 else two
            return storage.attach_trial_once(
                study.id, make_policy(), {"cost": 1.0}, key(route="attach")
            )

        with ThreadPoolExecutor(max_workers=8) as pool:
            responses = list(pool.map(attach, range(8)))

        assert sum(not r.replayed for r in responses) == 1
        assert len({r.trial_id for r in responses}) == 1
        assert all(r.body == responses[0].body for r in responses)
        assert one.get_study(study.id).n_trials == 1


def test_keys_older_than_the_retention_count_as_new_and_are_pruned(
    short_retention: SQLStorage, database_url: str
) -> None:
    study = short_retention.create_study(make_spec())
    attach = key(route="attach")
    first = short_retention.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, attach)
    short_retention.attach_trial_once(
        study.id, make_policy(), {"cost": 1.0}, key("other", route="attach")
    )
    age_keys(database_url, 120.0)

    again = short_retention.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, attach)

    assert not again.replayed and again.trial_id != first.trial_id
    assert short_retention.prune_idempotency_keys() == 1  # "other"; "key-1" is new again
    assert count_rows(database_url, "idempotency_keys") == 1
    assert short_retention.prune_idempotency_keys() == 0


def test_deleting_a_study_deletes_its_keys(storage: SQLStorage, database_url: str) -> None:
    study = storage.create_study(make_spec())
    storage.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, key(route="attach"))

    storage.delete_study(study.id)

    assert count_rows(database_url, "idempotency_keys") == 0


@pytest.mark.parametrize("bad", ["", "x" * 256, "has space", "tab\there", "é"], ids=repr)
def test_malformed_keys_are_refused_naming_the_header(storage: SQLStorage, bad: str) -> None:
    study = storage.create_study(make_spec())

    with pytest.raises(InvalidInputError) as caught:
        storage.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, key(bad))

    assert caught.value.field == "Idempotency-Key"
    assert storage.get_study(study.id).n_trials == 0


def test_a_key_of_255_visible_characters_is_fine(storage: SQLStorage) -> None:
    study = storage.create_study(make_spec())
    longest = "".join(chr(33 + i % 94) for i in range(255))

    response = storage.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, key(longest))

    again = storage.attach_trial_once(study.id, make_policy(), {"cost": 1.0}, key(longest))
    assert again.replayed and again.trial_id == response.trial_id

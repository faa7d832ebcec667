"""Idempotency keys in the storage contract, on every backend: one effect per key, the first
request's trial returned to its retries, a different request refused, keys scoped, pruned,
and stored atomically with their effect."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import create_engine, update
from sqlalchemy.orm import Session
from sqlalchemy.pool import NullPool

from gmmbo.service.errors import ConflictError, InvalidInputError, NotFoundError
from gmmbo.service.storage import IdempotencyKey, SQLStorage, TrialWrite
from gmmbo.service.storage.models import IdempotencyKeyRow
from tests.service.storage.storage_factories import make_policy, make_spec
from tests.service.storage.test_contract import count_rows


def key(
    value: str = "key-1", *, owner: str | None = None, route: str = "tell", fingerprint: str = "a"
) -> IdempotencyKey:
    return IdempotencyKey(key=value, owner=owner, route=route, fingerprint=fingerprint * 64)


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


@pytest.fixture
def short_retention(database_url: str) -> Iterator[SQLStorage]:
    with SQLStorage(database_url, idempotency_key_retention_seconds=60.0) as opened:
        yield opened


def test_a_retried_keyed_tell_replays_the_first_response(
    storage: SQLStorage, database_url: str
) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)

    first = storage.finish_trial(
        study.id, trial.id, "completed", {"cost": 0.5}, idempotency_key=key()
    )
    version = storage.get_study(study.id).version
    again = storage.finish_trial(
        study.id, trial.id, "completed", {"cost": 0.5}, idempotency_key=key()
    )

    stored = storage.get_trial(study.id, trial.id)
    assert (first.replayed, first.trial) == (False, stored)
    assert (again.replayed, again.trial) == (True, stored)
    assert storage.get_study(study.id).version == version
    assert count_rows(database_url, "idempotency_keys") == 1


def test_a_retried_keyed_attach_attaches_once(storage: SQLStorage) -> None:
    study = storage.create_study(make_spec())
    attach = key(route="attach")

    first = storage.attach_trial(study.id, make_policy(), {"cost": 1.0}, idempotency_key=attach)
    again = storage.attach_trial(study.id, make_policy(), {"cost": 1.0}, idempotency_key=attach)

    trials = storage.list_trials(study.id)
    assert [t.id for t in trials] == [first.trial.id] == [again.trial.id]
    assert (first.replayed, again.replayed) == (False, True)
    assert again.trial == trials[0] == first.trial
    assert storage.get_study(study.id).n_trials == 1


def test_the_same_key_with_another_request_is_refused(storage: SQLStorage) -> None:
    study = storage.create_study(make_spec())
    asked, _ = storage.insert_asked_trials(study.id, [make_policy()] * 2, "w", None)
    storage.finish_trial(study.id, asked[0].id, "completed", {"cost": 0.5}, idempotency_key=key())
    before = storage.snapshot(study.id)

    with pytest.raises(InvalidInputError) as caught:
        storage.finish_trial(
            study.id, asked[1].id, "completed", {"cost": 0.7}, idempotency_key=key(fingerprint="b")
        )

    assert caught.value.field == "Idempotency-Key"
    assert caught.value.code == "idempotency_key_reused"
    assert caught.value.message.startswith("Idempotency-Key: 'key-1' was first sent")
    assert storage.snapshot(study.id) == before  # the second trial is still pending
    with pytest.raises(InvalidInputError):  # on another route too
        storage.attach_trial(
            study.id,
            make_policy(),
            {"cost": 1.0},
            idempotency_key=key(route="attach", fingerprint="c"),
        )
    assert storage.get_study(study.id).n_trials == 2


def test_keys_are_scoped_by_study_and_owner(storage: SQLStorage, database_url: str) -> None:
    one = storage.create_study(make_spec("one"), owner="alice")
    two = storage.create_study(make_spec("two"), owner="alice")

    for study, owner in [(one, "alice"), (two, "alice"), (one, "bob"), (one, None)]:
        response = storage.attach_trial(
            study.id, make_policy(), {"cost": 1.0}, idempotency_key=key(owner=owner, route="attach")
        )
        assert not response.replayed

    assert (storage.get_study(one.id).n_trials, storage.get_study(two.id).n_trials) == (3, 1)
    assert count_rows(database_url, "idempotency_keys") == 4


def test_a_failed_request_stores_no_key(storage: SQLStorage, database_url: str) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)
    storage.finish_trial(study.id, trial.id, "completed", {"cost": 0.5})

    with pytest.raises(ConflictError):
        storage.finish_trial(study.id, trial.id, "completed", {"cost": 0.9}, idempotency_key=key())
    with pytest.raises(NotFoundError):
        storage.finish_trial(study.id, "0" * 32, "failed", None, idempotency_key=key())

    assert count_rows(database_url, "idempotency_keys") == 0


class CrashAfterTheKey(SQLStorage):
    """Fails after the key's row was written, inside the transaction (a crash there)."""

    def _remember(
        self,
        session: Session,
        study_id: str,
        idempotency: IdempotencyKey | None,
        trial_id: str,
        now: datetime,
    ) -> None:
        super()._remember(session, study_id, idempotency, trial_id, now)
        raise RuntimeError("crash between the key and the commit")


def test_the_key_and_its_effect_are_stored_together_or_not_at_all(
    storage: SQLStorage, database_url: str
) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)
    before = storage.snapshot(study.id)

    with CrashAfterTheKey(database_url) as crashing:
        with pytest.raises(RuntimeError):
            crashing.finish_trial(
                study.id, trial.id, "completed", {"cost": 0.5}, idempotency_key=key()
            )
        with pytest.raises(RuntimeError):
            crashing.attach_trial(study.id, make_policy(), {"cost": 1.0}, idempotency_key=key("k2"))

    assert storage.snapshot(study.id) == before
    assert count_rows(database_url, "idempotency_keys") == 0
    # The retry after the crash does it, once.
    done = storage.finish_trial(
        study.id, trial.id, "completed", {"cost": 0.5}, idempotency_key=key()
    )
    assert not done.replayed and storage.get_trial(study.id, trial.id).status == "completed"


def test_concurrent_requests_with_one_key_attach_once(database_url: str) -> None:
    with (
        SQLStorage(database_url) as one,
        SQLStorage(database_url) as two,
    ):
        study = one.create_study(make_spec())
        start = threading.Barrier(8)

        def attach(index: int) -> TrialWrite:
            start.wait()
            storage = one if index % 2 else two
            return storage.attach_trial(
                study.id, make_policy(), {"cost": 1.0}, idempotency_key=key(route="attach")
            )

        with ThreadPoolExecutor(max_workers=8) as pool:
            responses = list(pool.map(attach, range(8)))

        assert sum(not r.replayed for r in responses) == 1
        assert len({r.trial.id for r in responses}) == 1
        assert all(r.trial == responses[0].trial for r in responses)
        assert one.get_study(study.id).n_trials == 1


def test_keys_older_than_the_retention_count_as_new_and_are_pruned(
    short_retention: SQLStorage, database_url: str
) -> None:
    study = short_retention.create_study(make_spec())
    attach = key(route="attach")
    first = short_retention.attach_trial(
        study.id, make_policy(), {"cost": 1.0}, idempotency_key=attach
    )
    short_retention.attach_trial(
        study.id, make_policy(), {"cost": 1.0}, idempotency_key=key("other", route="attach")
    )
    age_keys(database_url, 120.0)

    again = short_retention.attach_trial(
        study.id, make_policy(), {"cost": 1.0}, idempotency_key=attach
    )

    assert not again.replayed and again.trial.id != first.trial.id
    assert short_retention.prune_idempotency_keys() == 1  # "other"; "key-1" is new again
    assert count_rows(database_url, "idempotency_keys") == 1
    assert short_retention.prune_idempotency_keys() == 0


def test_deleting_a_study_deletes_its_keys(storage: SQLStorage, database_url: str) -> None:
    study = storage.create_study(make_spec())
    storage.attach_trial(
        study.id, make_policy(), {"cost": 1.0}, idempotency_key=key(route="attach")
    )

    storage.delete_study(study.id)

    assert count_rows(database_url, "idempotency_keys") == 0


@pytest.mark.parametrize("bad", ["", "x" * 256, "has space", "tab\there", "é"], ids=repr)
def test_malformed_keys_are_refused_naming_the_header(storage: SQLStorage, bad: str) -> None:
    study = storage.create_study(make_spec())

    with pytest.raises(InvalidInputError) as caught:
        storage.attach_trial(study.id, make_policy(), {"cost": 1.0}, idempotency_key=key(bad))

    assert caught.value.field == "Idempotency-Key"
    assert storage.get_study(study.id).n_trials == 0


def test_a_key_of_255_visible_characters_is_fine(storage: SQLStorage) -> None:
    study = storage.create_study(make_spec())
    longest = "".join(chr(33 + i % 94) for i in range(255))

    response = storage.attach_trial(
        study.id, make_policy(), {"cost": 1.0}, idempotency_key=key(longest)
    )

    again = storage.attach_trial(
        study.id, make_policy(), {"cost": 1.0}, idempotency_key=key(longest)
    )
    assert again.replayed and again.trial.id == response.trial.id

"""Trial leases in the storage contract, on every backend: expiry, heartbeats, late tells.

Most tests age a trial by moving its ``heartbeat_at`` an hour back in the database (a lease
of a minute has then surely run out, whatever the clocks do); one lets a short lease run
out for real, polling until the trial has expired.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import create_engine, update
from sqlalchemy.pool import NullPool

from gmmbo.service.errors import ConflictError, InvalidInputError, NotFoundError
from gmmbo.service.storage import SQLStorage, TrialRecord
from gmmbo.service.storage.models import TrialRow
from tests.service.storage.storage_factories import make_policy, make_spec

LEASE_SECONDS = 60.0


@pytest.fixture
def leased(database_url: str) -> Iterator[SQLStorage]:
    """A storage whose pending trials expire after a minute without a heartbeat."""
    with SQLStorage(database_url, trial_lease_seconds=LEASE_SECONDS) as opened:
        yield opened


def age(url: str, trial: TrialRecord, seconds: float = 3600.0) -> None:
    """Move the trial's last heartbeat ``seconds`` into the past, in the database."""
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.begin() as connection:
            connection.execute(
                update(TrialRow)
                .where(TrialRow.id == trial.id)
                .values(heartbeat_at=datetime.now(UTC) - timedelta(seconds=seconds))
            )
    finally:
        engine.dispose()


def ask_one(storage: SQLStorage, study_id: str, worker_id: str = "w") -> TrialRecord:
    (trial,), created = storage.insert_asked_trials(study_id, [make_policy()], worker_id, None)
    assert created
    return trial


def test_a_pending_trial_carries_its_lease(leased: SQLStorage) -> None:
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)

    assert trial.heartbeat_at is not None
    assert trial.lease_expires_at == trial.heartbeat_at + timedelta(seconds=LEASE_SECONDS)
    public = trial.to_public()
    assert public.lease_expires_at == trial.lease_expires_at
    assert public.heartbeat_at == trial.heartbeat_at
    done = leased.finish_trial(study.id, trial.id, "failed", None).trial
    assert (done.lease_expires_at, done.failure_reason) == (None, "reported")


def test_expire_fails_stale_trials_only_and_bumps_the_version_once(
    leased: SQLStorage, database_url: str
) -> None:
    study = leased.create_study(make_spec())
    stale, fresh = leased.insert_asked_trials(study.id, [make_policy()] * 2, "w", None)[0]
    other_stale = ask_one(leased, study.id, "v")
    age(database_url, stale)
    age(database_url, other_stale)
    before = leased.get_study(study.id)

    expired = leased.expire_trials(study.id)

    assert [t.id for t in expired] == [stale.id, other_stale.id]
    for trial in expired:
        assert (trial.status, trial.failure_reason, trial.values) == (
            "failed",
            "lease_expired",
            None,
        )
        assert trial.finished_at is not None and trial.lease_expires_at is None
        assert leased.get_trial(study.id, trial.id) == trial
    assert leased.get_trial(study.id, fresh.id) == fresh
    after = leased.get_study(study.id)
    assert (after.version, after.n_pending, after.n_trials) == (before.version + 1, 1, 3)
    assert leased.expire_trials(study.id) == ()  # nothing left to expire
    assert leased.get_study(study.id).version == after.version


def test_the_sweep_over_all_studies_expires_each_studys_stale_trials(
    leased: SQLStorage, database_url: str
) -> None:
    first = leased.create_study(make_spec("first"))
    second = leased.create_study(make_spec("second"))
    stale = [ask_one(leased, first.id), ask_one(leased, second.id)]
    kept = ask_one(leased, second.id, "alive")
    for trial in stale:
        age(database_url, trial)

    expired = leased.expire_trials()

    assert sorted(t.id for t in expired) == sorted(t.id for t in stale)
    assert leased.get_trial(second.id, kept.id).status == "pending"
    assert (leased.get_study(first.id).n_pending, leased.get_study(second.id).n_pending) == (0, 1)


def test_without_a_lease_nothing_expires(storage: SQLStorage, database_url: str) -> None:
    study = storage.create_study(make_spec())
    trial = ask_one(storage, study.id)
    age(database_url, trial, seconds=10 * 365 * 86400.0)

    assert trial.lease_expires_at is None
    assert storage.expire_trials() == ()
    assert storage.expire_trials(study.id) == ()
    assert storage.pending_trials_of(study.id, "w")[0].id == trial.id
    assert storage.heartbeat_trial(study.id, trial.id).status == "pending"
    finished = storage.finish_trial(study.id, trial.id, "completed", {"cost": 1.0}).trial
    assert finished.values == {"cost": 1.0}


def test_a_heartbeat_renews_the_lease_without_changing_the_version(
    leased: SQLStorage, database_url: str
) -> None:
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)
    age(database_url, trial, seconds=LEASE_SECONDS / 2)  # half the lease gone
    aged = leased.get_trial(study.id, trial.id)
    version = leased.get_study(study.id).version

    renewed = leased.heartbeat_trial(study.id, trial.id)

    assert aged.heartbeat_at is not None and renewed.heartbeat_at is not None
    assert renewed.heartbeat_at > aged.heartbeat_at
    assert renewed.lease_expires_at == renewed.heartbeat_at + timedelta(seconds=LEASE_SECONDS)
    assert renewed.status == "pending"
    assert leased.get_study(study.id).version == version
    assert leased.expire_trials(study.id) == ()
    assert leased.get_trial(study.id, trial.id) == renewed


def test_a_heartbeat_after_the_lease_is_refused_and_the_expiry_is_stored(
    leased: SQLStorage, database_url: str
) -> None:
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)
    age(database_url, trial)

    with pytest.raises(ConflictError) as caught:
        leased.heartbeat_trial(study.id, trial.id)

    assert caught.value.code == "trial_expired"
    assert trial.id in caught.value.message and "60 s" in caught.value.message
    stored = leased.get_trial(study.id, trial.id)
    assert (stored.status, stored.failure_reason) == ("failed", "lease_expired")
    with pytest.raises(ConflictError) as again:  # and it stays expired
        leased.heartbeat_trial(study.id, trial.id)
    assert again.value.code == "trial_expired"


@pytest.mark.parametrize(
    ("status", "values"), [("completed", {"cost": 1.0}), ("failed", None)], ids=["values", "failed"]
)
def test_a_late_tell_is_a_clear_conflict(
    leased: SQLStorage, database_url: str, status: str, values: dict[str, float] | None
) -> None:
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)
    age(database_url, trial)

    with pytest.raises(ConflictError) as caught:
        leased.finish_trial(study.id, trial.id, status, values)  # type: ignore[arg-type]

    assert caught.value.code == "trial_expired"
    message = caught.value.message
    assert f"trial {trial.id} (number 0) expired" in message
    assert "lease of 60 s" in message and "ask for a new trial" in message
    stored = leased.get_trial(study.id, trial.id)  # the expiry was committed
    assert (stored.status, stored.failure_reason, stored.values) == (
        "failed",
        "lease_expired",
        None,
    )
    with pytest.raises(ConflictError):
        leased.finish_trial(study.id, trial.id, status, values)  # type: ignore[arg-type]


def test_a_finished_trial_takes_no_heartbeat(leased: SQLStorage) -> None:
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)
    leased.finish_trial(study.id, trial.id, "completed", {"cost": 2.0})

    with pytest.raises(ConflictError) as caught:
        leased.heartbeat_trial(study.id, trial.id)

    assert caught.value.code == "trial_finished"
    with pytest.raises(NotFoundError):
        leased.heartbeat_trial(study.id, "0" * 32)


def test_a_retried_ask_never_returns_an_expired_trial(
    leased: SQLStorage, database_url: str
) -> None:
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)
    age(database_url, trial)

    # Not marked yet, but already not the worker's pending trial.
    assert leased.get_trial(study.id, trial.id).status == "pending"
    assert leased.pending_trials_of(study.id, "w") == ()
    (fresh,), created = leased.insert_asked_trials(study.id, [make_policy(0.1)], "w", None)

    assert created and fresh.id != trial.id and fresh.number == 1
    assert leased.get_trial(study.id, trial.id).failure_reason == "lease_expired"
    assert leased.pending_trials_of(study.id, "w") == (fresh,)
    assert leased.get_study(study.id).n_pending == 1


def test_writes_on_the_study_expire_its_stale_trials(leased: SQLStorage, database_url: str) -> None:
    study = leased.create_study(make_spec())
    stale = ask_one(leased, study.id, "gone")
    alive = ask_one(leased, study.id, "alive")
    age(database_url, stale)

    leased.finish_trial(study.id, alive.id, "completed", {"cost": 0.5})

    assert leased.get_trial(study.id, stale.id).failure_reason == "lease_expired"
    attached_study = leased.create_study(make_spec("attach"))
    stale_too = ask_one(leased, attached_study.id)
    age(database_url, stale_too)
    leased.attach_trial(attached_study.id, make_policy(), {"cost": 1.0})
    assert leased.get_trial(attached_study.id, stale_too.id).status == "failed"


def test_concurrent_sweeps_expire_each_trial_once(database_url: str) -> None:
    # Two replicas (storages with their own pools) sweeping at once, four threads each.
    with (
        SQLStorage(database_url, trial_lease_seconds=LEASE_SECONDS) as one,
        SQLStorage(database_url, trial_lease_seconds=LEASE_SECONDS) as two,
    ):
        study = one.create_study(make_spec())
        asked, _ = one.insert_asked_trials(study.id, [make_policy()] * 5, "w", None)
        for trial in asked:
            age(database_url, trial)
        version = one.get_study(study.id).version
        start = threading.Barrier(8)

        def sweep(index: int) -> list[str]:
            start.wait()
            return [t.id for t in (one if index % 2 else two).expire_trials()]

        with ThreadPoolExecutor(max_workers=8) as pool:
            swept = [trial_id for ids in pool.map(sweep, range(8)) for trial_id in ids]

        assert sorted(swept) == sorted(t.id for t in asked)  # each reported by one sweep
        assert one.get_study(study.id).version == version + 1
        assert all(t.failure_reason == "lease_expired" for t in two.list_trials(study.id))


def test_a_short_lease_runs_out_for_real(database_url: str) -> None:
    with SQLStorage(database_url, trial_lease_seconds=0.5) as storage:
        study = storage.create_study(make_spec())
        trial = ask_one(storage, study.id)
        deadline = time.monotonic() + 30.0
        expired: tuple[TrialRecord, ...] = ()
        while not expired:
            assert time.monotonic() < deadline, "the trial never expired"
            time.sleep(0.1)
            expired = storage.expire_trials(study.id)

        assert [t.id for t in expired] == [trial.id]
        assert expired[0].finished_at is not None and trial.heartbeat_at is not None
        # One clock: the expiry is stamped after the lease ran out on it.
        assert expired[0].finished_at >= trial.heartbeat_at + timedelta(seconds=0.5)


def test_a_lease_must_be_positive(database_url: str) -> None:
    with pytest.raises(InvalidInputError) as caught:
        SQLStorage(database_url, trial_lease_seconds=0.0)
    assert caught.value.field == "trial_lease_seconds"


def test_a_worker_asking_again_renews_its_pending_trials(
    leased: SQLStorage, database_url: str
) -> None:
    # A worker that crashed and asks again resumes its trial: the ask is a sign of life,
    # so the lease starts over instead of running out under the resumed evaluation.
    study = leased.create_study(make_spec())
    trial = ask_one(leased, study.id)
    age(database_url, trial, seconds=0.75 * LEASE_SECONDS)  # most of the lease used up
    aged = leased.get_trial(study.id, trial.id).heartbeat_at
    assert aged is not None

    (read,) = leased.pending_trials_of(study.id, "w")  # a plain read renews nothing
    assert read.heartbeat_at == aged
    (renewed,) = leased.pending_trials_of(study.id, "w", renew=True)
    assert renewed.id == trial.id and renewed.heartbeat_at is not None
    assert renewed.heartbeat_at > aged + timedelta(seconds=0.5 * LEASE_SECONDS)

    age(database_url, trial, seconds=0.75 * LEASE_SECONDS)
    (again,), created = leased.insert_asked_trials(study.id, [make_policy()], "w", None)
    assert not created and again.id == trial.id
    assert again.heartbeat_at is not None
    assert again.heartbeat_at > aged + timedelta(seconds=0.5 * LEASE_SECONDS)
    assert leased.get_trial(study.id, trial.id).heartbeat_at == again.heartbeat_at

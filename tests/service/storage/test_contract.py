"""The ``Storage`` contract, run against every backend (SQLite file and PostgreSQL).

Each test gets an empty, migrated database through the ``storage`` / ``database_url``
fixtures of ``tests/service/conftest.py``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sqlalchemy import create_engine, text
from sqlalchemy.pool import NullPool

from gmmbo.client.schema import GMMPolicy, StudyPublic, TrialPublic
from gmmbo.service.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    StaleStateError,
)
from gmmbo.service.storage import IdempotencyKey, SQLStorage, Storage, StudyRecord, TrialRecord
from tests.service.storage.storage_factories import make_policy, make_spec

UNKNOWN_ID = "0" * 32
ANY_KEY = IdempotencyKey(key="k", owner=None, route="tell", fingerprint="f" * 64)


def count_rows(url: str, table: str) -> int:
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as connection:
            return int(connection.execute(text(f"SELECT count(*) FROM {table}")).scalar_one())
    finally:
        engine.dispose()


# ------------------------------------------------------------------------------- studies


def test_created_study_reads_back_equal(storage: Storage) -> None:
    spec = make_spec()
    created = storage.create_study(spec, owner="alice")

    assert len(created.id) == 32 and int(created.id, 16) >= 0
    assert (created.version, created.n_trials, created.n_completed, created.n_pending) == (
        0,
        0,
        0,
        0,
    )
    assert created.owner == "alice"
    assert created.created_at.tzinfo is not None
    assert created.created_at.utcoffset() == UTC.utcoffset(None)
    assert created.model_state is None and created.model_state_version is None
    assert storage.get_study(created.id) == created
    assert created.spec_model() == spec


def test_study_to_public_matches_wire_schema(storage: Storage) -> None:
    spec = make_spec()
    study = storage.create_study(spec)
    storage.insert_asked_trials(study.id, [make_policy(), make_policy(0.1)], "w", None)

    public = storage.get_study(study.id).to_public()

    assert isinstance(public, StudyPublic)
    expected = {**spec.model_dump(), "id": study.id, "n_trials": 2, "n_completed": 0}
    # The public form lists every objective, also a single one given as ``objective``.
    expected["objectives"] = [spec.primary.model_dump()]
    assert public.model_dump(exclude={"created_at"}) == expected
    assert public.created_at == study.created_at


def test_list_studies_oldest_first_with_counts(storage: Storage) -> None:
    first = storage.create_study(make_spec("first"))
    second = storage.create_study(make_spec("second"))
    third = storage.create_study(make_spec("third"))
    asked, _ = storage.insert_asked_trials(second.id, [make_policy()] * 3, "w", None)
    storage.finish_trial(second.id, asked[0].id, "completed", {"cost": 1.0})
    storage.finish_trial(second.id, asked[1].id, "failed", None)

    listed = storage.list_studies()

    assert [study.id for study in listed] == [first.id, second.id, third.id]
    counts = {s.name: (s.n_trials, s.n_completed, s.n_pending, s.version) for s in listed}
    assert counts == {
        "first": (0, 0, 0, 0),
        "second": (3, 1, 1, 3),
        "third": (0, 0, 0, 0),
    }


def test_totals_count_studies_and_trials_by_status_of_every_owner(storage: Storage) -> None:
    assert storage.totals() == (0, {"pending": 0, "completed": 0, "failed": 0})
    mine = storage.create_study(make_spec("mine"), owner="alice")
    storage.create_study(make_spec("theirs"), owner="bob")
    asked, _ = storage.insert_asked_trials(mine.id, [make_policy()] * 3, "w", None)
    storage.finish_trial(mine.id, asked[0].id, "completed", {"cost": 1.0})
    storage.finish_trial(mine.id, asked[1].id, "failed", None)
    storage.attach_trial(mine.id, make_policy(), {"cost": 2.0})

    totals = storage.totals()

    assert totals.studies == 2
    assert totals.trials == {"pending": 1, "completed": 2, "failed": 1}


def test_owners_see_only_their_studies(storage: Storage) -> None:
    alices = storage.create_study(make_spec("a"), owner="alice")
    bobs = storage.create_study(make_spec("b"), owner="bob")
    unowned = storage.create_study(make_spec("n"))

    assert storage.get_study(alices.id, owner="alice") == alices
    with pytest.raises(NotFoundError) as caught:
        storage.get_study(alices.id, owner="bob")
    assert caught.value.resource == "study" and caught.value.resource_id == alices.id
    with pytest.raises(NotFoundError):
        storage.get_study(unowned.id, owner="alice")
    assert [s.id for s in storage.list_studies(owner="alice")] == [alices.id]
    assert [s.id for s in storage.list_studies(owner="carol")] == []
    # No owner: the service runs without API keys and sees everything.
    assert [s.id for s in storage.list_studies()] == [alices.id, bobs.id, unowned.id]

    with pytest.raises(NotFoundError):
        storage.delete_study(alices.id, owner="bob")
    assert storage.get_study(alices.id) == alices


def test_delete_study_removes_it_and_cascades_to_its_trials(
    storage: Storage, database_url: str
) -> None:
    doomed = storage.create_study(make_spec("doomed"))
    kept = storage.create_study(make_spec("kept"))
    storage.insert_asked_trials(doomed.id, [make_policy()] * 3, "w", None)
    storage.attach_trial(doomed.id, make_policy(), {"cost": 2.0})
    storage.insert_asked_trials(kept.id, [make_policy()] * 2, "w", None)
    assert count_rows(database_url, "trials") == 6

    storage.delete_study(doomed.id, owner=None)

    with pytest.raises(NotFoundError):
        storage.get_study(doomed.id)
    with pytest.raises(NotFoundError):
        storage.delete_study(doomed.id)
    assert [s.id for s in storage.list_studies()] == [kept.id]
    assert count_rows(database_url, "trials") == 2
    assert len(storage.list_trials(kept.id)) == 2


# -------------------------------------------------------------------------- not found


UNKNOWN_STUDY_CALLS: dict[str, Callable[[Storage], object]] = {
    "get_study": lambda s: s.get_study(UNKNOWN_ID),
    "delete_study": lambda s: s.delete_study(UNKNOWN_ID),
    "list_trials": lambda s: s.list_trials(UNKNOWN_ID),
    "get_trial": lambda s: s.get_trial(UNKNOWN_ID, UNKNOWN_ID),
    "snapshot": lambda s: s.snapshot(UNKNOWN_ID),
    "pending_trials_of": lambda s: s.pending_trials_of(UNKNOWN_ID, "w"),
    "insert_asked_trials": lambda s: s.insert_asked_trials(UNKNOWN_ID, [make_policy()], "w", 0),
    "attach_trial": lambda s: s.attach_trial(UNKNOWN_ID, make_policy(), {"cost": 1.0}),
    "finish_trial": lambda s: s.finish_trial(UNKNOWN_ID, UNKNOWN_ID, "failed", None),
    "save_model_state": lambda s: s.save_model_state(UNKNOWN_ID, {"a": 1}, 0),
    "heartbeat_trial": lambda s: s.heartbeat_trial(UNKNOWN_ID, UNKNOWN_ID),
    "expire_trials": lambda s: s.expire_trials(UNKNOWN_ID),
    "finish_trial-keyed": lambda s: s.finish_trial(
        UNKNOWN_ID, UNKNOWN_ID, "failed", None, idempotency_key=ANY_KEY
    ),
    "attach_trial-keyed": lambda s: s.attach_trial(
        UNKNOWN_ID, make_policy(), {"cost": 1.0}, idempotency_key=ANY_KEY
    ),
}


@pytest.mark.parametrize("operation", sorted(UNKNOWN_STUDY_CALLS))
def test_unknown_study_is_not_found(storage: Storage, operation: str) -> None:
    storage.create_study(make_spec())  # something else exists

    with pytest.raises(NotFoundError) as caught:
        UNKNOWN_STUDY_CALLS[operation](storage)

    assert caught.value.code == "not_found"
    assert caught.value.resource == "study"


def test_unknown_trial_and_trial_of_another_study_are_not_found(storage: Storage) -> None:
    study = storage.create_study(make_spec("one"))
    other = storage.create_study(make_spec("two"))
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)

    for study_id, trial_id in [(study.id, UNKNOWN_ID), (other.id, trial.id)]:
        with pytest.raises(NotFoundError) as caught:
            storage.get_trial(study_id, trial_id)
        assert caught.value.resource == "trial"
        with pytest.raises(NotFoundError):
            storage.finish_trial(study_id, trial_id, "completed", {"cost": 1.0})

    assert storage.get_trial(study.id, trial.id).status == "pending"
    assert storage.get_study(other.id).version == 0


# --------------------------------------------------------------------------- numbering


def test_numbers_are_consecutive_across_asks_and_attaches(storage: Storage) -> None:
    study = storage.create_study(make_spec())

    first, _ = storage.insert_asked_trials(study.id, [make_policy()] * 3, "w1", None)
    attached = storage.attach_trial(study.id, make_policy(), {"cost": 0.5}).trial
    second, _ = storage.insert_asked_trials(study.id, [make_policy()] * 2, "w2", None)

    assert [t.number for t in first] == [0, 1, 2]
    assert attached.number == 3
    assert [t.number for t in second] == [4, 5]
    assert [t.number for t in storage.list_trials(study.id)] == list(range(6))
    assert len({t.id for t in storage.list_trials(study.id)}) == 6
    assert storage.get_study(study.id).n_trials == 6


def test_concurrent_threads_number_trials_without_gaps(storage: Storage) -> None:
    n_threads, inserts_per_thread = 8, 10
    study = storage.create_study(make_spec())
    start = threading.Barrier(n_threads)

    def ask_repeatedly(thread_index: int) -> list[int]:
        start.wait()
        numbers: list[int] = []
        for _ in range(inserts_per_thread):
            # Anonymous asks never count as retries, so every call inserts.
            trials, created = storage.insert_asked_trials(study.id, [make_policy()], None, None)
            assert created
            numbers.extend(t.number for t in trials)
        return numbers

    with ThreadPoolExecutor(max_workers=n_threads) as pool:
        per_thread = list(pool.map(ask_repeatedly, range(n_threads)))

    total = n_threads * inserts_per_thread
    assert sorted(n for numbers in per_thread for n in numbers) == list(range(total))
    for numbers in per_thread:
        assert numbers == sorted(numbers)  # each thread's inserts come later and later
    final = storage.get_study(study.id)
    assert (final.n_trials, final.version, final.n_pending) == (total, total, total)
    assert [t.number for t in storage.list_trials(study.id)] == list(range(total))


def _ask_from_process(
    url: str, study_id: str, process_index: int, inserts: int, start: Any
) -> None:
    """Body of one worker process: its own engine, ``inserts`` asks of two trials each."""
    with SQLStorage(url) as storage:
        start.wait()
        for insert_index in range(inserts):
            worker_id = f"process-{process_index}-insert-{insert_index}"
            storage.insert_asked_trials(
                study_id, [make_policy(), make_policy(0.1)], worker_id, None
            )


def test_concurrent_processes_number_trials_without_gaps(
    storage: Storage, database_url: str
) -> None:
    n_processes, inserts_per_process = 4, 10
    study = storage.create_study(make_spec())
    context = multiprocessing.get_context("spawn")
    start = context.Event()
    processes = [
        context.Process(
            target=_ask_from_process,
            args=(database_url, study.id, index, inserts_per_process, start),
        )
        for index in range(n_processes)
    ]
    for process in processes:
        process.start()
    start.set()
    for process in processes:
        process.join(timeout=120)
    assert [process.exitcode for process in processes] == [0] * n_processes

    trials = storage.list_trials(study.id)
    total = 2 * n_processes * inserts_per_process
    assert [t.number for t in trials] == list(range(total))
    by_worker: dict[str | None, list[int]] = {}
    for trial in trials:
        by_worker.setdefault(trial.worker_id, []).append(trial.number)
    assert len(by_worker) == n_processes * inserts_per_process
    for numbers in by_worker.values():
        assert numbers[1] == numbers[0] + 1  # one insert's trials are consecutive
    final = storage.get_study(study.id)
    assert (final.n_trials, final.version) == (total, n_processes * inserts_per_process)


# ---------------------------------------------------------------------------------- asks


def test_retried_ask_returns_the_pending_trials_and_inserts_nothing(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    first, created = storage.insert_asked_trials(
        study.id, [make_policy(), make_policy(0.1)], "worker-1", expected_version=0
    )
    assert created
    after_first = storage.get_study(study.id)

    # A retry: even with a stale expected version and a different request, nothing new.
    retried, created_again = storage.insert_asked_trials(
        study.id, [make_policy(0.2)] * 3, "worker-1", expected_version=0
    )

    assert not created_again
    assert retried == first
    assert storage.get_study(study.id) == after_first
    assert storage.pending_trials_of(study.id, "worker-1") == first

    # Another worker gets new trials; the first gets new ones once its own are finished.
    others, other_created = storage.insert_asked_trials(study.id, [make_policy()], "worker-2", 1)
    assert other_created and [t.number for t in others] == [2]
    storage.finish_trial(study.id, first[0].id, "completed", {"cost": 1.0})
    (remaining,), created_again = storage.insert_asked_trials(
        study.id, [make_policy()], "worker-1", None
    )
    assert not created_again and remaining.id == first[1].id
    storage.finish_trial(study.id, first[1].id, "failed", None)
    fresh, created_fresh = storage.insert_asked_trials(study.id, [make_policy()], "worker-1", None)
    assert created_fresh and [t.number for t in fresh] == [3]


def test_asked_trials_are_pending_with_policy_and_worker(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    policy = make_policy(0.05)

    (trial,), _ = storage.insert_asked_trials(study.id, [policy], "w", None)

    assert (trial.status, trial.source, trial.worker_id, trial.values) == (
        "pending",
        "ask",
        "w",
        None,
    )
    assert trial.finished_at is None and trial.heartbeat_at is not None
    assert trial.study_id == study.id
    public = trial.to_public()
    assert isinstance(public, TrialPublic)
    assert public.policy == GMMPolicy.model_validate(policy)
    assert storage.get_trial(study.id, trial.id) == trial


def test_pending_trials_of_lists_only_that_workers_pending_trials(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    mine, _ = storage.insert_asked_trials(study.id, [make_policy()] * 2, "me", None)
    storage.insert_asked_trials(study.id, [make_policy()], "you", None)
    storage.insert_asked_trials(study.id, [make_policy()], None, None)
    storage.finish_trial(study.id, mine[0].id, "completed", {"cost": 3.0})

    assert [t.id for t in storage.pending_trials_of(study.id, "me")] == [mine[1].id]
    assert storage.pending_trials_of(study.id, "nobody") == ()


def test_stale_expected_version_raises_and_inserts_nothing(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    storage.insert_asked_trials(study.id, [make_policy()], "w1", expected_version=0)

    with pytest.raises(StaleStateError) as caught:
        storage.insert_asked_trials(study.id, [make_policy()], "w2", expected_version=0)

    assert (caught.value.expected_version, caught.value.current_version) == (0, 1)
    assert caught.value.code == "stale_state"
    assert storage.get_study(study.id).n_trials == 1
    assert storage.pending_trials_of(study.id, "w2") == ()
    trials, created = storage.insert_asked_trials(
        study.id, [make_policy()], "w2", expected_version=1
    )
    assert created and [t.number for t in trials] == [1]


def test_expected_n_trials_ignores_finishes_but_not_new_trials(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    (first,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w1", None)
    # A tell between the caller's read and its insert changes no trial count: not stale.
    storage.finish_trial(study.id, first.id, "completed", {"cost": 1.0})
    trials, created = storage.insert_asked_trials(
        study.id, [make_policy(0.1)], "w2", None, expected_n_trials=1
    )
    assert created and [t.number for t in trials] == [1]
    # A trial attached or asked since the read is: the caller must recompute.
    storage.attach_trial(study.id, make_policy(0.2), {"cost": 2.0})
    with pytest.raises(StaleStateError):
        storage.insert_asked_trials(study.id, [make_policy(0.3)], "w3", None, expected_n_trials=2)
    assert storage.pending_trials_of(study.id, "w3") == ()
    assert storage.get_study(study.id).n_trials == 3


@pytest.mark.parametrize(
    ("policies", "worker_id", "field"),
    [
        ([], "w", "policies"),
        ([{"weights": [float("nan")]}], "w", "policies[0]"),
        ([make_policy()], "", "worker_id"),
        ([make_policy()], "x" * 129, "worker_id"),
    ],
)
def test_invalid_ask_is_refused_before_writing(
    storage: Storage, policies: list[dict[str, Any]], worker_id: str, field: str
) -> None:
    study = storage.create_study(make_spec())

    with pytest.raises(InvalidInputError) as caught:
        storage.insert_asked_trials(study.id, policies, worker_id, None)

    assert caught.value.field == field
    assert storage.get_study(study.id) == study


# ------------------------------------------------------------------------------- finish


def test_finish_completes_a_trial_and_bumps_the_version(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)

    finished, replayed = storage.finish_trial(
        study.id, trial.id, "completed", {"cost": 0.25, "time": 3}
    )

    assert finished.status == "completed" and not replayed
    assert finished.values == {"cost": 0.25, "time": 3}
    assert finished.finished_at is not None and finished.finished_at >= trial.created_at
    assert (finished.id, finished.number, finished.policy) == (trial.id, 0, trial.policy)
    assert storage.get_trial(study.id, trial.id) == finished
    after = storage.get_study(study.id)
    assert (after.version, after.n_completed, after.n_pending) == (2, 1, 0)


def test_repeated_identical_finish_returns_the_stored_trial(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    (done, broken), _ = storage.insert_asked_trials(study.id, [make_policy()] * 2, "w", None)
    completed = storage.finish_trial(study.id, done.id, "completed", {"cost": 0.1}).trial
    failed = storage.finish_trial(study.id, broken.id, "failed", None).trial
    version = storage.get_study(study.id).version

    # Without an Idempotency-Key nothing is a replay: the trial is simply as stored.
    again = storage.finish_trial(study.id, done.id, "completed", {"cost": 0.1})
    assert again == (completed, False)
    assert storage.finish_trial(study.id, broken.id, "failed", None) == (failed, False)
    assert storage.get_study(study.id).version == version


@pytest.mark.parametrize(
    ("first", "second"),
    [
        (("completed", {"cost": 0.1}), ("completed", {"cost": 0.2})),
        (("completed", {"cost": 0.1}), ("completed", {"cost": 0.1, "extra": 1.0})),
        (("completed", {"cost": 0.1}), ("failed", None)),
        (("failed", None), ("completed", {"cost": 0.1})),
    ],
    ids=["other-value", "other-metrics", "completed-then-failed", "failed-then-completed"],
)
def test_a_different_finish_of_a_finished_trial_conflicts(
    storage: Storage,
    first: tuple[Any, dict[str, float] | None],
    second: tuple[Any, dict[str, float] | None],
) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)
    stored = storage.finish_trial(study.id, trial.id, *first).trial

    with pytest.raises(ConflictError) as caught:
        storage.finish_trial(study.id, trial.id, *second)

    assert caught.value.code == "trial_finished"
    assert storage.get_trial(study.id, trial.id) == stored
    assert storage.get_study(study.id).version == 2


@pytest.mark.parametrize(
    ("status", "values", "field"),
    [
        ("completed", None, "values"),
        ("completed", {}, "values"),
        ("completed", {"cost": float("nan")}, "values"),
        ("completed", {"cost": float("inf")}, "values"),
        ("completed", {"cost": "low"}, "values"),
        ("failed", {"cost": 1.0}, "values"),
        ("abandoned", None, "status"),
    ],
)
def test_invalid_finish_is_refused_and_leaves_the_trial_pending(
    storage: Storage, status: Any, values: Any, field: str
) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)

    with pytest.raises(InvalidInputError) as caught:
        storage.finish_trial(study.id, trial.id, status, values)

    assert caught.value.field == field
    assert storage.get_trial(study.id, trial.id) == trial


# ------------------------------------------------------------------------------- attach


def test_attach_adds_a_completed_trial(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    policy = make_policy(0.2)

    attached = storage.attach_trial(study.id, policy, {"cost": 4.5}).trial

    assert (attached.number, attached.status, attached.source, attached.worker_id) == (
        0,
        "completed",
        "attach",
        None,
    )
    assert attached.values == {"cost": 4.5}
    assert attached.finished_at is not None and attached.heartbeat_at is None
    assert attached.to_public().policy == GMMPolicy.model_validate(policy)
    assert storage.list_trials(study.id) == (attached,)
    after = storage.get_study(study.id)
    assert (after.version, after.n_trials, after.n_completed) == (1, 1, 1)


# -------------------------------------------------------------------------- model state


def test_model_state_round_trip(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    storage.attach_trial(study.id, make_policy(), {"cost": 1.0})
    storage.attach_trial(study.id, make_policy(0.1), {"cost": 2.0})
    state = {"lengthscales": [0.5, 1.25], "outputscale": 2.0, "nested": {"noise": 1e-4}}

    assert storage.save_model_state(study.id, state, data_version=2)

    saved = storage.get_study(study.id)
    assert saved.model_state == {
        "lengthscales": (0.5, 1.25),
        "outputscale": 2.0,
        "nested": {"noise": 1e-4},
    }
    assert saved.model_state_version == 2
    assert saved.version == 2  # saving a model does not touch the trials' version


def test_an_older_model_state_never_replaces_a_newer_one(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    for shift in (0.0, 0.1, 0.2):
        storage.attach_trial(study.id, make_policy(shift), {"cost": shift})
    assert storage.save_model_state(study.id, {"fit": "new"}, data_version=3)

    assert not storage.save_model_state(study.id, {"fit": "old"}, data_version=1)
    assert storage.save_model_state(study.id, {"fit": "same-data"}, data_version=3)

    saved = storage.get_study(study.id)
    assert (saved.model_state, saved.model_state_version) == ({"fit": "same-data"}, 3)


@pytest.mark.parametrize(
    ("state", "data_version", "field"),
    [
        ({"a": 1.0}, 2, "data_version"),
        ({"a": 1.0}, -1, "data_version"),
        ({"a": float("nan")}, 0, "state"),
    ],
)
def test_invalid_model_state_is_refused(
    storage: Storage, state: dict[str, Any], data_version: int, field: str
) -> None:
    study = storage.create_study(make_spec())
    storage.attach_trial(study.id, make_policy(), {"cost": 1.0})

    with pytest.raises(InvalidInputError) as caught:
        storage.save_model_state(study.id, state, data_version)

    assert caught.value.field == field
    assert storage.get_study(study.id).model_state is None


# ---------------------------------------------------------------------------- snapshots


def test_snapshot_reads_study_and_trials_consistently(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    asked, _ = storage.insert_asked_trials(study.id, [make_policy()] * 3, "w", None)
    storage.finish_trial(study.id, asked[1].id, "completed", {"cost": 1.0})
    storage.attach_trial(study.id, make_policy(), {"cost": 0.5})

    snapshot = storage.snapshot(study.id)
    study_then, trials = snapshot  # unpacks as (study, trials)

    assert study_then == snapshot.study == storage.get_study(study.id)
    assert trials == storage.list_trials(study.id)
    assert [t.number for t in trials] == [0, 1, 2, 3]
    assert study_then.n_trials == len(trials)
    assert study_then.n_completed == sum(t.status == "completed" for t in trials)
    assert study_then.n_pending == sum(t.status == "pending" for t in trials)


def test_trial_states_are_the_snapshot_without_policies(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    asked, _ = storage.insert_asked_trials(study.id, [make_policy()] * 3, "w", None)
    storage.finish_trial(study.id, asked[1].id, "completed", {"cost": 1.0})
    storage.finish_trial(study.id, asked[2].id, "failed", None)
    storage.attach_trial(study.id, make_policy(), {"cost": 0.5})

    states = storage.trial_states(study.id)
    snapshot = storage.snapshot(study.id)
    assert states.study == snapshot.study
    assert [(s.id, s.status) for s in states.trials] == [(t.id, t.status) for t in snapshot.trials]
    assert [s.status for s in states.trials] == ["pending", "completed", "failed", "completed"]
    with pytest.raises(NotFoundError):
        storage.trial_states("no-such-study")


def test_records_are_immutable_snapshots(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    policy = make_policy()
    (trial,), _ = storage.insert_asked_trials(study.id, [policy], "w", None)
    before = storage.snapshot(study.id)

    with pytest.raises(dataclasses.FrozenInstanceError):
        trial.status = "completed"  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        before.study.version = 99  # type: ignore[misc]
    with pytest.raises(TypeError):
        trial.policy["weights"] = [1.0]  # type: ignore[index]
    with pytest.raises(TypeError):
        trial.policy["means"][0][0] = 9.0
    with pytest.raises(TypeError):
        study.spec["space"]["n_dims"] = 5
    # The caller's own objects are copied: changing them afterwards changes nothing stored.
    policy["weights"][0] = 0.9
    storage.finish_trial(study.id, trial.id, "completed", {"cost": 1.0})

    assert before.trials[0].status == "pending" and before.study.version == 1
    assert before.trials[0] == trial
    stored = storage.get_trial(study.id, trial.id)
    assert stored.policy["weights"] == (0.25, 0.75)


def test_public_models_from_records_are_independent_copies(storage: Storage) -> None:
    study = storage.create_study(make_spec())
    (trial,), _ = storage.insert_asked_trials(study.id, [make_policy()], "w", None)

    public = trial.to_public()
    public.policy.weights[0] = 0.5
    spec = study.spec_model()
    spec.space.n_dims = 9

    assert trial.to_public().policy.weights == [0.25, 0.75]
    assert study.spec_model().space.n_dims == 2


# ---------------------------------------------------------------------------- durability


def test_data_survives_reopening_the_storage(database_url: str) -> None:
    with SQLStorage(database_url) as first:
        study = first.create_study(make_spec(), owner="alice")
        asked, _ = first.insert_asked_trials(study.id, [make_policy()] * 2, "w", None)
        first.finish_trial(study.id, asked[0].id, "completed", {"cost": 0.125})
        first.attach_trial(study.id, make_policy(0.3), {"cost": 0.5})
        first.save_model_state(study.id, {"lengthscales": [1.0, 2.0]}, data_version=3)
        study_before, trials_before = first.snapshot(study.id)

    with SQLStorage(database_url) as reopened:
        assert reopened.snapshot(study.id) == (study_before, trials_before)
        assert reopened.get_study(study.id, owner="alice").model_state == {
            "lengthscales": (1.0, 2.0)
        }
        # Numbering and versions continue where they stopped.
        (next_trial,), _ = reopened.insert_asked_trials(study.id, [make_policy()], "v", 3)
        assert next_trial.number == 3


# ----------------------------------------------------------------------------- property


OPERATIONS = st.lists(
    st.sampled_from(["ask", "ask-again", "attach", "complete", "fail", "retell"]), max_size=12
)


@settings(
    max_examples=20,
    deadline=None,
    # Each example works in a study of its own, so sharing the database is harmless.
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(operations=OPERATIONS)
def test_any_sequence_of_operations_keeps_the_invariants(
    storage: Storage, operations: list[str]
) -> None:
    study = storage.create_study(make_spec())
    expected_version = 0
    pending: list[TrialRecord] = []
    finished: list[TrialRecord] = []
    for operation in operations:
        if operation in ("ask", "ask-again"):
            trials, created = storage.insert_asked_trials(
                study.id, [make_policy()] * 2, "worker", expected_version
            )
            assert created == (not pending)
            if created:
                pending = list(trials)
                expected_version += 1
            else:
                assert list(trials) == pending
        elif operation == "attach":
            storage.attach_trial(study.id, make_policy(), {"cost": 1.0})
            expected_version += 1
        elif operation in ("complete", "fail") and pending:
            trial = pending.pop(0)
            if operation == "complete":
                finished.append(
                    storage.finish_trial(study.id, trial.id, "completed", {"c": 1.0}).trial
                )
            else:
                finished.append(storage.finish_trial(study.id, trial.id, "failed", None).trial)
            expected_version += 1
        elif operation == "retell" and finished:
            again = finished[-1]
            retold = storage.finish_trial(study.id, again.id, again.status, again.values)  # type: ignore[arg-type]
            assert retold.trial == again

    current: StudyRecord = storage.get_study(study.id)
    trials = storage.list_trials(study.id)
    assert current.version == expected_version
    assert [t.number for t in trials] == list(range(current.n_trials))
    assert current.n_pending == len(pending) == sum(t.status == "pending" for t in trials)
    assert all(storage.get_trial(study.id, t.id) == t for t in finished)

"""Finding studies by name (``list_studies(name=...)``) and ``create_or_load_study``, on
every backend: the oldest study of a name is found again, owners keep their own, and
workers that start together get one study between them."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from gmmbo.service.storage import SQLStorage, Storage
from tests.service.storage.storage_factories import make_policy, make_spec

WORKERS = 8


def test_list_studies_by_name_keeps_only_that_name_oldest_first(storage: Storage) -> None:
    first = storage.create_study(make_spec("reach"))
    storage.create_study(make_spec("other"))
    second = storage.create_study(make_spec("reach"))
    storage.insert_asked_trials(second.id, [make_policy()], "w", None)

    named = storage.list_studies(name="reach")

    assert [s.id for s in named] == [first.id, second.id]
    assert [s.n_trials for s in named] == [0, 1]  # the counts are the studies' own
    assert storage.list_studies(name="nothing") == ()
    assert len(storage.list_studies()) == 3


def test_list_studies_by_name_sees_only_the_owners_studies(storage: Storage) -> None:
    alices = storage.create_study(make_spec("reach"), owner="alice")
    storage.create_study(make_spec("reach"), owner="bob")

    assert [s.id for s in storage.list_studies("alice", name="reach")] == [alices.id]
    assert len(storage.list_studies(name="reach")) == 2  # no keys: every study


def test_create_or_load_creates_once_then_finds_the_oldest(storage: Storage) -> None:
    created, was_created = storage.create_or_load_study(make_spec("reach"))
    again, created_again = storage.create_or_load_study(make_spec("reach", n_initial=9))

    assert was_created and not created_again
    assert again.id == created.id
    assert again.spec_model().n_initial == 4  # as stored: comparing is the caller's job
    storage.create_study(make_spec("reach"))  # a later duplicate made without the option
    assert storage.create_or_load_study(make_spec("reach"))[0].id == created.id


def test_create_or_load_keeps_owners_apart(storage: Storage) -> None:
    alices, _ = storage.create_or_load_study(make_spec("reach"), owner="alice")
    bobs, bob_created = storage.create_or_load_study(make_spec("reach"), owner="bob")

    assert bob_created and bobs.id != alices.id
    assert storage.create_or_load_study(make_spec("reach"), owner="alice")[0].id == alices.id


def test_workers_that_start_together_get_one_study(database_url: str) -> None:
    """Eight threads, each with its own connection, ask at the same moment: one creates the
    study, the others find it (on PostgreSQL the advisory lock serialises them, on SQLite
    the write lock of BEGIN IMMEDIATE)."""
    start = threading.Barrier(WORKERS)
    with SQLStorage(database_url) as storage:

        def one(_: int) -> tuple[str, bool]:
            start.wait()
            study, created = storage.create_or_load_study(make_spec("together"))
            return study.id, created

        with ThreadPoolExecutor(WORKERS) as pool:
            results = list(pool.map(one, range(WORKERS)))
        assert len({study_id for study_id, _ in results}) == 1
        assert sum(created for _, created in results) == 1
        assert len(storage.list_studies(name="together")) == 1

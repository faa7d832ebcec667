"""API keys in the storage contract, on every backend: attached to owners by digest, listed,
revoked for good, imported once however many replicas import them at once."""

from __future__ import annotations

import hashlib
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from gmmbo.service.errors import ConflictError, InvalidInputError, NotFoundError
from gmmbo.service.storage import ApiKeyRecord, SQLStorage
from tests.service.storage.test_contract import count_rows


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def test_a_key_is_found_by_its_digest_and_listed_by_owner(storage: SQLStorage) -> None:
    first = storage.add_api_key("alice", digest("one"), label="laptop")
    second = storage.add_api_key("alice", digest("two"))
    other = storage.add_api_key("bob", digest("three"))

    assert storage.find_api_key(digest("one")) == first
    assert storage.find_api_key(digest("four")) is None
    assert (first.owner, first.label, first.revoked_at) == ("alice", "laptop", None)
    assert storage.list_api_keys("alice") == (first, second)
    assert storage.list_api_keys() == (first, second, other)
    assert storage.list_api_keys("carol") == ()


def test_a_known_digest_is_refused_unless_exist_ok(storage: SQLStorage) -> None:
    stored = storage.add_api_key("alice", digest("one"))

    with pytest.raises(ConflictError) as caught:
        storage.add_api_key("bob", digest("one"))

    assert caught.value.code == "api_key_exists"
    # exist_ok returns the stored key as it is: another owner does not take it over.
    assert storage.add_api_key("bob", digest("one"), exist_ok=True) == stored


def test_revoking_keeps_the_key_revoked_from_the_first_time_on(storage: SQLStorage) -> None:
    key = storage.add_api_key("alice", digest("one"))

    revoked = storage.revoke_api_key(key.id)
    again = storage.revoke_api_key(key.id)
    imported = storage.add_api_key("alice", digest("one"), exist_ok=True)

    assert revoked.revoked_at is not None and revoked.revoked_at >= key.created_at
    assert again == revoked == imported == storage.find_api_key(digest("one"))
    with pytest.raises(NotFoundError) as caught:
        storage.revoke_api_key("0" * 32)
    assert caught.value.resource == "api_key"
    with pytest.raises(NotFoundError):
        storage.revoke_api_key("not an id")


@pytest.mark.parametrize(
    ("owner", "key_digest", "label", "field"),
    [
        ("", digest("k"), None, "owner"),
        ("o" * 129, digest("k"), None, "owner"),
        ("alice", "not-hex", None, "digest"),
        ("alice", digest("k").upper(), None, "digest"),
        ("alice", digest("k"), "l" * 201, "label"),
    ],
    ids=["empty-owner", "long-owner", "not-hex", "upper-case", "long-label"],
)
def test_malformed_keys_are_refused_naming_the_field(
    storage: SQLStorage,
    database_url: str,
    owner: str,
    key_digest: str,
    label: str | None,
    field: str,
) -> None:
    with pytest.raises(InvalidInputError) as caught:
        storage.add_api_key(owner, key_digest, label=label)

    assert caught.value.field == field
    assert count_rows(database_url, "api_keys") == 0


def test_replicas_importing_one_key_at_once_store_it_once(database_url: str) -> None:
    with SQLStorage(database_url) as one, SQLStorage(database_url) as two:
        start = threading.Barrier(6)

        def add(index: int) -> ApiKeyRecord:
            start.wait()
            storage = one if index % 2 else two
            return storage.add_api_key("alice", digest("configured"), exist_ok=True)

        with ThreadPoolExecutor(max_workers=6) as pool:
            records = list(pool.map(add, range(6)))

    assert len({r.id for r in records}) == 1
    assert count_rows(database_url, "api_keys") == 1

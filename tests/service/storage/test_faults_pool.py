"""A storage whose every pooled connection is taken (stuck on a database that stopped
answering, say) answers 503 ``database_busy`` after its pool timeout, not a 500, and serves
again once a connection is back (issue 12, faults)."""

from __future__ import annotations

import pytest
from sqlalchemy import Connection
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from gmmbo.service.errors import InvalidInputError, UnavailableError
from gmmbo.service.storage import SQLStorage


def test_an_exhausted_pool_is_503_database_busy_and_passes(database_url: str) -> None:
    with SQLStorage(database_url, pool_timeout=0.2) as storage:
        held: list[Connection] = []
        try:
            with pytest.raises(PoolTimeoutError):  # take every connection the pool has
                for _ in range(100):
                    held.append(storage.engine.connect())
            assert held

            with pytest.raises(UnavailableError) as raised:
                storage.list_studies()
            assert raised.value.code == "database_busy"
            assert "connections" in raised.value.message
        finally:
            for connection in held:
                connection.close()
        assert storage.list_studies() == ()


def test_the_pool_timeout_must_be_positive(database_url: str) -> None:
    with pytest.raises(InvalidInputError, match="pool_timeout"):
        SQLStorage(database_url, pool_timeout=0)

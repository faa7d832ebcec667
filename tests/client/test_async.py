"""``AsyncClient`` against the real service: the same calls, errors and retries as ``Client``
(they share their logic; these tests prove the async sending around it)."""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Awaitable, Callable
from typing import TypeVar

import httpx
import pytest

from gmmbo.client import (
    AsyncClient,
    Client,
    ConflictError,
    InvalidInputError,
    NetworkError,
    NotFoundError,
    UnauthorizedError,
)
from gmmbo.client.schema import StudyPublic
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY, FAST_RETRIES, cost_of, tiny_policy, tiny_space
from tests.client.transports import AsyncDropResponse, AsyncFakeStatus, on

T = TypeVar("T")


def run(factory: Callable[[], Awaitable[T]]) -> T:
    return asyncio.run(factory())  # type: ignore[arg-type]


def _client(
    service: LocalService, transport: httpx.AsyncBaseTransport | None = None
) -> AsyncClient:
    return AsyncClient(service.url, api_key=API_KEY, retries=FAST_RETRIES, transport=transport)


def test_the_async_client_has_the_sync_clients_methods() -> None:
    public = {n for n in dir(Client) if not n.startswith("_")} - {"close"}
    assert public <= {n for n in dir(AsyncClient) if not n.startswith("_")}
    for name in public:
        sync_method, async_method = getattr(Client, name), getattr(AsyncClient, name)
        if not callable(sync_method):
            continue
        assert inspect.iscoroutinefunction(async_method), name
        assert inspect.signature(sync_method) == inspect.signature(async_method), name


def test_a_whole_study_through_the_async_client(service: LocalService) -> None:
    async def scenario() -> None:
        async with _client(service) as client:
            study = await client.create_study("async", tiny_space(), n_initial=3, seed=1)
            assert (await client.get_study(study.id)).name == "async"
            assert study.id in [s.id for s in await client.list_studies()]
            # Three workers at once: three different trials.
            asked = await asyncio.gather(
                *(client.ask(study.id, worker_id=f"w{i}") for i in range(3))
            )
            trials = [batch[0] for batch in asked]
            assert len({t.id for t in trials}) == 3
            told = await asyncio.gather(
                *(client.tell(study.id, t.id, {"cost": cost_of(t.policy)}) for t in trials)
            )
            assert all(t.status == "completed" for t in told)
            attached = await client.attach(study.id, tiny_policy(0.3, 0.7), {"cost": 0.0})
            assert [t.number for t in await client.trials(study.id)] == [0, 1, 2, 3]
            assert (await client.best(study.id)).id == attached.id
            summary = await client.model(study.id)
            assert summary.n_observations == 4
            prediction = await client.predict(study.id, [tiny_policy(0.3, 0.7)])
            assert len(prediction.mean) == 1
            await client.delete_study(study.id)
            with pytest.raises(NotFoundError):
                await client.get_study(study.id)

    run(scenario)


def test_async_errors_are_mapped(service: LocalService, study: StudyPublic) -> None:
    async def scenario() -> None:
        async with _client(service) as client:
            with pytest.raises(NotFoundError):
                await client.best("missing")
            (trial,) = await client.ask(study.id, worker_id="w")
            with pytest.raises(InvalidInputError) as invalid:
                await client.tell(study.id, trial.id, {"other": 1.0})
            assert invalid.value.field == "values.cost"
            await client.tell(study.id, trial.id, {"cost": 1.0})
            with pytest.raises(ConflictError):
                await client.tell(study.id, trial.id, failed=True)
        async with AsyncClient(service.url, api_key="n" * 20) as stranger:
            with pytest.raises(UnauthorizedError):
                await stranger.list_studies()

    run(scenario)


def test_async_retried_ask_and_tell_leave_one_trial(
    service: LocalService, study: StudyPublic
) -> None:
    drop_ask = AsyncDropResponse(on("POST", "/ask"))
    drop_tell = AsyncDropResponse(on("POST", "/tell"))

    async def scenario() -> None:
        async with _client(service, drop_ask) as client:
            (trial,) = await client.ask(study.id, worker_id="w")
        async with _client(service, drop_tell) as client:
            await client.tell(study.id, trial.id, {"cost": 0.5})
            trials = await client.trials(study.id)
        assert [(t.id, t.status, t.values) for t in trials] == [
            (trial.id, "completed", {"cost": 0.5})
        ]

    run(scenario)
    assert drop_ask.count("POST", "/ask") == 2
    assert drop_tell.count("POST", "/tell") == 2


def test_async_non_idempotent_calls_are_not_retried(
    service: LocalService, study: StudyPublic
) -> None:
    transport = AsyncDropResponse(on("POST", "/ask"))

    async def scenario() -> None:
        async with _client(service, transport) as client:
            with pytest.raises(NetworkError):
                await client.ask(study.id)
            assert (await client.get_study(study.id)).n_trials == 1

    run(scenario)
    assert transport.count("POST", "/ask") == 1


def test_async_503_is_retried(service: LocalService, study: StudyPublic) -> None:
    transport = AsyncFakeStatus(on("GET", f"/{study.id}"), times=2)

    async def scenario() -> StudyPublic:
        async with _client(service, transport) as client:
            return await client.get_study(study.id)

    assert run(scenario).id == study.id
    assert transport.count("GET", f"/{study.id}") == 3

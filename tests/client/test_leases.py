"""Leases from the client's side, against a real ``gmmbo serve`` with a 2-second lease:
``heartbeat``, and ``Study.optimize`` renewing the leases of long evaluations by itself."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterator
from datetime import timedelta
from typing import Any

import pytest

from gmmbo.client import AsyncClient, Client, ConflictError, GMMPolicy, Progress, Study
from gmmbo.client.study import lease_seconds
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY, FAST_RETRIES, cost_of, tiny_space
from tests.client.transports import FakeStatus, on

LEASE_SECONDS = 2.0
DEADLINE_SECONDS = 60.0


@pytest.fixture(scope="module")
def leased_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalService]:
    env = {
        "GMMBO_API_KEYS": API_KEY,
        "GMMBO_GP_FIT_MODE": "thread",
        "GMMBO_TRIAL_LEASE_SECONDS": str(LEASE_SECONDS),
    }
    with LocalService(tmp_path_factory.mktemp("leased"), env=env) as running:
        yield running


@pytest.fixture
def leased(leased_service: LocalService) -> Iterator[Client]:
    with Client(leased_service.url, api_key=API_KEY, retries=FAST_RETRIES) as client:
        yield client


def wait_for(condition: Callable[[], Any], what: str) -> Any:
    deadline = time.monotonic() + DEADLINE_SECONDS
    while not (result := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.05)
    return result


def test_the_client_reads_the_lease_and_renews_it(leased: Client) -> None:
    study = leased.create_study("lease", tiny_space(), n_initial=3, seed=0)
    (trial,) = leased.ask(study.id, worker_id="w")
    assert lease_seconds(trial) == LEASE_SECONDS

    renewed = leased.heartbeat(study.id, trial.id)

    assert renewed.id == trial.id and renewed.status == "pending"
    assert trial.heartbeat_at is not None and renewed.heartbeat_at is not None
    assert renewed.heartbeat_at > trial.heartbeat_at
    assert leased.trial(study.id, trial.id) == renewed


def test_an_expired_trial_is_a_conflict_for_heartbeat_and_tell(leased: Client) -> None:
    study = leased.create_study("expire", tiny_space(), n_initial=3, seed=0)
    (trial,) = leased.ask(study.id, worker_id="w")

    expired = wait_for(
        lambda: (t := leased.trial(study.id, trial.id)).status == "failed" and t, "the expiry"
    )

    assert expired.failure_reason == "lease_expired"
    with pytest.raises(ConflictError) as on_heartbeat:
        leased.heartbeat(study.id, trial.id)
    with pytest.raises(ConflictError) as on_tell:
        leased.tell(study.id, trial.id, {"cost": 1.0})
    assert on_heartbeat.value.code == on_tell.value.code == "trial_expired"
    assert trial.id in on_tell.value.detail


def test_the_async_client_heartbeats_too(leased_service: LocalService) -> None:
    async def scenario() -> tuple[Any, Any, Any]:
        async with AsyncClient(leased_service.url, api_key=API_KEY) as client:
            study = await client.create_study("async-lease", tiny_space(), n_initial=3)
            (trial,) = await client.ask(study.id, worker_id="w")
            return (
                trial,
                await client.heartbeat(study.id, trial.id),
                await client.trial(study.id, trial.id),
            )

    trial, renewed, read = asyncio.run(scenario())
    assert renewed.heartbeat_at > trial.heartbeat_at and read == renewed


def test_optimize_keeps_long_evaluations_alive(leased: Client) -> None:
    study = Study.create(leased, "long", tiny_space(), n_initial=3, seed=1)
    renewed_past: list[timedelta] = []

    def evaluate(policy: GMMPolicy) -> float:
        # Run until this trial's lease has been renewed past twice its length: without
        # heartbeats it would have expired.
        def renewed() -> bool:
            (trial,) = [
                t
                for t in study.trials()
                if t.status == "pending" and t.policy == policy and t.heartbeat_at
            ]
            assert trial.heartbeat_at is not None
            outlived = trial.heartbeat_at - trial.created_at
            if outlived > timedelta(seconds=2 * LEASE_SECONDS):
                renewed_past.append(outlived)
                return True
            return False

        wait_for(renewed, "heartbeats from optimize")
        return cost_of(policy)

    best = study.optimize(evaluate, n_trials=2, n_workers=2, worker_prefix="long")

    trials = study.trials()
    assert [(t.status, t.failure_reason) for t in trials] == [("completed", None)] * 2
    assert len(renewed_past) == 2 and best is not None


def test_optimize_reports_a_trial_that_expired_anyway_as_failed(
    leased_service: LocalService,
) -> None:
    # Every heartbeat gets a 503 (after the client's retries): the lease runs out while
    # evaluate runs, the tell is refused, and the loop reports the trial failed and goes on.
    transport = FakeStatus(on("POST", "/heartbeat"), times=10**6)
    reports: list[Progress] = []
    with Client(
        leased_service.url, api_key=API_KEY, retries=FAST_RETRIES, transport=transport
    ) as client:
        study = Study.create(client, "starved", tiny_space(), n_initial=3, seed=2)
        calls = 0

        def evaluate(policy: GMMPolicy) -> float:
            nonlocal calls
            calls += 1
            if calls == 1:
                wait_for(
                    lambda: any(t.failure_reason == "lease_expired" for t in study.trials()),
                    "the first trial to expire",
                )
            return cost_of(policy)

        study.optimize(evaluate, n_trials=2, worker_prefix="starved", progress=reports.append)

    assert transport.count("POST", "/heartbeat") >= 1  # optimize did try
    first, second = sorted(reports, key=lambda r: r.trial.number)
    assert (first.trial.status, first.trial.failure_reason) == ("failed", "lease_expired")
    assert isinstance(first.error, ConflictError) and first.error.code == "trial_expired"
    assert (second.trial.status, second.error) == ("completed", None)
    assert second.n_failed == 1

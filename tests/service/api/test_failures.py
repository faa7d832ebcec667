"""Failed rollouts over HTTP: trials told failed feed the failure model, expired ones do not."""

from __future__ import annotations

import random
import time
from collections.abc import Iterator

import httpx
import pytest

from gmmbo.client.schema import ModelSummary
from tests.service.api.bodies import ask, create_study, random_policy
from tests.service.api.live_server import live_server, service_settings

#: Long enough for the test to tell its trials in time on a loaded machine; the third
#: trial is left to expire.
LEASE_SECONDS = 3.0
DEADLINE_SECONDS = 60.0


@pytest.fixture
def client(database_url: str) -> Iterator[httpx.Client]:
    settings = service_settings(database_url, trial_lease_seconds=LEASE_SECONDS)
    with live_server(settings, background_fits=False) as running, running.client() as opened:
        yield opened


def attach_completed(client: httpx.Client, study_id: str, n: int, *, seed: int) -> None:
    rng = random.Random(seed)
    for i in range(n):
        body = {"policy": random_policy(rng), "values": {"cost": float(i)}}
        assert client.post(f"/v1/studies/{study_id}/trials", json=body).status_code == 201


def status_of(client: httpx.Client, study_id: str, trial_id: str) -> tuple[str, str | None]:
    response = client.get(f"/v1/studies/{study_id}/trials/{trial_id}")
    assert response.status_code == 200, response.text
    return response.json()["status"], response.json()["failure_reason"]


def test_told_failures_are_modelled_and_expired_leases_are_not(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=2)
    attach_completed(client, study_id, 4, seed=3)
    failed_a, failed_b, silent = ask(client, study_id, count=3, worker_id="robot")
    for trial in (failed_a, failed_b):
        told = {"trial_id": trial["id"], "status": "failed"}
        assert client.post(f"/v1/studies/{study_id}/tell", json=told).status_code == 200
    deadline = time.monotonic() + DEADLINE_SECONDS
    while status_of(client, study_id, silent["id"])[0] == "pending":
        assert time.monotonic() < deadline, "the silent trial never expired"
        time.sleep(0.1)
    assert status_of(client, study_id, silent["id"]) == ("failed", "lease_expired")

    response = client.get(f"/v1/studies/{study_id}/model")

    assert response.status_code == 200, response.text
    failures = ModelSummary.model_validate(response.json()).failures
    assert failures is not None
    assert (failures.n_failures, failures.n_successes) == (2, 4)
    assert len(failures.lengthscales) == 12  # the unit cube: K = 3 means and stds in D = 2
    (suggested,) = ask(client, study_id, worker_id="robot-2")
    for trial in (failed_a, failed_b, silent):
        assert suggested["policy"] != trial["policy"]


def test_a_study_without_told_failures_reports_no_failure_model(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=2)
    attach_completed(client, study_id, 3, seed=4)
    response = client.get(f"/v1/studies/{study_id}/model")
    assert response.status_code == 200, response.text
    assert ModelSummary.model_validate(response.json()).failures is None


def test_a_study_that_does_not_learn_failures_ignores_them(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=2, learn_failures=False)
    assert client.get(f"/v1/studies/{study_id}").json()["learn_failures"] is False
    attach_completed(client, study_id, 3, seed=5)
    (trial,) = ask(client, study_id, worker_id="robot")
    told = {"trial_id": trial["id"], "status": "failed"}
    assert client.post(f"/v1/studies/{study_id}/tell", json=told).status_code == 200
    response = client.get(f"/v1/studies/{study_id}/model")
    assert response.status_code == 200, response.text
    assert ModelSummary.model_validate(response.json()).failures is None

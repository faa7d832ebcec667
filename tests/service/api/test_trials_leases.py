"""Trial leases over HTTP, on a live service with a short lease, on every backend.

The service's maintenance thread expires a trial nobody touches; the tests poll until it
has (waits have a generous deadline and assert nothing about how long they took).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from datetime import datetime, timedelta
from typing import Any

import httpx
import pytest

from tests.service.api.bodies import ask, assert_error, create_study
from tests.service.api.live_server import LiveServer, live_server, service_settings

LEASE_SECONDS = 1.0
#: The lease of the heartbeat test: it renews every 50 ms, so only a stall longer than this
#: (a loaded CI machine with coverage on has stalled > 1 s) could let the trial expire.
RENEWED_LEASE_SECONDS = 3.0
DEADLINE_SECONDS = 30.0


@pytest.fixture
def leased_server(database_url: str) -> Iterator[LiveServer]:
    settings = service_settings(
        database_url, trial_lease_seconds=LEASE_SECONDS, max_pending_per_study=2
    )
    with live_server(settings) as running:
        yield running


@pytest.fixture
def client(leased_server: LiveServer) -> Iterator[httpx.Client]:
    with leased_server.client() as opened:
        yield opened


@pytest.fixture
def renewing_client(database_url: str) -> Iterator[httpx.Client]:
    settings = service_settings(database_url, trial_lease_seconds=RENEWED_LEASE_SECONDS)
    with live_server(settings) as running, running.client() as opened:
        yield opened


def wait_for(condition: Callable[[], Any], what: str) -> Any:
    """Poll ``condition`` until it returns something truthy (and return that)."""
    deadline = time.monotonic() + DEADLINE_SECONDS
    while not (result := condition()):
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.05)
    return result


def trial_of(client: httpx.Client, study_id: str, trial_id: str) -> dict[str, Any]:
    response = client.get(f"/v1/studies/{study_id}/trials/{trial_id}")
    assert response.status_code == 200, response.text
    trial: dict[str, Any] = response.json()
    return trial


def heartbeat(client: httpx.Client, study_id: str, trial_id: str) -> httpx.Response:
    return client.post(f"/v1/studies/{study_id}/trials/{trial_id}/heartbeat")


def moment(text: str) -> datetime:
    return datetime.fromisoformat(text)


def test_an_ask_tells_the_lease_and_a_heartbeat_renews_it(client: httpx.Client) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")
    asked_at = moment(trial["heartbeat_at"])
    assert moment(trial["lease_expires_at"]) - asked_at == timedelta(seconds=LEASE_SECONDS)

    response = heartbeat(client, study_id, trial["id"])

    assert response.status_code == 200, response.text
    renewed = response.json()
    assert (renewed["id"], renewed["status"]) == (trial["id"], "pending")
    assert moment(renewed["heartbeat_at"]) > asked_at
    assert moment(renewed["lease_expires_at"]) - moment(renewed["heartbeat_at"]) == timedelta(
        seconds=LEASE_SECONDS
    )
    assert trial_of(client, study_id, trial["id"]) == renewed


def test_heartbeats_keep_a_long_evaluation_alive(renewing_client: httpx.Client) -> None:
    study_id = create_study(renewing_client)
    (trial,) = ask(renewing_client, study_id, worker_id="robot-1")
    first_deadline = moment(trial["lease_expires_at"])

    # Renew until the trial has outlived its first lease twice over.
    def outlived() -> bool:
        response = heartbeat(renewing_client, study_id, trial["id"])
        assert response.status_code == 200, response.text
        return moment(response.json()["heartbeat_at"]) > first_deadline + timedelta(
            seconds=RENEWED_LEASE_SECONDS
        )

    wait_for(outlived, "two leases of heartbeats")
    response = renewing_client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": {"cost": 0.5}}
    )
    assert response.status_code == 200, response.text
    assert (response.json()["status"], response.json()["failure_reason"]) == ("completed", None)


def test_a_silent_trial_expires_and_a_late_tell_is_409(client: httpx.Client) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")

    # No request touches the study: the service's sweep expires the trial by itself.
    expired = wait_for(
        lambda: (t := trial_of(client, study_id, trial["id"]))["status"] == "failed" and t,
        "the lease to expire",
    )
    assert expired["failure_reason"] == "lease_expired"
    assert expired["lease_expires_at"] is None and expired["finished_at"] is not None
    assert client.get(f"/v1/studies/{study_id}").json()["n_completed"] == 0

    late = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": {"cost": 0.5}}
    )
    error = assert_error(late, 409)
    assert error.error == "trial_expired"
    assert trial["id"] in error.detail and f"lease of {LEASE_SECONDS:g} s" in error.detail
    assert assert_error(heartbeat(client, study_id, trial["id"]), 409).error == "trial_expired"
    assert trial_of(client, study_id, trial["id"]) == expired

    # The worker's retried ask gets a new trial, not the expired one.
    (fresh,) = ask(client, study_id, worker_id="robot-1")
    assert fresh["id"] != trial["id"] and fresh["number"] == 1


def test_expired_trials_stop_counting_as_pending(client: httpx.Client) -> None:
    study_id = create_study(client)
    stalled = ask(client, study_id, count=2, worker_id="stalled")  # max_pending_per_study = 2
    too_many = client.post(f"/v1/studies/{study_id}/ask", json={"worker_id": "next"})
    assert assert_error(too_many, 409).error == "too_many_pending"

    def asked() -> httpx.Response | None:
        response = client.post(f"/v1/studies/{study_id}/ask", json={"worker_id": "next"})
        if response.status_code == 409:
            return None
        return response

    response = wait_for(asked, "the stalled trials to expire")
    assert response.status_code == 200, response.text
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [(t["id"], t["failure_reason"]) for t in trials[:2]] == [
        (t["id"], "lease_expired") for t in stalled
    ]
    assert [t["status"] for t in trials] == ["failed", "failed", "pending"]


def test_heartbeats_of_finished_or_unknown_trials_are_refused(client: httpx.Client) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")
    told = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "status": "failed"}
    )
    assert (told.json()["status"], told.json()["failure_reason"]) == ("failed", "reported")

    assert assert_error(heartbeat(client, study_id, trial["id"]), 409).error == "trial_finished"
    assert_error(heartbeat(client, study_id, "0" * 32), 404)
    assert_error(heartbeat(client, "0" * 32, trial["id"]), 404)
    assert_error(client.get(f"/v1/studies/{study_id}/trials/{'0' * 32}"), 404)


def test_without_a_lease_trials_carry_none(database_url: str) -> None:
    with live_server(service_settings(database_url)) as server, server.client() as client:
        study_id = create_study(client)
        (trial,) = ask(client, study_id, worker_id="robot-1")
        assert trial["lease_expires_at"] is None and trial["heartbeat_at"] is not None
        response = heartbeat(client, study_id, trial["id"])
        assert response.status_code == 200 and response.json()["lease_expires_at"] is None

"""Noisy rollouts over HTTP: sems and episodes stored, refused when malformed, best by model."""

from __future__ import annotations

import json
import random
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.service.api.bodies import ask, assert_error, create_study, stored_state
from tests.service.api.live_server import live_server, service_settings


@pytest.fixture
def client(database_url: str) -> Iterator[httpx.Client]:
    """Fits on the request path only: ``best?by=model`` reads a model fitted to all data."""
    with (
        live_server(service_settings(database_url), background_fits=False) as running,
        running.client() as opened,
    ):
        yield opened


def tell_body(client: httpx.Client, study_id: str, body: dict[str, Any]) -> httpx.Response:
    return client.post(f"/v1/studies/{study_id}/tell", json=body)


def test_sems_and_episodes_are_stored_and_episodes_give_their_mean(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=5)
    first, second = ask(client, study_id, count=2)
    body = {"trial_id": first["id"], "values": {"cost": 0.5, "f1": 2.0}, "sems": {"cost": 0.1}}
    response = tell_body(client, study_id, body)
    assert response.status_code == 200, response.text
    assert (response.json()["values"], response.json()["sems"]) == (body["values"], body["sems"])
    assert tell_body(client, study_id, body).json() == response.json()  # a retried tell
    other = {**body, "sems": {"cost": 0.2}}
    assert assert_error(tell_body(client, study_id, other), 409).error == "trial_finished"

    episodes = {"trial_id": second["id"], "episodes": {"cost": [1.0, 2.0, 3.0]}}
    response = tell_body(client, study_id, episodes)
    assert response.status_code == 200, response.text
    told = response.json()
    assert told["values"] == {"cost": 2.0} and told["episodes"] == {"cost": [1.0, 2.0, 3.0]}
    assert told["sems"]["cost"] == pytest.approx(1 / 3**0.5)  # std 1 over sqrt(3)
    stored = client.get(f"/v1/studies/{study_id}/trials/{second['id']}").json()
    assert stored == told


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        ({"values": {"cost": 1.0}, "sems": {"cost": -0.1}}, "sems.cost"),
        ({"values": {"cost": 1.0}, "sems": {"f1": 0.1}}, "sems.f1"),
        ({"values": {"cost": 1.0}, "episodes": {"cost": [1.0, 2.0]}}, "episodes.cost"),
        ({"episodes": {"cost": [1.0]}}, "episodes.cost"),
        ({"episodes": {"cost": [1e308, 1e308, -1e308]}}, "episodes.cost"),  # overflows
        ({"status": "failed", "sems": {"cost": 0.1}}, "sems"),
        ({"episodes": {"f1": [1.0, 2.0]}}, "values.cost"),
    ],
)
def test_bad_noise_is_refused_naming_the_field(
    client: httpx.Client, extra: dict[str, Any], field: str
) -> None:
    study_id = create_study(client, n_initial=5)
    (trial,) = ask(client, study_id)
    before = stored_state(client, study_id)
    response = tell_body(client, study_id, {"trial_id": trial["id"], **extra})
    assert_error(response, 422, field=field)
    assert stored_state(client, study_id) == before


def test_a_non_finite_sem_is_refused(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=5)
    (trial,) = ask(client, study_id)
    raw = json.dumps({"trial_id": trial["id"], "values": {"cost": 1.0}})[:-1]
    for sem in ("1e999", "NaN", "Infinity"):
        response = client.post(
            f"/v1/studies/{study_id}/tell",
            content=f'{raw}, "sems": {{"cost": {sem}}}}}',
            headers={"content-type": "application/json"},
        )
        assert response.status_code == 422, (sem, response.text)
    assert client.get(f"/v1/studies/{study_id}/trials/{trial['id']}").json()["status"] == "pending"


def test_best_by_model_sees_through_a_lucky_noisy_value(client: httpx.Client) -> None:
    """Every rollout costs about 1; one noisy rollout (sem 0.5) came out at 0.3. The GP takes
    its noise as known and believes it little: by the model the best is the 0.9 trial."""
    study_id = create_study(client, n_initial=20, kernel="euclidean")
    trials = ask(client, study_id, count=10)
    rng = random.Random(5)
    for i, trial in enumerate(trials):
        value, sem = (0.3, 0.5) if i == 3 else (0.9 if i == 7 else 1.0 + 0.02 * rng.random(), 0.01)
        body = {"trial_id": trial["id"], "values": {"cost": value}, "sems": {"cost": sem}}
        assert tell_body(client, study_id, body).status_code == 200

    def best(by: str | None) -> int:
        params = {} if by is None else {"by": by}
        response = client.get(f"/v1/studies/{study_id}/best", params=params)
        assert response.status_code == 200, response.text
        number: int = response.json()["number"]
        return number

    assert best("observed") == trials[3]["number"]
    assert best("model") == trials[7]["number"]
    assert best(None) == trials[7]["number"]  # a study with sems: by model
    assert_error(client.get(f"/v1/studies/{study_id}/best", params={"by": "luck"}), 422, field="by")


def test_best_of_a_study_without_noise_is_by_observed_value(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=5)
    for trial, value in zip(ask(client, study_id, count=3), [2.0, 1.0, 3.0], strict=True):
        assert tell_body(client, study_id, {"trial_id": trial["id"], "values": {"cost": value}})
    best = client.get(f"/v1/studies/{study_id}/best").json()
    assert best["values"] == {"cost": 1.0} and best["sems"] is None


def test_a_huge_standard_error_is_taken_and_the_trial_barely_counts(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=2, kernel="euclidean")
    values = [(1.0, 0.01), (2.0, 0.01), (-50.0, 1e200)]
    for trial, (value, sem) in zip(ask(client, study_id, count=3), values, strict=True):
        body = {"trial_id": trial["id"], "values": {"cost": value}, "sems": {"cost": sem}}
        assert tell_body(client, study_id, body).status_code == 200
    best = client.get(f"/v1/studies/{study_id}/best")
    assert best.status_code == 200, best.text
    assert best.json()["values"] == {"cost": 1.0}  # not the -50 told with a standard error 1e200
    (suggested,) = ask(client, study_id)  # the GP asks past the design with it
    assert suggested["status"] == "pending"

"""What a first user of the HTTP API runs into (issue 17): studies found again by name
(``?load_if_exists=true``, ``GET /v1/studies?name=``), an ask without a body, a 422 that
lists every missing field, and a 409 whose detail is words, not a Python dict."""

from __future__ import annotations

import httpx

from gmmbo.client.schema import StudyList, StudyPublic
from tests.service.api.bodies import ask, assert_error, create_study, study_body, tell

LOAD = {"load_if_exists": "true"}


def test_load_if_exists_creates_once_then_returns_the_same_study(client: httpx.Client) -> None:
    first = client.post("/v1/studies", json=study_body("reach-x"), params=LOAD)
    again = client.post("/v1/studies", json=study_body("reach-x", n_initial=7), params=LOAD)

    assert first.status_code == 201, first.text
    assert again.status_code == 200, again.text
    assert again.json()["id"] == first.json()["id"]
    assert again.json()["n_initial"] == 3  # the study keeps its own design
    named = StudyList.model_validate(client.get("/v1/studies", params={"name": "reach-x"}).json())
    assert [s.id for s in named.studies] == [first.json()["id"]]


def test_load_if_exists_refuses_another_space_objective_or_kernel(client: httpx.Client) -> None:
    body = study_body("reach-x")
    created = StudyPublic.model_validate(client.post("/v1/studies", json=body).json())
    other_space = study_body("reach-x")
    other_space["space"]["std_bounds"] = [[0.05, 0.2], [0.1, 0.2]]
    cases = {
        "space.std_bounds": other_space,
        "objective.goal ('minimize', not 'maximize')": study_body(
            "reach-x", objective={"metric": "cost", "goal": "maximize"}
        ),
        "kernel ('gmm-ard', not 'euclidean')": study_body("reach-x", kernel="euclidean"),
    }
    for difference, request in cases.items():
        response = client.post("/v1/studies", json=request, params=LOAD)
        error = assert_error(response, 409)
        assert error.error == "study_exists"
        assert difference in error.detail, error.detail
        assert created.id in error.detail and "gmmbo studies delete" in error.detail
    assert len(client.get("/v1/studies").json()["studies"]) == 1  # nothing was created


def test_list_by_name_is_empty_for_an_unknown_name(client: httpx.Client) -> None:
    create_study(client, name="reach")
    response = client.get("/v1/studies", params={"name": "nobody"})
    assert response.status_code == 200
    assert response.json() == {"studies": []}


def test_an_ask_without_a_body_asks_for_one_trial(client: httpx.Client) -> None:
    study_id = create_study(client)
    bare = client.post(f"/v1/studies/{study_id}/ask")  # no body, no Content-Type
    empty = client.post(f"/v1/studies/{study_id}/ask", json={})

    assert bare.status_code == 200, bare.text
    assert empty.status_code == 200, empty.text
    assert [len(r.json()["trials"]) for r in (bare, empty)] == [1, 1]
    assert [r.json()["trials"][0]["number"] for r in (bare, empty)] == [0, 1]
    assert bare.json()["trials"][0]["worker_id"] is None


def test_a_create_with_an_empty_object_names_every_missing_field(client: httpx.Client) -> None:
    error = assert_error(client.post("/v1/studies", json={}), 422, field="name")
    assert error.detail == (
        "name: Field required; space: Field required; objective: Field required"
    )


def test_the_409_of_a_second_tell_lists_the_values_in_words(client: httpx.Client) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")
    tell(client, study_id, trial["id"], 0.25)

    response = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": {"cost": 1.0}}
    )

    error = assert_error(response, 409)
    assert error.error == "trial_finished"
    assert "with values cost = 0.25 and" in error.detail, error.detail
    assert "{" not in error.detail and "'" not in error.detail

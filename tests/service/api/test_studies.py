"""``/v1/studies``: create, list, read, delete; and the OpenAPI document that describes them."""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from pydantic import BaseModel

from gmmbo.client.schema import (
    AskRequest,
    AttachRequest,
    PredictRequest,
    StudyCreate,
    StudyList,
    StudyPublic,
    TellRequest,
)
from tests.service.api.bodies import assert_error, create_study, policy_body, study_body
from tests.service.api.live_server import live_server, service_settings

UNKNOWN_ID = "0" * 32


def test_create_returns_201_with_the_study(client: httpx.Client) -> None:
    body = study_body("reach-1", kernel="gmm", n_initial=5, seed=3)
    response = client.post("/v1/studies", json=body)

    assert response.status_code == 201, response.text
    study = StudyPublic.model_validate(response.json())
    assert len(study.id) >= 16
    assert (study.name, study.kernel, study.n_initial, study.seed) == ("reach-1", "gmm", 5, 3)
    assert study.space == StudyCreate.model_validate(body).space
    assert (study.n_trials, study.n_completed) == (0, 0)
    assert study.created_at.tzinfo is not None


def test_list_and_get_show_the_created_studies(client: httpx.Client) -> None:
    assert StudyList.model_validate(client.get("/v1/studies").json()).studies == []
    first = create_study(client, name="first")
    second = create_study(client, name="second", objective={"metric": "f1", "goal": "maximize"})

    listed = StudyList.model_validate(client.get("/v1/studies").json()).studies
    assert [s.id for s in listed] == [first, second]  # oldest first
    one = client.get(f"/v1/studies/{second}")
    assert one.status_code == 200
    study = StudyPublic.model_validate(one.json())
    assert study == listed[1]
    assert (study.name, study.objective.metric, study.objective.goal) == (
        "second",
        "f1",
        "maximize",
    )


def test_delete_returns_204_then_the_study_is_gone(client: httpx.Client) -> None:
    kept = create_study(client, name="kept")
    doomed = create_study(client, name="doomed")
    client.post(f"/v1/studies/{doomed}/ask", json={"count": 2})

    response = client.delete(f"/v1/studies/{doomed}")
    assert response.status_code == 204
    assert response.content == b""

    assert_error(client.get(f"/v1/studies/{doomed}"), 404)
    assert_error(client.get(f"/v1/studies/{doomed}/trials"), 404)
    assert_error(client.delete(f"/v1/studies/{doomed}"), 404)
    assert [s["id"] for s in client.get("/v1/studies").json()["studies"]] == [kept]


#: Every route under a study id, as (method, path, body).
STUDY_ROUTES: list[tuple[str, str, dict[str, Any] | None]] = [
    ("GET", "/v1/studies/{id}", None),
    ("DELETE", "/v1/studies/{id}", None),
    ("GET", "/v1/studies/{id}/trials", None),
    ("GET", "/v1/studies/{id}/best", None),
    ("GET", "/v1/studies/{id}/pareto", None),
    ("GET", "/v1/studies/{id}/model", None),
    ("POST", "/v1/studies/{id}/ask", {"count": 1}),
    ("POST", "/v1/studies/{id}/tell", {"trial_id": UNKNOWN_ID, "values": {"cost": 1.0}}),
    ("POST", "/v1/studies/{id}/tell", {"trial_id": UNKNOWN_ID, "status": "failed"}),
    ("POST", "/v1/studies/{id}/trials", {"policy": policy_body(), "values": {"cost": 1.0}}),
    ("POST", "/v1/studies/{id}/predict", {"policies": [policy_body()]}),
    ("GET", f"/v1/studies/{{id}}/trials/{UNKNOWN_ID}", None),
    ("POST", f"/v1/studies/{{id}}/trials/{UNKNOWN_ID}/heartbeat", None),
]


def test_unknown_study_is_404_on_every_route(client: httpx.Client) -> None:
    create_study(client)  # a study exists, just not this one
    failures = []
    for method, path, body in STUDY_ROUTES:
        response = client.request(method, path.format(id=UNKNOWN_ID), json=body)
        try:
            error = assert_error(response, 404)
            assert error.error == "not_found" and UNKNOWN_ID in error.detail, error
        except AssertionError as exc:
            failures.append(f"{method} {path}: {exc}")
    assert not failures, "\n".join(failures)


# ----------------------------------------------------------------------------- OpenAPI

#: Every route of the API, as (method, OpenAPI path).
ROUTES = {
    ("post", "/v1/studies"),
    ("get", "/v1/studies"),
    ("get", "/v1/studies/{study_id}"),
    ("delete", "/v1/studies/{study_id}"),
    ("post", "/v1/studies/{study_id}/ask"),
    ("post", "/v1/studies/{study_id}/tell"),
    ("post", "/v1/studies/{study_id}/trials"),
    ("get", "/v1/studies/{study_id}/trials"),
    ("get", "/v1/studies/{study_id}/trials/{trial_id}"),
    ("post", "/v1/studies/{study_id}/trials/{trial_id}/heartbeat"),
    ("get", "/v1/studies/{study_id}/best"),
    ("get", "/v1/studies/{study_id}/pareto"),
    ("get", "/v1/studies/{study_id}/model"),
    ("post", "/v1/studies/{study_id}/predict"),
    ("get", "/v1/progress"),
    ("get", "/v1/studies/{study_id}/progress"),
    ("get", "/v1/studies/{study_id}/history"),
    ("get", "/v1/studies/{study_id}/trial-page"),
    ("get", "/v1/studies/{study_id}/trials/{trial_id}/reference"),
    ("get", "/healthz"),
    ("get", "/metrics"),
}
REQUEST_MODELS: dict[str, type[BaseModel]] = {
    "/v1/studies": StudyCreate,
    "/v1/studies/{study_id}/ask": AskRequest,
    "/v1/studies/{study_id}/tell": TellRequest,
    "/v1/studies/{study_id}/trials": AttachRequest,
    "/v1/studies/{study_id}/predict": PredictRequest,
}


HTTP_METHODS = {"get", "post", "put", "patch", "delete"}


@pytest.fixture(scope="module")
def openapi(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The OpenAPI document as a running service serves it (it touches no database)."""
    url = f"sqlite:///{tmp_path_factory.mktemp('openapi') / 'gmmbo.db'}"
    with live_server(service_settings(url)) as server, server.client() as client:
        response = client.get("/openapi.json")
    assert response.status_code == 200
    document: dict[str, Any] = response.json()
    return document


def test_openapi_lists_every_route(openapi: dict[str, Any]) -> None:
    listed = {
        (method, path)
        for path, operations in openapi["paths"].items()
        for method in operations
        if method in HTTP_METHODS
    }
    assert listed == ROUTES


def request_examples(openapi: dict[str, Any]) -> dict[tuple[str, str], list[Any]]:
    """The request-body examples of every operation that takes a body."""
    found = {}
    for path, operations in openapi["paths"].items():
        for method, operation in operations.items():
            if method not in HTTP_METHODS or "requestBody" not in operation:
                continue
            content = operation["requestBody"]["content"]["application/json"]
            examples = [content["example"]] if "example" in content else []
            examples += [entry["value"] for entry in content.get("examples", {}).values()]
            found[(method, path)] = examples
    return found


def test_openapi_request_bodies_have_valid_examples(openapi: dict[str, Any]) -> None:
    """Every request body carries an example, and the example parses as the wire model."""
    examples = request_examples(openapi)
    assert {path for _, path in examples} == set(REQUEST_MODELS)
    missing = sorted(f"{m.upper()} {p}" for (m, p), found in examples.items() if not found)
    assert not missing, f"no request example in the OpenAPI document: {', '.join(missing)}"
    for (_, path), found in examples.items():
        for example in found:
            REQUEST_MODELS[path].model_validate(example)


def test_openapi_create_example_is_accepted_by_the_service(
    client: httpx.Client, openapi: dict[str, Any]
) -> None:
    content = openapi["paths"]["/v1/studies"]["post"]["requestBody"]["content"]
    response = client.post("/v1/studies", json=content["application/json"]["example"])
    assert response.status_code == 201, response.text


def test_openapi_documents_the_error_body(openapi: dict[str, Any]) -> None:
    schemas = openapi["components"]["schemas"]
    assert set(schemas["ErrorBody"]["properties"]) == {"error", "detail", "field"}
    ask = openapi["paths"]["/v1/studies/{study_id}/ask"]["post"]["responses"]
    for status in ("404", "409", "422"):
        reference = ask[status]["content"]["application/json"]["schema"]["$ref"]
        assert reference.endswith("/ErrorBody")

"""``Idempotency-Key`` on tell and attach over HTTP, on a live service, on every backend."""

from __future__ import annotations

from typing import Any

import httpx
import pytest

from tests.service.api.bodies import ask, assert_error, create_study, policy_body, stored_state
from tests.service.api.live_server import live_server, service_settings
from tests.service.storage.test_migrations import seed_0002_keys

HEADER = "Idempotency-Key"


def post(client: httpx.Client, path: str, body: dict[str, Any], key: str | None) -> httpx.Response:
    headers = {HEADER: key} if key is not None else {}
    return client.post(path, json=body, headers=headers)


def test_a_retried_tell_stores_one_result_and_gets_the_first_response(
    client: httpx.Client,
) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")
    path = f"/v1/studies/{study_id}/tell"
    body = {"trial_id": trial["id"], "values": {"cost": 0.25}}

    first = post(client, path, body, "tell-1")
    # The same request, spelled differently (key order, a default written out).
    again = post(client, path, {"status": "completed", **dict(reversed(body.items()))}, "tell-1")

    assert first.status_code == again.status_code == 200
    assert again.json() == first.json()
    assert "idempotent-replayed" not in first.headers
    assert again.headers["idempotent-replayed"] == "true"
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [(t["status"], t["values"]) for t in trials] == [("completed", {"cost": 0.25})]


def test_a_retried_attach_attaches_one_trial(client: httpx.Client) -> None:
    study_id = create_study(client)
    path = f"/v1/studies/{study_id}/trials"
    body = {"policy": policy_body(0.5), "values": {"cost": 1.5}}

    responses = [post(client, path, body, "attach-1") for _ in range(3)]

    assert [r.status_code for r in responses] == [201, 201, 201]
    assert all(r.json() == responses[0].json() for r in responses)
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [t["id"] for t in trials] == [responses[0].json()["id"]]
    # Without a key, the same body is a new trial each time: the key is what dedupes.
    assert post(client, path, body, None).status_code == 201
    assert client.get(f"/v1/studies/{study_id}").json()["n_trials"] == 2


@pytest.mark.parametrize("route", ["tell", "attach"])
def test_the_same_key_with_another_body_is_422_naming_the_header(
    client: httpx.Client, route: str
) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")
    if route == "tell":
        path = f"/v1/studies/{study_id}/tell"
        first, second = (
            {"trial_id": trial["id"], "values": {"cost": cost}} for cost in (0.25, 0.5)
        )
    else:
        path = f"/v1/studies/{study_id}/trials"
        first, second = (
            {"policy": policy_body(), "values": {"cost": cost}} for cost in (0.25, 0.5)
        )
    assert post(client, path, first, "reused").status_code in (200, 201)
    before = stored_state(client, study_id)

    error = assert_error(post(client, path, second, "reused"), 422, field=HEADER)

    assert error.error == "idempotency_key_reused"
    assert HEADER in error.detail
    assert stored_state(client, study_id) == before


@pytest.mark.parametrize("bad", ["x" * 256, "has space", ""], ids=["too-long", "space", "empty"])
def test_a_malformed_key_is_422_naming_the_header(client: httpx.Client, bad: str) -> None:
    study_id = create_study(client)
    before = stored_state(client, study_id)
    body = {"policy": policy_body(), "values": {"cost": 1.0}}

    error = assert_error(post(client, f"/v1/studies/{study_id}/trials", body, bad), 422)

    assert error.field == HEADER and error.detail.startswith(f"{HEADER}:")
    assert stored_state(client, study_id) == before


def test_a_failed_first_attempt_stores_no_response(client: httpx.Client) -> None:
    study_id = create_study(client)
    (trial,) = ask(client, study_id, worker_id="robot-1")
    path = f"/v1/studies/{study_id}/tell"
    wrong_metric = {"trial_id": trial["id"], "values": {"other": 1.0}}
    assert_error(post(client, path, wrong_metric, "k"), 422, field="values.cost")

    fixed = post(client, path, {"trial_id": trial["id"], "values": {"cost": 1.0}}, "k2")
    assert fixed.status_code == 200
    # The failed attempt's key is unused: a later, different request may take it.
    (other,) = ask(client, study_id, worker_id="robot-2")
    reused = post(client, path, {"trial_id": other["id"], "values": {"cost": 2.0}}, "k")
    assert reused.status_code == 200 and "idempotent-replayed" not in reused.headers


def test_the_openapi_schema_documents_the_header(client: httpx.Client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for path in ("/v1/studies/{study_id}/tell", "/v1/studies/{study_id}/trials"):
        (header,) = [p for p in paths[path]["post"]["parameters"] if p["in"] == "header"]
        assert header["name"] == HEADER and header["required"] is False
        (string,) = [s for s in header["schema"]["anyOf"] if s.get("type") == "string"]
        assert (string["minLength"], string["maxLength"]) == (1, 255)
    heartbeat = paths["/v1/studies/{study_id}/trials/{trial_id}/heartbeat"]["post"]
    assert {"200", "404", "409"} <= set(heartbeat["responses"])


def test_keys_stored_before_the_upgrade_to_0003_replay_the_same_response(
    empty_database_url: str,
) -> None:
    # A 0002 database with a keyed tell and a keyed attach; the service upgrades it at start.
    seeded = seed_0002_keys(empty_database_url)
    with live_server(service_settings(empty_database_url)) as server, server.client() as client:
        tell_path = f"/v1/studies/{seeded.study_id}/tell"
        told = post(client, tell_path, seeded.tell.model_dump(mode="json"), "tell-0002")
        attached = post(
            client,
            f"/v1/studies/{seeded.study_id}/trials",
            seeded.attach.model_dump(mode="json"),
            "attach-0002",
        )
        before = stored_state(client, seeded.study_id)
        reused = post(
            client, tell_path, {"trial_id": seeded.pending, "status": "failed"}, "tell-0002"
        )

        assert (told.status_code, told.headers["idempotent-replayed"]) == (200, "true")
        assert told.json() == seeded.bodies["tell-0002"]
        assert (attached.status_code, attached.headers["idempotent-replayed"]) == (201, "true")
        assert attached.json() == seeded.bodies["attach-0002"]
        assert assert_error(reused, 422, field=HEADER).error == "idempotency_key_reused"
        assert stored_state(client, seeded.study_id) == before
        assert client.get(f"/v1/studies/{seeded.study_id}").json()["n_trials"] == 3

"""API keys: no key, no access; and one key's studies do not exist for another key."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.service.api.bodies import (
    ask,
    assert_error,
    create_study,
    policy_body,
    study_body,
    tell,
)
from tests.service.api.live_server import LiveServer, live_server, service_settings

KEY_A = "key-a-0123456789abcdef"
KEY_B = "key-b-fedcba9876543210"


@pytest.fixture
def keyed_server(database_url: str) -> Iterator[LiveServer]:
    with live_server(service_settings(database_url, api_keys=[KEY_A, KEY_B])) as running:
        yield running


@pytest.fixture
def alice(keyed_server: LiveServer) -> Iterator[httpx.Client]:
    with keyed_server.client(headers={"Authorization": f"Bearer {KEY_A}"}) as client:
        yield client


@pytest.fixture
def bob(keyed_server: LiveServer) -> Iterator[httpx.Client]:
    with keyed_server.client(headers={"X-API-Key": KEY_B}) as client:
        yield client


def test_requests_without_a_known_key_are_401(keyed_server: LiveServer) -> None:
    headers_tried: list[dict[str, str]] = [
        {},
        {"Authorization": "Bearer"},
        {"Authorization": "Bearer not-a-key-of-this-service"},
        {"Authorization": f"Basic {KEY_A}"},
        {"X-API-Key": KEY_A[:-1]},
    ]
    failures = []
    with keyed_server.client() as client:
        for headers in headers_tried:
            for method, path, body in [
                ("GET", "/v1/studies", None),
                ("POST", "/v1/studies", study_body()),
                ("GET", f"/v1/studies/{'0' * 32}", None),
                ("POST", f"/v1/studies/{'0' * 32}/ask", {"count": 1}),
            ]:
                response = client.request(method, path, json=body, headers=headers)
                try:
                    assert_error(response, 401)
                    assert response.headers["www-authenticate"].startswith("Bearer")
                except (AssertionError, KeyError) as exc:
                    failures.append(f"{headers} {method} {path}: {exc!r}")
        # Nothing was created by the refused requests.
        listed = client.get("/v1/studies", headers={"X-API-Key": KEY_A})
        assert listed.status_code == 200 and listed.json() == {"studies": []}
    assert not failures, "\n".join(failures)


def test_a_key_cannot_reach_another_keys_study(alice: httpx.Client, bob: httpx.Client) -> None:
    study_id = create_study(alice, n_initial=2)
    first, second = ask(alice, study_id, count=2, worker_id="robot")
    tell(alice, study_id, first["id"], 1.0)
    bobs_study = create_study(bob, name="bob's")
    before = alice.get(f"/v1/studies/{study_id}/trials").json()

    refused: list[tuple[str, str, dict[str, Any] | None]] = [
        ("GET", f"/v1/studies/{study_id}", None),
        ("GET", f"/v1/studies/{study_id}/trials", None),
        ("GET", f"/v1/studies/{study_id}/best", None),
        ("GET", f"/v1/studies/{study_id}/model", None),
        ("POST", f"/v1/studies/{study_id}/ask", {"count": 1, "worker_id": "robot"}),
        ("POST", f"/v1/studies/{study_id}/tell", {"trial_id": second["id"], "values": {"cost": 0}}),
        ("POST", f"/v1/studies/{study_id}/tell", {"trial_id": second["id"], "status": "failed"}),
        (
            "POST",
            f"/v1/studies/{study_id}/trials",
            {"policy": policy_body(), "values": {"cost": 0}},
        ),
        ("POST", f"/v1/studies/{study_id}/predict", {"policies": [policy_body()]}),
        ("DELETE", f"/v1/studies/{study_id}", None),
        # Alice's trial told through Bob's own study is no trial of his either.
        ("POST", f"/v1/studies/{bobs_study}/tell", {"trial_id": second["id"], "status": "failed"}),
    ]
    failures = []
    for method, path, body in refused:
        response = bob.request(method, path, json=body)
        if response.status_code != 404:
            failures.append(f"{method} {path}: {response.status_code} {response.text}")
        else:
            assert_error(response, 404)
    assert not failures, "\n".join(failures)

    assert [s["id"] for s in bob.get("/v1/studies").json()["studies"]] == [bobs_study]
    assert [s["id"] for s in alice.get("/v1/studies").json()["studies"]] == [study_id]
    assert alice.get(f"/v1/studies/{study_id}/trials").json() == before
    assert [t["id"] for t in ask(alice, study_id, count=1, worker_id="robot")] == [second["id"]]


def test_one_keys_progress_is_invisible_to_another(
    keyed_server: LiveServer, alice: httpx.Client, bob: httpx.Client
) -> None:
    alices = create_study(alice, name="alice")
    added = alice.post(
        f"/v1/studies/{alices}/trials", json={"policy": policy_body(), "values": {"cost": 0.5}}
    )
    assert added.status_code == 201, added.text
    assert [s["id"] for s in alice.get("/v1/progress").json()["studies"]] == [alices]
    assert bob.get("/v1/progress").json() == {"studies": []}
    for path in ("progress", "history", "trial-page", f"trials/{added.json()['id']}/reference"):
        assert_error(bob.get(f"/v1/studies/{alices}/{path}"), 404)
    with keyed_server.client() as anonymous:
        assert_error(anonymous.get("/v1/progress"), 401)

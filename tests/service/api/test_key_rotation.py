"""Owners with keys attached: a key rotated with ``gmmbo keys`` keeps its owner's studies,
a revoked key gets 401, other owners still get 404; through a real server, both backends."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Any

import httpx
import pytest
from sqlalchemy import insert

from gmmbo.commands.cli import main
from gmmbo.service.api.keys import configured_owner
from gmmbo.service.storage.engine import create_storage_engine
from gmmbo.service.storage.migrations import upgrade_database
from gmmbo.service.storage.models import StudyRow
from tests.service.api.bodies import ask, assert_error, create_study, study_body, tell
from tests.service.api.live_server import LiveServer, live_server, service_settings

KEY_A = "key-a-0123456789abcdef"
KEY_B = "key-b-fedcba9876543210"


class Keys:
    """``gmmbo keys`` on one database, run in this process."""

    def __init__(self, database_url: str, capsys: pytest.CaptureFixture[str]) -> None:
        self.database_url = database_url
        self.capsys = capsys

    def run(self, *argv: str) -> tuple[int, str, str]:
        self.capsys.readouterr()
        status = main(["keys", "--database-url", self.database_url, *argv])
        captured = self.capsys.readouterr()
        return status, captured.out, captured.err

    def json(self, *argv: str) -> Any:
        status, out, err = self.run(*argv, "--json")
        assert status == 0, err
        return json.loads(out)

    def of_label(self, label: str) -> dict[str, Any]:
        (record,) = [k for k in self.json("list") if k["label"] == label]
        return dict(record)


@pytest.fixture
def keys(database_url: str, capsys: pytest.CaptureFixture[str]) -> Keys:
    return Keys(database_url, capsys)


def client_with(server: LiveServer, key: str) -> httpx.Client:
    return server.client(headers={"Authorization": f"Bearer {key}"})


def test_configured_keys_are_imported_at_start_up_with_their_studies_owner(
    database_url: str, keys: Keys
) -> None:
    with live_server(service_settings(database_url, api_keys=[KEY_A, KEY_B])):
        listed = keys.json("list")  # before any request

    assert [(k["label"], k["owner"], k["revoked_at"]) for k in listed] == [
        ("GMMBO_API_KEYS #1", configured_owner(KEY_A), None),
        ("GMMBO_API_KEYS #2", configured_owner(KEY_B), None),
    ]


def test_a_rotated_key_keeps_its_owners_studies_and_the_old_key_gets_401(
    database_url: str, keys: Keys
) -> None:
    settings = service_settings(database_url, api_keys=[KEY_A, KEY_B])
    with live_server(settings) as server, client_with(server, KEY_A) as alice:
        study_id = create_study(alice, n_initial=2)
        first, second = ask(alice, study_id, count=2, worker_id="robot")
        tell(alice, study_id, first["id"], 1.0)
        with client_with(server, KEY_B) as bob:
            bobs_study = create_study(bob, name="bob's")

        old = keys.of_label("GMMBO_API_KEYS #1")
        added = keys.json("add", "--owner", old["owner"], "--label", "alice, rotated")
        revoked = keys.json("revoke", old["id"])

        with client_with(server, added["key"]) as rotated, client_with(server, KEY_B) as bob:
            assert [s["id"] for s in rotated.get("/v1/studies").json()["studies"]] == [study_id]
            assert tell(rotated, study_id, second["id"], 0.5)["status"] == "completed"
            assert rotated.get(f"/v1/studies/{study_id}").json()["n_completed"] == 2
            assert_error(rotated.get(f"/v1/studies/{bobs_study}"), 404)
            assert_error(bob.get(f"/v1/studies/{study_id}"), 404)
            assert [s["id"] for s in bob.get("/v1/studies").json()["studies"]] == [bobs_study]
        for path in ("/v1/studies", f"/v1/studies/{study_id}"):
            refused = assert_error(alice.get(path), 401)
            assert "revoked" in refused.detail
    assert (added["owner"], revoked["revoked_at"] is not None) == (old["owner"], True)
    assert old["owner"] == configured_owner(KEY_A)


def test_a_revoked_key_stays_revoked_though_still_in_gmmbo_api_keys(
    database_url: str, keys: Keys
) -> None:
    settings = service_settings(database_url, api_keys=[KEY_A])
    with live_server(settings) as server, client_with(server, KEY_A) as alice:
        study_id = create_study(alice)
    keys.json("revoke", keys.of_label("GMMBO_API_KEYS #1")["id"])
    replacement = keys.json("add", "--owner", configured_owner(KEY_A))["key"]

    with live_server(settings) as server:  # a restart imports GMMBO_API_KEYS again
        with client_with(server, KEY_A) as alice:
            assert_error(alice.get(f"/v1/studies/{study_id}"), 401)
        with client_with(server, replacement) as rotated:
            assert rotated.get(f"/v1/studies/{study_id}").status_code == 200
    assert [k["revoked_at"] is not None for k in keys.json("list")] == [True, False]


def test_keys_in_the_database_alone_require_a_key(database_url: str, keys: Keys) -> None:
    # No GMMBO_API_KEYS: the keys added with `gmmbo keys` are what the service knows.
    mine = keys.json("add", "--label", "mine")
    theirs = keys.json("add", "--label", "theirs")
    with live_server(service_settings(database_url)) as server:
        with server.client() as anonymous:
            assert_error(anonymous.get("/v1/studies"), 401)
            assert_error(anonymous.post("/v1/studies", json=study_body()), 401)
        with client_with(server, mine["key"]) as me, client_with(server, theirs["key"]) as other:
            study_id = create_study(me)
            assert_error(other.get(f"/v1/studies/{study_id}"), 404)
            assert other.get("/v1/studies").json() == {"studies": []}
            keys.json("revoke", mine["id"])  # revoking every key does not open the service
            keys.json("revoke", theirs["id"])
            assert_error(me.get("/v1/studies"), 401)
        with server.client() as anonymous:
            assert_error(anonymous.get("/v1/studies"), 401)
    assert mine["owner"] != theirs["owner"]


def test_studies_created_under_a_configured_key_before_0004_stay_reachable_with_it(
    empty_database_url: str,
) -> None:
    # A 0003 database (no keys table) whose study's owner is the key's digest, as before.
    engine = create_storage_engine(empty_database_url)
    try:
        upgrade_database(engine, "0003")
        spec = study_body()
        with engine.begin() as connection:
            connection.execute(
                insert(StudyRow),
                {
                    "id": "a" * 32,
                    "name": spec.pop("name"),
                    "owner": configured_owner(KEY_A),
                    "spec": spec,
                    "created_at": datetime.now(UTC),
                    "version": 0,
                    "next_trial_number": 0,
                    "model_state": None,
                    "model_state_version": None,
                },
            )
    finally:
        engine.dispose()

    settings = service_settings(empty_database_url, api_keys=[KEY_A, KEY_B])
    with (
        live_server(settings) as server,
        client_with(server, KEY_A) as alice,
        client_with(server, KEY_B) as bob,
    ):
        assert [s["id"] for s in alice.get("/v1/studies").json()["studies"]] == ["a" * 32]
        assert len(ask(alice, "a" * 32)) == 1
        assert_error(bob.get(f"/v1/studies/{'a' * 32}"), 404)


def test_the_command_refuses_unknown_owners_and_keys(database_url: str, keys: Keys) -> None:
    status, _, err = keys.run("add", "--owner", "f" * 32)
    assert status == 1 and "no owner" in err
    status, _, err = keys.run("revoke", "0" * 32)
    assert status == 1 and "no API key" in err
    status, out, _ = keys.run("list")
    assert status == 0 and "no API keys" in out
    assert keys.json("list") == []

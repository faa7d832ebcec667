"""schemathesis against the service's own OpenAPI schema, over a real uvicorn on loopback.

``st run`` (schemathesis's command line, in a subprocess) generates requests for every
operation of ``/openapi.json`` in all its phases (the schema's examples, coverage of each
keyword's boundaries, random positive and negative data, stateful sequences along inferred
links) and puts every response through all of its checks: no 5xx; status code, content
type, headers and body as the schema declares; schema-invalid requests refused;
schema-valid ones not refused; ``Allow`` on 405; a created study found by the routes that
take its id; and so on. Failures print with a ``curl`` line that reproduces them.

Two runs per backend:

* ``random-ids``: every operation with generated ids, so every route's 404 and every body's
  validation, and the stateful phase on the studies it creates.
* ``real-study``: ``{study_id}`` fixed to a study that exists, with a long initial design
  (asks stay cheap Sobol asks), three completed trials (model and predictions exist) and
  room for many pending trials, so the requests reach ask, tell, attach and predict.
  ``DELETE`` gets a study of its own, so that deleting it leaves the others' study alone.

No operation and no check is left out. One check is tuned, because the schema cannot say
what the service checks: ``positive_data_acceptance`` accepts 422. A body valid by the
schema may still be refused by checks no JSON Schema expresses (a covariance must be
positive definite, a policy's shapes must agree and fit the study's space, a tell must carry
the study's metric); the 422 names the field.

The tests after the runs pin what such runs found (each only with some seeds): ``GET /best``
of a study without completed trials answered 404, which ``ensure_resource_availability``
takes for a created study gone missing (it is 409 ``no_completed_trials`` now,
``test_ask_tell``); integer fields refused ``5.0``, an integer by JSON Schema; and the
pattern of metric names, the keys of ``values``, was not in the document.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from gmmbo.client.schema import METRIC_NAME_PATTERN
from tests.service.api.bodies import (
    ask,
    assert_error,
    create_study,
    policy_body,
    study_body,
    tell,
)
from tests.service.api.live_server import LiveServer, live_server, service_settings

#: Examples per operation and phase: ~1700 cases per backend, 85 s for both on 2 busy cores.
MAX_EXAMPLES = 12
SEED = 20261213
RUN_TIMEOUT_SECONDS = 600
OUTPUT_TAIL_CHARS = 12_000

CONFIG = """\
[checks.positive_data_acceptance]
# 422: valid by the schema, refused by a check the schema cannot express (see the module).
expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "422", "429"]
"""


@pytest.fixture
def server(database_url: str) -> Iterator[LiveServer]:
    # Room for every pending trial the generated asks create.
    settings = service_settings(database_url, max_pending_per_study=100_000)
    with live_server(settings, background_fits=True) as running:
        yield running


def real_study(client: httpx.Client) -> str:
    """A study with two attached trials, one told, one pending (see the module)."""
    study_id = create_study(client, n_initial=1000)
    for shift, cost in ((0.2, 0.5), (0.7, 0.25)):
        response = client.post(
            f"/v1/studies/{study_id}/trials",
            json={"policy": policy_body(shift), "values": {"cost": cost}},
        )
        assert response.status_code == 201, response.text
    _pending, told = ask(client, study_id, count=2)
    tell(client, study_id, told["id"], 0.75)
    return study_id


def st_run(server: LiveServer, config: str, tmp_path: Path, *options: str) -> None:
    """``st run`` on the server's schema with all checks; fails with its report."""
    config_path = tmp_path / "schemathesis.toml"
    config_path.write_text(config)
    command = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(config_path)]
    command += ["--no-color", "run", f"{server.url}/openapi.json", "--checks", "all"]
    command += ["--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED), "--workers", "1"]
    command += ["--request-timeout", "60", *options]
    result = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_SECONDS,
        cwd=tmp_path,  # its reports and cache go here
    )
    report = (result.stdout + result.stderr)[-OUTPUT_TAIL_CHARS:]
    assert result.returncode == 0, f"schemathesis found failures:\n{report}"
    generated = [line.strip() for line in result.stdout.splitlines() if " generated" in line]
    assert generated and " passed" in generated[-1], report  # it ran cases, not nothing
    print(generated[-1])  # e.g. "1306 generated, 1306 passed" (pytest -rP shows it)


def test_every_operation_with_generated_ids(server: LiveServer, tmp_path: Path) -> None:
    st_run(server, CONFIG, tmp_path)


def test_every_operation_on_a_real_study(server: LiveServer, tmp_path: Path) -> None:
    with server.client() as client:
        study_id = real_study(client)
        deleted_id = create_study(client)
    config = CONFIG + f'\n[parameters]\nstudy_id = "{study_id}"\n'
    # DELETE's id is pinned to a study deleted beforehand (below), so a stateful "create,
    # then delete what was created" scenario deletes that one instead and gets its 404:
    # ST302 would blame the created study. The other test keeps the check.
    config += (
        '\n[[operations]]\ninclude-name = "DELETE /v1/studies/{study_id}"\n'
        f'parameters = {{ study_id = "{deleted_id}" }}\n'
    )
    st_run(server, config, tmp_path, "--exclude-checks", "ensure_resource_availability")
    with server.client() as client:
        study = client.get(f"/v1/studies/{study_id}")
        deleted = client.get(f"/v1/studies/{deleted_id}")
    assert study.status_code == 200, study.text  # DELETE went to its own study
    assert study.json()["n_trials"] > 4, study.text  # the run's asks reached the study
    assert deleted.status_code == 404, deleted.text  # and DELETE reached that one


# What schemathesis found, pinned: a random run finds each only with some seeds.


def test_integer_fields_take_integral_json_numbers(client: httpx.Client) -> None:
    """JSON Schema's ``integer`` is any number without a fractional part, so ``5.0`` is
    valid by the document; the service takes it as 5 in every integer field of a request."""
    body = study_body(n_initial=2.0, seed=11.0)
    body["space"] |= {"n_components": 3.0, "n_dims": 2.0}
    body["space"]["gmr"] = {"inputs": [0.0], "grid": {"low": -2, "high": 2, "n": 21.0}}
    body["space"]["gmr"]["windows"] = 3.0
    response = client.post("/v1/studies", json=body)
    assert response.status_code == 201, response.text
    study = response.json()
    assert (study["n_initial"], study["seed"]) == (2, 11)
    assert isinstance(study["n_initial"], int) and isinstance(study["seed"], int)
    space = study["space"]
    assert (space["n_components"], space["n_dims"]) == (3, 2)
    assert space["gmr"]["inputs"] == [0] and space["gmr"]["grid"]["n"] == 21
    assert space["gmr"]["windows"] == 3
    asked = client.post(f"/v1/studies/{study['id']}/ask", json={"count": 2.0})
    assert asked.status_code == 200, asked.text
    assert len(asked.json()["trials"]) == 2


@pytest.mark.parametrize("count", [1.5, True, "2"], ids=["fraction", "boolean", "string"])
def test_integer_fields_refuse_what_is_not_an_integer(client: httpx.Client, count: object) -> None:
    study_id = create_study(client)
    response = client.post(f"/v1/studies/{study_id}/ask", json={"count": count})
    assert_error(response, 422, field="count")
    assert client.get(f"/v1/studies/{study_id}/trials").json()["trials"] == []


def _schemas(node: object) -> Iterator[dict[str, object]]:
    """Every JSON Schema object under ``node`` (dicts of the document, depth first)."""
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _schemas(value)
    elif isinstance(node, list):
        for value in node:
            yield from _schemas(value)


def test_map_keys_pattern_is_in_the_openapi_document(client: httpx.Client) -> None:
    """Metric names are the keys of ``values``: the document states their pattern in
    ``propertyNames``, so a key the service refuses is invalid by the document too
    (``patternProperties`` would let any other key through)."""
    document = client.get("/openapi.json").json()
    assert not [s for s in _schemas(document) if "patternProperties" in s]
    schemas = document["components"]["schemas"]
    for model in ("TellRequest", "AttachRequest"):
        values = schemas[model]["properties"]["values"]
        (mapping,) = [s for s in values.get("anyOf", [values]) if s.get("type") == "object"]
        assert mapping["propertyNames"] == {
            "pattern": METRIC_NAME_PATTERN,
            "minLength": 1,
            "maxLength": 64,
        }
        assert mapping["additionalProperties"] == {"type": "number"}
    study_id = create_study(client)
    (trial,) = ask(client, study_id)
    response = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": {"1cost": 1.0}}
    )
    assert_error(response, 422)

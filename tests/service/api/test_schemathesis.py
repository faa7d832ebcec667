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
  ``DELETE`` is left out: it would remove that study half-way through the run.

Two settings are tuned, both because the schema cannot say what the service checks:

* ``positive_data_acceptance`` accepts 422. A body valid by the schema may still be refused
  by checks no JSON Schema expresses (a covariance must be positive definite, a policy's
  shapes must agree and fit the study's space, a tell must carry the study's metric); the
  422 names the field.
* ``random-ids`` leaves out ``GET /best``: on a study without completed trials it answers
  404 ``no_completed_trials`` (documented), which ``ensure_resource_availability`` takes
  for a created study gone missing. ``real-study`` covers it.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.service.api.bodies import ask, create_study, policy_body, tell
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
    st_run(server, CONFIG, tmp_path, "--exclude-path", "/v1/studies/{study_id}/best")


def test_every_operation_on_a_real_study(server: LiveServer, tmp_path: Path) -> None:
    with server.client() as client:
        study_id = real_study(client)
    config = CONFIG + f'\n[parameters]\nstudy_id = "{study_id}"\n'
    st_run(server, config, tmp_path, "--exclude-method", "DELETE")
    with server.client() as client:  # the run reached the study: its asks created trials
        study = client.get(f"/v1/studies/{study_id}").json()
    assert study["n_trials"] > 4, study

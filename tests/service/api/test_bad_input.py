"""Bad input is refused with a 4xx and an ``ErrorBody``, never a 500, and changes nothing.

Each test sends one family of bad requests to a study that holds a completed, a pending and
an attached trial, and compares what the API shows of the stored data (the study list and
the study's trials) before and after every request. Bodies are raw JSON text where JSON's
own encoders would refuse them (``NaN``, ``Infinity``, ``1e309``). Failures are collected
per family, so one run shows every case that misbehaves.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import httpx
import pytest

from tests.service.api.bodies import (
    ask,
    assert_error,
    create_study,
    policy_body,
    stored_state,
    study_body,
    tell,
)
from tests.service.api.live_server import LiveServer, live_server, service_settings

MAX_BODY_BYTES = 4096


@dataclass(frozen=True)
class Prepared:
    client: httpx.Client
    study_id: str
    pending_id: str
    completed_id: str


@dataclass(frozen=True)
class BadRequest:
    """One bad request. ``body`` is raw text; ``STUDY`` and ``TRIAL`` (the pending trial's
    id) are substituted. ``field`` is the field the error must name: exactly, or by prefix
    when it ends with ``*``; ``None`` means the error names no field; ``...``: not checked."""

    name: str
    path: str
    body: str | bytes | None
    status: int | tuple[int, ...] = 422
    field: Any = ...
    method: str = "POST"
    content_type: str | None = "application/json"


@pytest.fixture
def small_server(database_url: str) -> Iterator[LiveServer]:
    settings = service_settings(database_url, max_body_bytes=MAX_BODY_BYTES)
    with live_server(settings) as running:
        yield running


@pytest.fixture
def prepared(small_server: LiveServer) -> Iterator[Prepared]:
    with small_server.client() as client:
        study_id = create_study(client, n_initial=10)
        completed, pending = ask(client, study_id, count=2, worker_id="robot-1")
        tell(client, study_id, completed["id"], 0.5)
        response = client.post(
            f"/v1/studies/{study_id}/trials",
            json={"policy": policy_body(0.3), "values": {"cost": 0.7}},
        )
        assert response.status_code == 201
        yield Prepared(client, study_id, pending["id"], completed["id"])


def substitute(text: str, prepared: Prepared) -> str:
    return text.replace("STUDY", prepared.study_id).replace("TRIAL", prepared.pending_id)


def refuse_all(prepared: Prepared, cases: Sequence[BadRequest]) -> None:
    """Send every case; fail listing each that was not refused as it should have been."""
    client = prepared.client
    failures = []
    for case in cases:
        before = stored_state(client, prepared.study_id)
        body = case.body
        if isinstance(body, str):
            body = substitute(body, prepared).encode()
        # A fresh connection per bad request: after a 500 the server drops the connection,
        # and the next request on it would fail instead of showing the next case.
        headers = {"connection": "close"}
        if case.content_type:
            headers["content-type"] = case.content_type
        response = client.request(
            case.method, substitute(case.path, prepared), content=body, headers=headers
        )
        problem = _problem(case, response)
        if problem is None and stored_state(client, prepared.study_id) != before:
            problem = "the stored study or trials changed"
        if problem is not None:
            failures.append(f"{case.name}: {problem}: {response.status_code} {response.text}")
    assert not failures, "\n".join(failures)


def _problem(case: BadRequest, response: httpx.Response) -> str | None:
    expected = case.status if isinstance(case.status, tuple) else (case.status,)
    if response.status_code not in expected:
        return f"expected status {' or '.join(map(str, expected))}"
    try:
        error = assert_error(response, response.status_code)
    except AssertionError as exc:
        return f"not an ErrorBody ({exc})"
    if case.field is ...:
        return None
    if isinstance(case.field, str) and case.field.endswith("*"):
        if error.field is None or not error.field.startswith(case.field[:-1]):
            return f"expected a field starting with {case.field[:-1]!r}"
    elif error.field != case.field:
        return f"expected field {case.field!r}"
    return None


TELL = "/v1/studies/STUDY/tell"
ASK = "/v1/studies/STUDY/ask"
ATTACH = "/v1/studies/STUDY/trials"
PREDICT = "/v1/studies/STUDY/predict"
CREATE = "/v1/studies"


def with_policy(policy: dict[str, Any], cost: str = "1.0") -> str:
    return '{"policy": ' + json.dumps(policy) + ', "values": {"cost": ' + cost + "}}"


def changed_policy(path: Sequence[Any], value: Any) -> dict[str, Any]:
    """``policy_body(0.3)`` with the entry at ``path`` replaced by ``value``."""
    policy = policy_body(0.3)
    target: Any = policy
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return policy


# -------------------------------------------------------------------------- families


NON_FINITE = ["NaN", "Infinity", "-Infinity", "1e309", "-1e309"]


def test_non_finite_numbers_are_422(prepared: Prepared) -> None:
    cases = []
    for text in NON_FINITE:
        cases += [
            BadRequest(
                f"tell cost {text}",
                TELL,
                '{"trial_id": "TRIAL", "values": {"cost": ' + text + "}}",
                field="values.cost",
            ),
            BadRequest(
                f"tell other metric {text}",
                TELL,
                '{"trial_id": "TRIAL", "values": {"cost": 1.0, "f1": ' + text + "}}",
                field="values.f1",
            ),
            BadRequest(f"attach cost {text}", ATTACH, with_policy(policy_body(), text)),
            BadRequest(
                f"attach mean {text}",
                ATTACH,
                with_policy(policy_body()).replace(
                    json.dumps(policy_body()["means"][1][0]), text, 1
                ),
                field="policy.means[1][0]",
            ),
            BadRequest(f"ask count {text}", ASK, '{"count": ' + text + "}", field="count"),
            BadRequest(
                f"predict covariance {text}",
                PREDICT,
                '{"policies": [' + json.dumps(policy_body()).replace("0.0225", text) + "]}",
                field="policies[0].covariances[0][1][1]",
            ),
            BadRequest(
                f"create with a mean bound {text}",
                CREATE,
                json.dumps(study_body()).replace("2.0", text, 1),
                field="space.mean_bounds*",
            ),
        ]
    refuse_all(prepared, cases)


def test_wrong_shapes_are_422(prepared: Prepared) -> None:
    ragged = changed_policy(["means", 1], [1.5])
    short_cov = changed_policy(["covariances", 2], [[0.0625]])
    extra_weight = changed_policy(["weights"], [0.25, 0.25, 0.25, 0.25])
    wrong_d = [[0.5, 0.0, 0.0], [1.5, 0.1, 0.0], [-1.5, 0.0, 0.0]]
    three_d = changed_policy(["means"], wrong_d)
    three_d["covariances"] = [[[0.01, 0, 0], [0, 0.02, 0], [0, 0, 0.03]]] * 3
    cases = [
        BadRequest("ragged means", ATTACH, with_policy(ragged), field="policy.means[1]"),
        BadRequest(
            "1 x 1 covariance", ATTACH, with_policy(short_cov), field="policy.covariances[2]"
        ),
        BadRequest("four weights", ATTACH, with_policy(extra_weight), field="policy.means"),
        BadRequest("three dimensions", ATTACH, with_policy(three_d), field="policy.means"),
        BadRequest("means a number", ATTACH, with_policy(changed_policy(["means"], 1.0))),
        BadRequest("policy a list", ATTACH, '{"policy": [], "values": {"cost": 1}}'),
        BadRequest(
            "predict three dimensions",
            PREDICT,
            json.dumps({"policies": [policy_body(), three_d]}),
            field="policies[1].means",
        ),
        BadRequest("predict no policies", PREDICT, '{"policies": []}', field="policies"),
        BadRequest("tell values a list", TELL, '{"trial_id": "TRIAL", "values": [1.0]}'),
        BadRequest("tell values empty", TELL, '{"trial_id": "TRIAL", "values": {}}'),
        BadRequest("tell values a string", TELL, '{"trial_id": "TRIAL", "values": {"cost": "x"}}'),
        BadRequest("tell a bad metric name", TELL, '{"trial_id": "TRIAL", "values": {"1x": 1}}'),
        BadRequest("tell without trial", TELL, '{"values": {"cost": 1.0}}', field="trial_id"),
        BadRequest(
            "tell values and failed",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": 1.0}, "status": "failed"}',
        ),
        BadRequest(
            "tell unknown status",
            TELL,
            '{"trial_id": "TRIAL", "status": "cancelled"}',
            field="status",
        ),
        BadRequest(
            "tell unknown field",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": 1.0}, "cost": 1.0}',
            field="cost",
        ),
        BadRequest("ask unknown field", ASK, '{"count": 1, "priority": 2}', field="priority"),
    ]
    refuse_all(prepared, cases)


def test_invalid_covariances_and_weights_are_422(prepared: Prepared) -> None:
    def cov(k: int, matrix: list[list[float]]) -> dict[str, Any]:
        return changed_policy(["covariances", k], matrix)

    cases = [
        BadRequest(
            "non-symmetric covariance",
            ATTACH,
            with_policy(cov(1, [[0.04, 0.001], [0.0, 0.02]])),
            field="policy.covariances[1]",
        ),
        BadRequest(
            "indefinite covariance",
            ATTACH,
            with_policy(cov(0, [[0.01, 0.1], [0.1, 0.01]])),
            field="policy.covariances[0]",
        ),
        BadRequest(
            "negative variance",
            ATTACH,
            with_policy(cov(2, [[-0.0625, 0.0], [0.0, 0.03]])),
            field="policy.covariances[2]",
        ),
        BadRequest(
            "zero covariance",
            ATTACH,
            with_policy(cov(2, [[0.0, 0.0], [0.0, 0.0]])),
            field="policy.covariances[2]",
        ),
        BadRequest(
            "predict indefinite covariance",
            PREDICT,
            json.dumps({"policies": [cov(0, [[0.01, 0.1], [0.1, 0.01]])]}),
            field="policies[0].covariances[0]",
        ),
        BadRequest(
            "weights sum to 1.5",
            ATTACH,
            with_policy(changed_policy(["weights"], [0.5, 0.5, 0.5])),
            field="policy.weights",
        ),
        BadRequest(
            "a negative weight",
            ATTACH,
            with_policy(changed_policy(["weights"], [-0.2, 0.6, 0.6])),
            field="policy.weights",
        ),
        BadRequest(
            "weights sum to 0.9",
            PREDICT,
            json.dumps({"policies": [changed_policy(["weights"], [0.3, 0.3, 0.3])]}),
            field="policies[0].weights",
        ),
    ]
    refuse_all(prepared, cases)


GRID = {"low": 0.0, "high": 2.0, "n": 21}


def study_with(**changes: Any) -> str:
    body = study_body()
    for key, value in changes.items():
        if key.startswith("space_"):
            body["space"][key.removeprefix("space_")] = value
        else:
            body[key] = value
    return json.dumps(body)


def test_invalid_studies_are_422(prepared: Prepared) -> None:
    cases = [
        BadRequest("unknown kernel", CREATE, study_with(kernel="rbf"), field="kernel"),
        BadRequest(
            "unknown goal",
            CREATE,
            study_with(objective={"metric": "cost", "goal": "minimise"}),
            field="objective.goal",
        ),
        BadRequest(
            "bad metric name",
            CREATE,
            study_with(objective={"metric": "1 cost"}),
            field="objective.metric",
        ),
        BadRequest(
            "no components", CREATE, study_with(space_n_components=0), field="space.n_components"
        ),
        BadRequest(
            "33 components", CREATE, study_with(space_n_components=33), field="space.n_components"
        ),
        BadRequest(
            "low above high",
            CREATE,
            study_with(space_mean_bounds=[[1.0, 0.0], [-0.5, 0.5]]),
            field="space.mean_bounds[0][0]",
        ),
        BadRequest(
            "two boxes for three components",
            CREATE,
            study_with(space_mean_bounds=[[[0.0, 1.0], [0.0, 1.0]]] * 2),
            field="space.mean_bounds",
        ),
        BadRequest(
            "zero std bound",
            CREATE,
            study_with(space_std_bounds=[0.0, 0.3]),
            field="space.std_bounds[0]",
        ),
        BadRequest(
            "unknown covariance",
            CREATE,
            study_with(space_covariance="banded"),
            field="space.covariance",
        ),
        BadRequest(
            "trajectory kernel without gmr",
            CREATE,
            study_with(kernel="trajectory", space_gmr=None),
            field="kernel",
        ),
        BadRequest(
            "trust region shrinking below its restart length",
            CREATE,
            study_with(trust_region={"initial_length": 0.1, "min_length": 0.2}),
            field="trust_region.min_length",
        ),
        BadRequest(
            "trust region capped below its start",
            CREATE,
            study_with(trust_region={"initial_length": 0.9, "max_length": 0.5}),
            field="trust_region.max_length",
        ),
        BadRequest(
            "trust region of negative length",
            CREATE,
            study_with(trust_region={"initial_length": -0.5}),
            field="trust_region.initial_length",
        ),
        BadRequest(
            "divergence bound without a centre",
            CREATE,
            study_with(divergence_bound=1.0),
            field="divergence_bound",
        ),
        BadRequest(
            "negative divergence bound",
            CREATE,
            study_with(divergence_bound=-1.0),
            field="divergence_bound",
        ),
        BadRequest(
            "start at centre not a boolean",
            CREATE,
            study_with(start_at_centre="yes"),
            field="start_at_centre",
        ),
        BadRequest(
            "trust region with no failure tolerance",
            CREATE,
            study_with(trust_region={"failure_tolerance": 0}),
            field="trust_region.failure_tolerance",
        ),
        BadRequest(
            "gmr input outside the dimensions",
            CREATE,
            study_with(space_gmr={"inputs": [2], "grid": GRID}),
            field="space.gmr.inputs[0]",
        ),
        BadRequest(
            "gmr without an output dimension",
            CREATE,
            study_with(space_gmr={"inputs": [0, 1], "points": [[0.0, 0.0], [1.0, 1.0]]}),
            field="space.gmr.inputs",
        ),
        BadRequest(
            "gmr input twice",
            CREATE,
            study_with(space_gmr={"inputs": [0, 0], "points": [[0.0, 0.0], [1.0, 1.0]]}),
            field="space.gmr.inputs",
        ),
        BadRequest(
            "gmr grid of one point",
            CREATE,
            study_with(space_gmr={"inputs": [0], "grid": {**GRID, "n": 1}}),
            field="space.gmr.grid.n",
        ),
        BadRequest(
            "gmr grid of 513 points",
            CREATE,
            study_with(space_gmr={"inputs": [0], "grid": {**GRID, "n": 513}}),
            field="space.gmr.grid.n",
        ),
        BadRequest(
            "gmr grid high below low",
            CREATE,
            study_with(space_gmr={"inputs": [0], "grid": {"low": 1.0, "high": 0.0}}),
            field="space.gmr.grid.high",
        ),
        BadRequest(
            "gmr with grid and points",
            CREATE,
            study_with(space_gmr={"inputs": [0], "grid": GRID, "points": [[0.0], [1.0]]}),
            field="space.gmr.grid",
        ),
        BadRequest(
            "gmr points of the wrong width",
            CREATE,
            study_with(space_gmr={"inputs": [0], "points": [[0.0, 1.0], [1.0, 2.0]]}),
            field="space.gmr.points[0]",
        ),
        BadRequest(
            "gmr with more windows than points",
            CREATE,
            study_with(space_gmr={"inputs": [0], "grid": {**GRID, "n": 3}, "windows": 4}),
            field="space.gmr.windows",
        ),
        BadRequest(
            "gmr input not an integer",
            CREATE,
            study_with(space_gmr={"inputs": [0.5], "grid": GRID}),
            field="space.gmr.inputs[0]",
        ),
        BadRequest("n_initial 0", CREATE, study_with(n_initial=0), field="n_initial"),
        BadRequest("negative seed", CREATE, study_with(seed=-1), field="seed"),
        BadRequest("huge seed", CREATE, study_with(seed=10**30), field="seed"),
        BadRequest("empty name", CREATE, study_with(name=""), field="name"),
        BadRequest("unknown field", CREATE, study_with(owner="me"), field="owner"),
        BadRequest(
            "no space", CREATE, '{"name": "x", "objective": {"metric": "c"}}', field="space"
        ),
    ]
    refuse_all(prepared, cases)


def test_counts_outside_1_to_64_are_422(prepared: Prepared) -> None:
    counts = ["0", "-1", str(10**6), str(10**400), "2.5", '"two"', "null"]
    cases = [BadRequest(f"count {c}", ASK, '{"count": ' + c + "}", field="count") for c in counts]
    refuse_all(prepared, cases)


def test_malformed_json_is_refused(prepared: Prepared) -> None:
    bodies = [
        '{"count": 1',
        "{count: 1}",
        '{"count": 1,}',
        "[]",
        '"count"',
        "{'count': 1}",
        '{"count": 1} {"count": 2}',
    ]
    # An empty body (and JSON null, "no body") is not among them: every ask field has a
    # default, so an ask may have no body (issue 17; tests/service/api/test_newcomer_answers.py).
    cases = [BadRequest(f"ask body {b!r}", ASK, b, status=(400, 422)) for b in bodies]
    cases += [
        BadRequest("tell body cut short", TELL, '{"trial_id": "TRIAL", "val', status=(400, 422)),
        BadRequest("invalid UTF-8", ASK, b'{"worker_id": "\xff\xfe"}', status=(400, 422)),
        BadRequest("nested 1000 deep", ASK, "[" * 1000 + "]" * 1000, status=(400, 422)),
    ]
    refuse_all(prepared, cases)


def test_malformed_json_is_422_naming_no_field(prepared: Prepared) -> None:
    """A body that is not JSON has no field to name (not the decoder's character offset)."""
    refuse_all(prepared, [BadRequest("cut short", ASK, '{"count": 1', field=None)])


def test_wrong_content_type_is_refused(prepared: Prepared) -> None:
    tell_body = '{"trial_id": "TRIAL", "values": {"cost": 1.0}}'
    cases = [
        BadRequest("text/plain", TELL, tell_body, status=(415, 422), content_type="text/plain"),
        BadRequest("no content type", TELL, tell_body, status=(415, 422), content_type=None),
        BadRequest(
            "form",
            TELL,
            "trial_id=TRIAL&values=1",
            status=(415, 422),
            content_type="application/x-www-form-urlencoded",
        ),
        BadRequest(
            "xml", ASK, "<ask count='1'/>", status=(415, 422), content_type="application/xml"
        ),
    ]
    refuse_all(prepared, cases)


def test_over_long_strings_are_422(prepared: Prepared) -> None:
    cases = [
        BadRequest("worker_id 129", ASK, json.dumps({"worker_id": "w" * 129}), field="worker_id"),
        BadRequest(
            "trial_id 65",
            TELL,
            json.dumps({"trial_id": "t" * 65, "values": {"cost": 1}}),
            field="trial_id",
        ),
        BadRequest("name 201", CREATE, study_with(name="n" * 201), field="name"),
        BadRequest(
            "metric 65",
            CREATE,
            study_with(objective={"metric": "m" * 65}),
            field="objective.metric",
        ),
    ]
    refuse_all(prepared, cases)


def test_nul_characters_are_refused_on_every_backend(prepared: Prepared) -> None:
    """PostgreSQL cannot store NUL in text; the API refuses it alike on every backend."""
    cases = [
        BadRequest("worker_id", ASK, json.dumps({"worker_id": "robot\x001"}), field="worker_id"),
        BadRequest("study name", CREATE, study_with(name="reach\x00"), field="name"),
        BadRequest(
            "trial_id",
            TELL,
            json.dumps({"trial_id": "TRIAL\x00", "values": {"cost": 1.0}}),
            status=(404, 422),
        ),
        BadRequest("study id in the path", "/v1/studies/STUDY%00", None, 404, method="GET"),
        BadRequest("ask on a study id with NUL", "/v1/studies/a%00b/ask", "{}", 404),
    ]
    refuse_all(prepared, cases)


def test_body_over_the_limit_is_413(prepared: Prepared) -> None:
    padding = " " * MAX_BODY_BYTES
    cases = [
        BadRequest("tell", TELL, '{"trial_id": "TRIAL", "values": {"cost": 1.0}}' + padding, 413),
        BadRequest("create", CREATE, study_with(name="x") + padding, 413),
        BadRequest("ask", ASK, "{}" + padding, 413),
    ]
    refuse_all(prepared, cases)
    # Just under the limit is fine.
    body = '{"trial_id": "TRIAL", "values": {"cost": 1.0}}'
    body = substitute(body, prepared)
    response = prepared.client.post(
        substitute(TELL, prepared),
        content=body + " " * (MAX_BODY_BYTES - len(body)),
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 200, response.text


def test_chunked_body_over_the_limit_is_413(prepared: Prepared) -> None:
    """A body without Content-Length is counted as it arrives."""
    client = prepared.client
    before = stored_state(client, prepared.study_id)
    body = substitute('{"trial_id": "TRIAL", "values": {"cost": 1.0}}', prepared)

    def chunks() -> Iterator[bytes]:
        yield body.encode()
        for _ in range(4):
            yield b" " * (MAX_BODY_BYTES // 2)

    response = client.post(
        substitute(TELL, prepared), content=chunks(), headers={"content-type": "application/json"}
    )

    assert "content-length" not in response.request.headers
    assert_error(response, 413)
    assert stored_state(client, prepared.study_id) == before


def test_the_study_still_works_after_bad_input(prepared: Prepared) -> None:
    client = prepared.client
    refuse_all(
        prepared,
        [
            BadRequest("NaN", TELL, '{"trial_id": "TRIAL", "values": {"cost": NaN}}'),
            BadRequest("cut short", TELL, '{"trial_id": "TRIAL"', status=(400, 422)),
        ],
    )
    told = tell(client, prepared.study_id, prepared.pending_id, 0.25)
    assert told["status"] == "completed"
    assert ask(client, prepared.study_id, worker_id="robot-1")[0]["number"] == 3

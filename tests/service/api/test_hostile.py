"""Hostile input on every writing route: a 4xx naming the field, and not one row changed.

A table of bad requests (non-finite numbers, huge arrays, deep nesting, a 10 MB body, wrong
content types, malformed policies, out-of-range counts, wrong types, missing and unknown
fields, bad ids, ...) is sent to create, ask, tell, attach, predict and delete. Each must get
the 4xx its row names, an ``ErrorBody`` whose ``field`` names the offending field (and whose
``detail`` mentions it) where there is one, and leave the database exactly as it was: every
row of every table, read straight from the database by SQLAlchemy reflection, before and
after each request. On SQLite and PostgreSQL.

The study the requests aim at has a completed, a pending and an attached trial, and a fitted
model (a predict already ran, so that a refused predict has nothing left to fit).
"""

from __future__ import annotations

import dataclasses
import json
import re
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from sqlalchemy import MetaData, create_engine, select
from sqlalchemy.pool import NullPool

from gmmbo.client.schema import ErrorBody
from gmmbo.service.storage.engine import normalise_database_url
from tests.service.api.bodies import ask, create_study, policy_body, study_body, tell
from tests.service.api.live_server import LiveServer, live_server, service_settings

TEN_MB = 10 * 1024 * 1024
ANY_4XX = tuple(range(400, 500))


@dataclass(frozen=True)
class Bad:
    """One hostile request.

    ``body`` is raw text (JSON's own encoders refuse NaN, say) or bytes, or a function that
    builds it (for the large ones); ``STUDY``, ``TRIAL`` (the pending trial) and ``DONE``
    (the completed one) are replaced in ``path`` and in text bodies. ``field``: the field the
    error must name (exactly; by prefix if it ends with ``*``), ``None`` for an error that
    names no field, ``...`` when either is right.
    """

    name: str
    path: str
    body: str | bytes | Callable[[], bytes] | None
    status: int | tuple[int, ...] = 422
    field: Any = ...
    method: str = "POST"
    content_type: str | None = "application/json"


CREATE, ASK, TELL = "/v1/studies", "/v1/studies/STUDY/ask", "/v1/studies/STUDY/tell"
ATTACH, PREDICT, STUDY = (
    "/v1/studies/STUDY/trials",
    "/v1/studies/STUDY/predict",
    "/v1/studies/STUDY",
)
NON_FINITE = ("NaN", "Infinity", "-Infinity", "1e309", "-1e309")
WRONG_CONTENT_TYPES = (
    "text/plain",
    "application/x-www-form-urlencoded",
    "multipart/form-data; boundary=x",
    "application/xml",
    "application/octet-stream",
    None,
)
BAD_STUDY_IDS = (
    ("unknown hex id", "0" * 32, 404),
    ("short id", "0123", 404),
    ("uppercase hex id", "A" * 32, 404),
    ("33 characters", "a" * 33, 404),
    ("path traversal", "..%2F..%2Fetc%2Fpasswd", 404),
    ("NUL in the id", "a%00b", 404),
    ("SQL in the id", "x'%20OR%20'1'='1", 404),
    ("4 kB id", "a" * 4096, 404),
)


def dumps(value: Any) -> str:
    return json.dumps(value)


def with_path(value: Any, path: list[Any], replacement: Any) -> Any:
    """A deep copy of ``value`` with the entry at ``path`` replaced."""
    copied = json.loads(json.dumps(value))
    target = copied
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = replacement
    return copied


def raw_replace(value: Any, path: list[Any], text: str) -> str:
    """``value`` as JSON text with the number at ``path`` written as ``text`` (e.g. NaN)."""
    marker = 123456.789
    return dumps(with_path(value, path, marker)).replace(str(marker), text)


def nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


def big(prefix: bytes, size: int = TEN_MB) -> Callable[[], bytes]:
    """A JSON body of ``size`` bytes: ``prefix`` then a long string."""

    def build() -> bytes:
        return prefix + b'"' + b"a" * (size - len(prefix) - 3) + b'"}'

    return build


# ------------------------------------------------------------------------------ the table


def common_cases(route: str, path: str, valid: str, *, body_optional: bool = False) -> list[Bad]:
    """What every route with a JSON body must refuse: its body's shape and transport.

    ``body_optional``: every field has a default (ask), so no body (or ``null``) is valid.
    """
    cases = [
        Bad(f"{route}: 10 MB body", path, big(valid[:-1].encode() + b', "pad": '), 413, None),
        Bad(f"{route}: nested 100000 deep", path, nested(100_000), 422, None),
        Bad(f"{route}: nested 100 deep", path, nested(100), 422, None),
        Bad(f"{route}: not JSON", path, "{'count': 1}", 422, None),
        Bad(f"{route}: cut short", path, valid[: len(valid) // 2], 422, None),
    ]
    if not body_optional:
        cases += [
            Bad(f"{route}: empty body", path, "", 422, None),
            Bad(f"{route}: null", path, "null", 422),
        ]
    cases += [
        Bad(f"{route}: a list", path, "[]", 422),
        Bad(f"{route}: a string", path, '"x"', 422),
        Bad(f"{route}: two documents", path, valid + valid, 422, None),
        Bad(f"{route}: invalid UTF-8", path, b'{"name": "\xff\xfe"}', 422, None),
        Bad(f"{route}: unknown field", path, valid[:-1] + ', "owner": "me"}', 422, "owner"),
    ]
    for content_type in WRONG_CONTENT_TYPES:
        cases.append(
            Bad(
                f"{route}: content type {content_type}",
                path,
                valid,
                415,
                None,
                "POST",
                content_type,
            )
        )
    if "STUDY" in path:
        for name, study_id, status in BAD_STUDY_IDS:
            cases.append(
                Bad(f"{route}: {name}", path.replace("STUDY", study_id), valid, status, None)
            )
    return cases


def create_cases() -> list[Bad]:
    body = study_body()
    valid = dumps(body)

    def with_(path: list[Any], value: Any) -> str:
        return dumps(with_path(body, path, value))

    cases = common_cases("create", CREATE, valid)
    for text in NON_FINITE:
        mean_bound = ["space", "mean_bounds", 0, 0, 1]
        cases.append(
            Bad(
                f"create: mean bound {text}",
                CREATE,
                raw_replace(body, mean_bound, text),
                422,
                "space.mean_bounds*",
            )
        )
        std_bound = ["space", "std_bounds", 0, 1]
        cases.append(
            Bad(
                f"create: std bound {text}",
                CREATE,
                raw_replace(body, std_bound, text),
                422,
                "space.std_bounds*",
            )
        )
    cases += [
        Bad(
            "create: 50000 mean bounds",
            CREATE,
            with_(["space", "mean_bounds"], [[0.0, 1.0]] * 50_000),
            422,
            "space.mean_bounds*",
        ),
        Bad("create: a 100 kB name", CREATE, with_(["name"], "n" * 100_000), 422, "name"),
        Bad("create: empty name", CREATE, with_(["name"], ""), 422, "name"),
        Bad("create: NUL in the name", CREATE, with_(["name"], "a\x00b"), 422, "name"),
        Bad("create: name a number", CREATE, with_(["name"], 42), 422, "name"),
        Bad(
            "create: no space",
            CREATE,
            dumps({k: v for k, v in body.items() if k != "space"}),
            422,
            "space",
        ),
        Bad(
            "create: no objective",
            CREATE,
            dumps({k: v for k, v in body.items() if k != "objective"}),
            422,
            "objective",
        ),
        Bad(
            "create: 0 components",
            CREATE,
            with_(["space", "n_components"], 0),
            422,
            "space.n_components",
        ),
        Bad(
            "create: 10^6 components",
            CREATE,
            with_(["space", "n_components"], 10**6),
            422,
            "space.n_components",
        ),
        Bad("create: -1 dimensions", CREATE, with_(["space", "n_dims"], -1), 422, "space.n_dims"),
        Bad(
            "create: low above high",
            CREATE,
            with_(["space", "mean_bounds", 1, 0], [2.0, 1.0]),
            422,
            "space.mean_bounds[1][0]",
        ),
        Bad(
            "create: two boxes for three components",
            CREATE,
            with_(["space", "mean_bounds"], body["space"]["mean_bounds"][:2]),
            422,
            "space.mean_bounds",
        ),
        Bad(
            "create: empty mean bounds",
            CREATE,
            with_(["space", "mean_bounds"], []),
            422,
            "space.mean_bounds*",
        ),
        Bad(
            "create: an empty box",
            CREATE,
            with_(["space", "mean_bounds"], [[]]),
            422,
            "space.mean_bounds*",
        ),
        Bad(
            "create: empty boxes before a box",
            CREATE,
            with_(["space", "mean_bounds"], [[], [], [[0.0, 1.0], [0.0, 1.0]]]),
            422,
            "space.mean_bounds*",
        ),
        Bad(
            "create: empty std bounds",
            CREATE,
            with_(["space", "std_bounds"], []),
            422,
            "space.std_bounds*",
        ),
        Bad(
            "create: a bound of three numbers",
            CREATE,
            with_(["space", "mean_bounds", 0, 0], [0.0, 0.5, 1.0]),
            422,
            "space.mean_bounds*",
        ),
        Bad(
            "create: zero std bound",
            CREATE,
            with_(["space", "std_bounds", 0], [0.0, 0.3]),
            422,
            "space.std_bounds[0]",
        ),
        Bad(
            "create: negative std bound",
            CREATE,
            with_(["space", "std_bounds", 1], [-0.2, 0.2]),
            422,
            "space.std_bounds[1]",
        ),
        Bad(
            "create: unknown covariance",
            CREATE,
            with_(["space", "covariance"], "banded"),
            422,
            "space.covariance",
        ),
        Bad(
            "create: correlation bound 1",
            CREATE,
            with_(["space", "correlation_bound"], 1.0),
            422,
            "space.correlation_bound",
        ),
        Bad(
            "create: correlation bounds for diagonal covariances",
            CREATE,
            with_(["space", "correlation_bounds"], [[[-0.1, 0.1]]] * 3),
            422,
            "space.correlation_bounds",
        ),
        Bad(
            "create: weight-logit bounds for equal weights",
            CREATE,
            with_(["space", "weight_logit_bounds"], [[-1.0, 1.0]] * 2),
            422,
            "space.weight_logit_bounds",
        ),
        Bad(
            "create: a centre outside the space",
            CREATE,
            with_(["space", "centre"], with_path(policy_body(), ["means", 1, 0], 5.0)),
            422,
            "space.centre.means[1][0]",
        ),
        Bad(
            "create: a centre of the wrong shape",
            CREATE,
            with_(
                ["space", "centre"],
                {"weights": [1.0], "means": [[0.5, 0.0]], "covariances": [[[0.01, 0], [0, 0.02]]]},
            ),
            422,
            "space.centre.weights",
        ),
        Bad("create: unknown kernel", CREATE, with_(["kernel"], "rbf"), 422, "kernel"),
        Bad(
            "create: unknown goal",
            CREATE,
            with_(["objective", "goal"], "minimise"),
            422,
            "objective.goal",
        ),
        Bad(
            "create: metric with a space",
            CREATE,
            with_(["objective", "metric"], "my cost"),
            422,
            "objective.metric",
        ),
        Bad("create: n_initial 0", CREATE, with_(["n_initial"], 0), 422, "n_initial"),
        Bad("create: n_initial 10^6", CREATE, with_(["n_initial"], 10**6), 422, "n_initial"),
        Bad("create: n_initial 2.5", CREATE, with_(["n_initial"], 2.5), 422, "n_initial"),
        Bad("create: negative seed", CREATE, with_(["seed"], -1), 422, "seed"),
        Bad("create: seed 10^30", CREATE, with_(["seed"], 10**30), 422, "seed"),
        Bad("create: seed false", CREATE, with_(["seed"], False), 422, "seed"),
        Bad(
            "create: 3 components as a string",
            CREATE,
            with_(["space", "n_components"], "3"),
            422,
            "space.n_components",
        ),
        Bad("create: seed a string", CREATE, with_(["seed"], "zero"), 422, "seed"),
        Bad("create: space a list", CREATE, with_(["space"], []), 422, "space"),
    ]
    return cases


def ask_cases() -> list[Bad]:
    valid = '{"count": 1, "worker_id": "robot-9"}'
    cases = common_cases("ask", ASK, valid, body_optional=True)
    for text in NON_FINITE:
        cases.append(Bad(f"ask: count {text}", ASK, '{"count": ' + text + "}", 422, "count"))
    counts = ("0", "-1", "-1000000", "65", str(10**6), str(10**400), "2.5", '"two"', "[1]", "{}")
    for count in counts:
        cases.append(Bad(f"ask: count {count[:12]}", ASK, '{"count": ' + count + "}", 422, "count"))
    cases += [
        Bad("ask: count true", ASK, '{"count": true}', 422, "count"),
        Bad("ask: count as a string", ASK, '{"count": "2"}', 422, "count"),
        Bad(
            "ask: count nested 500 deep",
            ASK,
            '{"count": ' + nested(500).decode() + "}",
            422,
            "count",
        ),
        Bad("ask: empty worker_id", ASK, dumps({"worker_id": ""}), 422, "worker_id"),
        Bad("ask: 100 kB worker_id", ASK, dumps({"worker_id": "w" * 100_000}), 422, "worker_id"),
        Bad("ask: NUL in worker_id", ASK, dumps({"worker_id": "robot\x00"}), 422, "worker_id"),
        Bad("ask: newline in worker_id", ASK, dumps({"worker_id": "robot\n1"}), 422, "worker_id"),
        Bad("ask: worker_id a number", ASK, dumps({"worker_id": 7}), 422, "worker_id"),
        Bad("ask: worker_id a list", ASK, dumps({"worker_id": ["a"] * 10_000}), 422, "worker_id"),
    ]
    return cases


def tell_cases() -> list[Bad]:
    valid = '{"trial_id": "TRIAL", "values": {"cost": 1.0}}'
    cases = common_cases("tell", TELL, valid)
    for text in NON_FINITE:
        cases.append(
            Bad(
                f"tell: cost {text}",
                TELL,
                '{"trial_id": "TRIAL", "values": {"cost": ' + text + "}}",
                422,
                "values.cost",
            )
        )
        cases.append(
            Bad(
                f"tell: other metric {text}",
                TELL,
                '{"trial_id": "TRIAL", "values": {"cost": 1, "f1": ' + text + "}}",
                422,
                "values.f1",
            )
        )
    many = {f"m{i}": 1.0 for i in range(10_000)} | {"cost": 1.0}
    cases += [
        Bad(
            "tell: 10000 metrics", TELL, dumps({"trial_id": "TRIAL", "values": many}), 422, "values"
        ),
        Bad("tell: no trial_id", TELL, '{"values": {"cost": 1.0}}', 422, "trial_id"),
        Bad("tell: no values, not failed", TELL, '{"trial_id": "TRIAL"}', 422, "values"),
        Bad("tell: empty values", TELL, '{"trial_id": "TRIAL", "values": {}}', 422, "values"),
        Bad("tell: values a list", TELL, '{"trial_id": "TRIAL", "values": [1.0]}', 422, "values"),
        Bad(
            "tell: cost a string",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": "low"}}',
            422,
            "values.cost",
        ),
        Bad(
            "tell: cost false",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": false}}',
            422,
            "values.cost",
        ),
        Bad(
            "tell: cost a numeric string",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": "1.5"}}',
            422,
            "values.cost",
        ),
        Bad(
            "tell: cost true",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": true}}',
            422,
            "values.cost",
        ),
        Bad(
            "tell: cost a list",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": [1]}}',
            422,
            "values.cost",
        ),
        Bad(
            "tell: without the study's metric",
            TELL,
            '{"trial_id": "TRIAL", "values": {"f1": 1.0}}',
            422,
            "values.cost",
        ),
        Bad(
            "tell: a metric named 1x",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": 1, "1x": 2}}',
            422,
            "values*",
        ),
        Bad(
            "tell: values and failed",
            TELL,
            '{"trial_id": "TRIAL", "values": {"cost": 1.0}, "status": "failed"}',
            422,
            "values",
        ),
        Bad(
            "tell: unknown status",
            TELL,
            '{"trial_id": "TRIAL", "status": "cancelled"}',
            422,
            "status",
        ),
        Bad(
            "tell: status pending",
            TELL,
            '{"trial_id": "TRIAL", "status": "pending"}',
            422,
            "status",
        ),
        Bad(
            "tell: unknown trial",
            TELL,
            '{"trial_id": "' + "f" * 32 + '", "values": {"cost": 1.0}}',
            404,
            None,
        ),
        Bad(
            "tell: trial id 65 characters",
            TELL,
            dumps({"trial_id": "t" * 65, "values": {"cost": 1}}),
            422,
            "trial_id",
        ),
        Bad(
            "tell: trial id with NUL",
            TELL,
            dumps({"trial_id": "TRIAL\x00", "values": {"cost": 1}}),
            422,
            "trial_id",
        ),
        Bad(
            "tell: trial id a number",
            TELL,
            '{"trial_id": 5, "values": {"cost": 1.0}}',
            422,
            "trial_id",
        ),
        Bad(
            "tell: a finished trial, other values",
            TELL,
            '{"trial_id": "DONE", "values": {"cost": 99.0}}',
            409,
            None,
        ),
        Bad(
            "tell: a finished trial, failed",
            TELL,
            '{"trial_id": "DONE", "status": "failed"}',
            409,
            None,
        ),
    ]
    return cases


def policy_cases(route: str, path: str, wrap: Callable[[str], str], where: str) -> list[Bad]:
    """Malformed and out-of-space policies; ``wrap`` puts a policy's JSON text into a body,
    ``where`` is the policy's field path in it."""
    policy = policy_body(0.3)

    def bad(name: str, value: Any, field: Any, status: int = 422) -> Bad:
        return Bad(f"{route}: {name}", path, wrap(dumps(value)), status, field)

    def changed(entry: list[Any], value: Any) -> Any:
        return with_path(policy, entry, value)

    cases = [
        Bad(
            f"{route}: mean {text}",
            path,
            wrap(raw_replace(policy, ["means", 1, 0], text)),
            422,
            f"{where}.means[1][0]",
        )
        for text in NON_FINITE
    ]
    cases += [
        bad(
            "a non-symmetric covariance",
            changed(["covariances", 1], [[0.04, 0.001], [0.0, 0.02]]),
            f"{where}.covariances[1]",
        ),
        bad(
            "an indefinite covariance",
            changed(["covariances", 0], [[0.01, 0.1], [0.1, 0.01]]),
            f"{where}.covariances[0]",
        ),
        bad(
            "a negative variance",
            changed(["covariances", 2], [[-0.0625, 0.0], [0.0, 0.03]]),
            f"{where}.covariances[2]",
        ),
        bad(
            "a zero covariance",
            changed(["covariances", 2], [[0.0, 0.0], [0.0, 0.0]]),
            f"{where}.covariances[2]",
        ),
        bad(
            "a 1e308 covariance",
            changed(["covariances", 2], [[1e308, 1e308], [1e308, 1e308]]),
            f"{where}.covariances[2]",
        ),
        bad("a mean outside its box", changed(["means", 0, 1], 5.0), f"{where}.means[0][1]"),
        bad("a mean 1e300 away", changed(["means", 2, 0], 1e300), f"{where}.means[2][0]"),
        bad(
            "a std above its bound",
            changed(["covariances", 1], [[0.04, 0.0], [0.0, 1.0]]),
            f"{where}.covariances*",
        ),
        bad(
            "a std below its bound",
            changed(["covariances", 0], [[1e-6, 0.0], [0.0, 0.0225]]),
            f"{where}.covariances*",
        ),
        bad("unequal weights", changed(["weights"], [0.5, 0.25, 0.25]), f"{where}.weights*"),
        bad("weights summing to 1.5", changed(["weights"], [0.5, 0.5, 0.5]), f"{where}.weights"),
        bad("a negative weight", changed(["weights"], [-0.2, 0.6, 0.6]), f"{where}.weights"),
        bad("a 1e308 weight", changed(["weights"], [1e308, 1e308, 1e308]), f"{where}.weights"),
        bad("four components", changed(["weights"], [0.25] * 4), f"{where}.means"),
        bad("ragged means", changed(["means", 1], [1.5]), f"{where}.means[1]"),
        bad("100000 components", changed(["weights"], [1e-5] * 100_000), f"{where}.weights"),
        bad("means a number", changed(["means"], 1.0), f"{where}.means"),
        bad("weights a string", changed(["weights"], "equal"), f"{where}.weights"),
        bad(
            "no covariances",
            {k: v for k, v in policy.items() if k != "covariances"},
            f"{where}.covariances",
        ),
        bad("an unknown field", policy | {"labels": ["a", "b", "c"]}, f"{where}.labels"),
        bad("the policy a list", [], where),
    ]
    return cases


def attach_cases() -> list[Bad]:
    policy = policy_body(0.3)
    valid = dumps({"policy": policy, "values": {"cost": 1.0}})

    def wrap(policy_text: str) -> str:
        return '{"policy": ' + policy_text + ', "values": {"cost": 1.0}}'

    cases = common_cases("attach", ATTACH, valid)
    cases += policy_cases("attach", ATTACH, wrap, "policy")
    for text in NON_FINITE:
        cases.append(
            Bad(
                f"attach: cost {text}",
                ATTACH,
                valid.replace('"cost": 1.0', '"cost": ' + text),
                422,
                "values.cost",
            )
        )
    cases += [
        Bad("attach: no values", ATTACH, dumps({"policy": policy}), 422, "values"),
        Bad("attach: no policy", ATTACH, '{"values": {"cost": 1.0}}', 422, "policy"),
        Bad(
            "attach: without the study's metric",
            ATTACH,
            dumps({"policy": policy, "values": {"f1": 1.0}}),
            422,
            "values.cost",
        ),
    ]
    return cases


def predict_cases() -> list[Bad]:
    policy = policy_body(0.3)
    valid = dumps({"policies": [policy]})

    def wrap(policy_text: str) -> str:
        return '{"policies": [' + dumps(policy_body(0.1)) + ", " + policy_text + "]}"

    cases = common_cases("predict", PREDICT, valid)
    cases += policy_cases("predict", PREDICT, wrap, "policies[1]")
    cases += [
        Bad("predict: no policies", PREDICT, '{"policies": []}', 422, "policies"),
        Bad(
            "predict: 1001 policies", PREDICT, dumps({"policies": [policy] * 1001}), 422, "policies"
        ),
        Bad("predict: policies missing", PREDICT, "{}", 422, "policies"),
        Bad("predict: policies an object", PREDICT, dumps({"policies": policy}), 422, "policies"),
    ]
    return cases


def delete_cases() -> list[Bad]:
    cases = [
        Bad(f"delete: {name}", f"/v1/studies/{study_id}", None, status, None, "DELETE", None)
        for name, study_id, status in BAD_STUDY_IDS
    ]
    cases += [
        Bad("delete: the collection", CREATE, None, 405, None, "DELETE", None),
        Bad("delete: a study's trials", ATTACH, None, 405, None, "DELETE", None),
        Bad(
            "delete: one trial (no such route, or a read-only one)",
            "/v1/studies/STUDY/trials/TRIAL",
            None,
            (404, 405),
            None,
            "DELETE",
            None,
        ),
        Bad("delete: PUT on a study instead", STUDY, dumps(study_body()), 405, None, "PUT"),
        Bad("delete: PATCH on a study instead", STUDY, '{"name": "x"}', 405, None, "PATCH"),
    ]
    return cases


ROUTES: dict[str, Callable[[], list[Bad]]] = {
    "create": create_cases,
    "ask": ask_cases,
    "tell": tell_cases,
    "attach": attach_cases,
    "predict": predict_cases,
    "delete": delete_cases,
}


def all_cases() -> list[Bad]:
    return [case for cases in ROUTES.values() for case in cases()]


# ------------------------------------------------------------------------------ the checks


@dataclass(frozen=True)
class Target:
    server: LiveServer
    rows: DatabaseRows
    study_id: str
    pending_id: str
    completed_id: str

    def substitute(self, text: str) -> str:
        return (
            text.replace("STUDY", self.study_id)
            .replace("TRIAL", self.pending_id)
            .replace("DONE", self.completed_id)
        )

    def with_new_pending_trial(self) -> Target:
        """After a request that was wrongly accepted: the next ones aim at a fresh trial."""
        with self.server.client() as client:
            (trial,) = ask(client, self.study_id, worker_id=f"robot-{uuid.uuid4().hex[:8]}")
        return dataclasses.replace(self, pending_id=trial["id"])


class DatabaseRows:
    """Reads every row of every table straight from the database (reflected once)."""

    def __init__(self, url: str) -> None:
        self.engine = create_engine(normalise_database_url(url), poolclass=NullPool)
        self.metadata = MetaData()
        self.metadata.reflect(self.engine)

    def __call__(self) -> dict[str, list[str]]:
        """Each row as canonical JSON, sorted: equal dumps iff no row changed."""
        with self.engine.connect() as connection:
            return {
                name: sorted(
                    json.dumps(dict(row._mapping), sort_keys=True, default=str)
                    for row in connection.execute(select(table))
                )
                for name, table in self.metadata.tables.items()
            }

    def close(self) -> None:
        self.engine.dispose()


@pytest.fixture
def target(database_url: str) -> Iterator[Target]:
    # Fits happen only on the request path: nothing changes the database behind the test.
    with live_server(service_settings(database_url), background_fits=False) as server:
        with server.client() as client:
            study_id = create_study(client, n_initial=10)
            completed, pending = ask(client, study_id, count=2, worker_id="robot-1")
            tell(client, study_id, completed["id"], 0.5)
            attached = client.post(
                f"/v1/studies/{study_id}/trials",
                json={"policy": policy_body(0.6), "values": {"cost": 0.7}},
            )
            assert attached.status_code == 201, attached.text
            # Fit the model now, so that a refused predict finds nothing left to fit.
            warm = client.post(
                f"/v1/studies/{study_id}/predict", json={"policies": [policy_body()]}
            )
            assert warm.status_code == 200, warm.text
        rows = DatabaseRows(database_url)
        try:
            yield Target(server, rows, study_id, pending["id"], completed["id"])
        finally:
            rows.close()


def problem_with(case: Bad, response: httpx.Response) -> str | None:
    """What is wrong with ``response`` to ``case``, or ``None``."""
    expected = case.status if isinstance(case.status, tuple) else (case.status,)
    if response.status_code not in expected:
        return f"status {response.status_code}, expected {expected}"
    if not response.headers.get("content-type", "").startswith("application/json"):
        return "not a JSON body"
    try:
        error = ErrorBody.model_validate_json(response.content)
    except ValueError as exc:
        return f"not an ErrorBody: {exc}"
    if not error.error or not error.detail:
        return "an empty error or detail"
    if case.field is ...:
        return None
    if case.field is None:
        return None if error.field is None else f"field {error.field!r}, expected none"
    prefix = case.field.removesuffix("*")
    matches = error.field is not None and (
        error.field.startswith(prefix) if case.field.endswith("*") else error.field == prefix
    )
    if not matches or error.field is None:
        return f"field {error.field!r}, expected {case.field!r}"
    # "values: must contain the objective's metric 'cost'" names the field values.cost too.
    if not all(part in error.detail for part in re.split(r"[.\[\]]+", error.field) if part):
        return f"the detail does not name the field {error.field!r}"
    return None


def send(target: Target, case: Bad) -> httpx.Response:
    body = case.body() if callable(case.body) else case.body
    if isinstance(body, str):
        body = target.substitute(body).encode()
    # A fresh connection per request: a refused upload may leave the last one unusable.
    headers = {"connection": "close"}
    if case.content_type is not None:
        headers["content-type"] = case.content_type
    with httpx.Client(base_url=target.server.url, timeout=120.0) as http:
        return http.request(
            case.method, target.substitute(case.path), content=body, headers=headers
        )


@pytest.mark.parametrize("route", list(ROUTES))
def test_bad_input_is_refused_naming_the_field_and_changes_nothing(
    target: Target, route: str
) -> None:
    cases = ROUTES[route]()
    failures = []
    for case in cases:
        before = target.rows()
        response = send(target, case)
        problem = problem_with(case, response)
        changed = target.rows() != before
        if problem is None and changed:
            problem = "the database changed"
        if problem is not None:
            failures.append(f"{case.name}: {problem}: {response.text[:300]}")
        if changed:  # the pending trial may be told now: the other cases need another
            target = target.with_new_pending_trial()
    assert not failures, f"{len(failures)} of {len(cases)} cases:\n" + "\n".join(failures)
    # And the study still works: the pending trial can be told, and the next ask numbered.
    with target.server.client() as client:
        tell(client, target.study_id, target.pending_id, 0.25)
        n_trials = client.get(f"/v1/studies/{target.study_id}").json()["n_trials"]
        assert ask(client, target.study_id, worker_id="robot-2")[0]["number"] == n_trials


def test_the_table_covers_every_writing_route_with_every_kind_of_bad_input() -> None:
    cases = all_cases()
    names = " ".join(case.name for case in cases)
    for kind in ("NaN", "Infinity", "1e309", "10 MB", "nested 100000", "content type"):
        assert kind in names, kind
    for route in ROUTES:
        assert sum(case.name.startswith(f"{route}:") for case in cases) >= 5, route
    assert len({case.name for case in cases}) == len(cases), "duplicate case names"
    assert len(cases) >= 250


# ------------------------------------------------------------- what the table relies on


@pytest.fixture(scope="module")
def plain_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    url = f"sqlite:///{tmp_path_factory.mktemp('hostile') / 'gmmbo.db'}"
    with live_server(service_settings(url)) as server:
        yield server


def test_405_allows_every_method_of_the_path(plain_server: LiveServer) -> None:
    with plain_server.client() as client:
        collection = client.request("OPTIONS", "/v1/studies")
        study = client.put(f"/v1/studies/{'0' * 32}", json={})
    assert collection.status_code == 405 and study.status_code == 405
    assert collection.headers["allow"] == "GET, HEAD, POST"  # not only POST's route
    assert set(study.headers["allow"].split(", ")) >= {"GET", "HEAD", "DELETE"}


def test_a_post_without_a_body_is_422_not_415(plain_server: LiveServer) -> None:
    """No body has no media type to be wrong: the route says that it needs one."""
    with plain_server.client() as client:
        response = client.post(f"/v1/studies/{'0' * 32}/tell")  # no body, no Content-Type
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == "the request needs a JSON body"


def test_openapi_declares_every_error_the_routes_send(plain_server: LiveServer) -> None:
    with plain_server.client() as client:
        document = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in document["components"]["schemas"]
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            statuses = set(operation["responses"])
            expected = {"503"} | ({"401"} if path.startswith("/v1/") else set())
            if "requestBody" in operation:
                expected |= {"413", "415", "422"}
            assert expected <= statuses, (method, path, statuses)
            for status in statuses - {"200", "201", "204"}:
                content = operation["responses"][status]["content"]["application/json"]
                assert content["schema"]["$ref"].endswith("/ErrorBody"), (method, path, status)


def test_a_refused_predict_does_not_fit_first(database_url: str) -> None:
    """A predict whose policies are refused changes nothing, even on a study whose GP was
    never fitted (the fit would store its hyperparameters before the policies are read)."""
    with live_server(service_settings(database_url)) as server, server.client() as client:
        study_id = create_study(client, n_initial=10)
        for shift, cost in ((0.2, 0.5), (0.7, 0.25)):
            body = {"policy": policy_body(shift), "values": {"cost": cost}}
            assert client.post(f"/v1/studies/{study_id}/trials", json=body).status_code == 201
        rows = DatabaseRows(database_url)
        try:
            before = rows()
            outside = with_path(policy_body(0.3), ["means", 0, 1], 5.0)
            response = client.post(f"/v1/studies/{study_id}/predict", json={"policies": [outside]})
            assert response.status_code == 422, response.text
            assert response.json()["field"] == "policies[0].means[0][1]"
            assert rows() == before
        finally:
            rows.close()

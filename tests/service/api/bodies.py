"""Request bodies and checks the API tests share: study specs, policies, error bodies."""

from __future__ import annotations

import math
import random
from typing import Any

import httpx
from prometheus_client.parser import text_string_to_metric_families

from gmmbo.client.schema import ErrorBody

#: Three components in two dimensions, each component with its own mean box, per-dimension
#: standard-deviation bounds: a bounds check that mixes up components or dimensions fails.
MEAN_BOXES = [
    [[0.0, 1.0], [-0.5, 0.5]],
    [[1.0, 2.0], [0.0, 0.25]],
    [[-2.0, -1.0], [-1.0, 1.0]],
]
STD_BOUNDS = [[0.05, 0.3], [0.1, 0.2]]


def study_body(name: str = "reach", **overrides: Any) -> dict[str, Any]:
    """A valid ``POST /v1/studies`` body: K = 3, D = 2, diagonal, equal weights."""
    body: dict[str, Any] = {
        "name": name,
        "space": {
            "n_components": 3,
            "n_dims": 2,
            "mean_bounds": MEAN_BOXES,
            "std_bounds": STD_BOUNDS,
            "covariance": "diagonal",
            "weights": "equal",
            # Dimension 0 as the GMR input (the components' boxes tile it like times).
            "gmr": {"inputs": [0], "grid": {"low": -2.0, "high": 2.0, "n": 21}},
        },
        "objective": {"metric": "cost", "goal": "minimize"},
        "kernel": "gmm-ard",
        "n_initial": 3,
        "seed": 11,
    }
    body.update(overrides)
    return body


def policy_body(shift: float = 0.0) -> dict[str, Any]:
    """A policy inside ``study_body()``'s space; ``shift`` in [0, 1] moves every mean."""
    return {
        "weights": [1 / 3, 1 / 3, 1 / 3],
        "means": [
            [0.2 + 0.6 * shift, -0.3 + 0.6 * shift],
            [1.1 + 0.8 * shift, 0.05 + 0.15 * shift],
            [-1.9 + 0.8 * shift, 0.5 - shift],
        ],
        "covariances": [
            [[0.01, 0.0], [0.0, 0.0225]],
            [[0.04, 0.0], [0.0, 0.02]],
            [[0.0625, 0.0], [0.0, 0.03]],
        ],
    }


def create_study(client: httpx.Client, **overrides: Any) -> str:
    """Create a study (``study_body(**overrides)``) and return its id."""
    response = client.post("/v1/studies", json=study_body(**overrides))
    assert response.status_code == 201, response.text
    study_id: str = response.json()["id"]
    return study_id


def ask(
    client: httpx.Client, study_id: str, count: int = 1, worker_id: str | None = None
) -> list[dict[str, Any]]:
    """The trials of a successful ask, as JSON."""
    body: dict[str, Any] = {"count": count}
    if worker_id is not None:
        body["worker_id"] = worker_id
    response = client.post(f"/v1/studies/{study_id}/ask", json=body)
    assert response.status_code == 200, response.text
    trials: list[dict[str, Any]] = response.json()["trials"]
    assert len(trials) == count
    return trials


def tell(client: httpx.Client, study_id: str, trial_id: str, cost: float) -> dict[str, Any]:
    response = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial_id, "values": {"cost": cost}}
    )
    assert response.status_code == 200, response.text
    trial: dict[str, Any] = response.json()
    return trial


def stored_state(client: httpx.Client, study_id: str) -> tuple[Any, Any]:
    """What the service has stored, as its API shows it: the study list and the trials."""
    studies = client.get("/v1/studies")
    trials = client.get(f"/v1/studies/{study_id}/trials")
    assert studies.status_code == 200 and trials.status_code == 200
    return studies.json(), trials.json()


def assert_error(response: httpx.Response, status: int, *, field: str | None = None) -> ErrorBody:
    """``response`` has ``status`` and an ``ErrorBody`` (exactly error, detail, field)."""
    assert response.status_code == status, f"{response.status_code} {response.text}"
    assert response.headers["content-type"].startswith("application/json")
    body = response.json()
    assert set(body) == {"error", "detail", "field"}, body
    error = ErrorBody.model_validate(body)
    assert error.error and error.detail
    if field is not None:
        assert error.field == field, body
    return error


def policy_distance(a: dict[str, Any], b: dict[str, Any]) -> float:
    """Largest absolute difference between two policies' numbers (same shape)."""
    pairs = [(a["weights"], b["weights"]), (a["means"], b["means"])]
    pairs += [(ca, cb) for ca, cb in zip(a["covariances"], b["covariances"], strict=True)]
    return max(abs(x - y) for xs, ys in pairs for x, y in zip(_flat(xs), _flat(ys), strict=True))


def _flat(values: Any) -> list[float]:
    if isinstance(values, list):
        return [x for item in values for x in _flat(item)]
    return [float(values)]


def assert_inside_space(policy: dict[str, Any], space: dict[str, Any]) -> None:
    """Every mean in its component's box, every standard deviation in its bounds, weights on
    the simplex, covariances symmetric (and diagonal if the space is)."""
    K, D = space["n_components"], space["n_dims"]
    boxes = space["mean_bounds"]
    if not isinstance(boxes[0][0], list):
        boxes = [boxes] * K
    std_bounds = space["std_bounds"]
    if not isinstance(std_bounds[0], list):
        std_bounds = [std_bounds] * D
    tolerance = 1e-9
    assert len(policy["weights"]) == K and len(policy["means"]) == K
    assert all(w > 0 for w in policy["weights"])
    assert math.isclose(math.fsum(policy["weights"]), 1.0, abs_tol=1e-9)
    if space.get("weights", "equal") == "equal":
        assert all(math.isclose(w, 1 / K, abs_tol=1e-9) for w in policy["weights"])
    for k in range(K):
        mean, cov = policy["means"][k], policy["covariances"][k]
        assert len(mean) == D and len(cov) == D
        for d in range(D):
            low, high = boxes[k][d]
            assert low - tolerance <= mean[d] <= high + tolerance, (k, d, mean[d], low, high)
            std = math.sqrt(cov[d][d])
            low, high = std_bounds[d]
            assert low * (1 - 1e-9) <= std <= high * (1 + 1e-9), (k, d, std, low, high)
            for e in range(D):
                assert math.isclose(cov[d][e], cov[e][d], rel_tol=1e-9, abs_tol=1e-15)
                if space.get("covariance", "diagonal") == "diagonal" and e != d:
                    assert cov[d][e] == 0.0, (k, d, e, cov[d][e])


def metric_samples(client: httpx.Client, name: str) -> dict[tuple[tuple[str, str], ...], float]:
    """The samples called ``name`` in ``/metrics``, keyed by their sorted labels."""
    response = client.get("/metrics")
    assert response.status_code == 200, response.text
    return {
        tuple(sorted(sample.labels.items())): sample.value
        for family in text_string_to_metric_families(response.text)
        for sample in family.samples
        if sample.name == name
    }


def asks_by_source(client: httpx.Client) -> dict[str, int]:
    """How many asks created trials, by source (``sobol`` or ``gp``), per ``/metrics``."""
    samples = metric_samples(client, "gmmbo_ask_seconds_count")
    return {dict(labels)["source"]: int(value) for labels, value in samples.items()}


def random_policy(rng: random.Random) -> dict[str, Any]:
    """A uniformly random policy of ``study_body()``'s space (means in their boxes, standard
    deviations log-uniform in their bounds)."""
    means = [[rng.uniform(low, high) for low, high in box] for box in MEAN_BOXES]
    stds = [
        [math.exp(rng.uniform(math.log(low), math.log(high))) for low, high in STD_BOUNDS]
        for _ in MEAN_BOXES
    ]
    return {
        "weights": [1 / len(MEAN_BOXES)] * len(MEAN_BOXES),
        "means": means,
        "covariances": [[[s[0] ** 2, 0.0], [0.0, s[1] ** 2]] for s in stds],
    }

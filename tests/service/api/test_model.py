"""``/model`` and ``/predict``: the study's fitted GP as the API reports it."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from gmmbo.client.schema import ModelSummary, PredictResponse
from tests.service.api.bodies import (
    ask,
    assert_error,
    create_study,
    random_policy,
    stored_state,
    tell,
)
from tests.service.api.live_server import LiveServer, live_server, service_settings


@pytest.fixture
def server(database_url: str) -> Iterator[LiveServer]:
    """Fits on the request path only: the model a test reads is fitted to all its data."""
    with live_server(service_settings(database_url), background_fits=False) as running:
        yield running


def cost_of(policy: dict[str, Any]) -> float:
    """A smooth objective that depends on component 1's mean, and a little on component 0's."""
    (x0, _), (x1, y1) = policy["means"][0], policy["means"][1]
    return 4 * (x1 - 1.6) ** 2 + 40 * (y1 - 0.05) ** 2 + 0.1 * (x0 - 0.5) ** 2


def attach(client: httpx.Client, study_id: str, policy: dict[str, Any], cost: float) -> None:
    response = client.post(
        f"/v1/studies/{study_id}/trials", json={"policy": policy, "values": {"cost": cost}}
    )
    assert response.status_code == 201, response.text


def test_model_and_predict_need_two_completed_trials(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=10)
    policy = random_policy(random.Random(0))

    def assert_no_model() -> None:
        for response in (
            client.get(f"/v1/studies/{study_id}/model"),
            client.post(f"/v1/studies/{study_id}/predict", json={"policies": [policy]}),
        ):
            assert assert_error(response, 409).error == "no_model_yet"

    assert_no_model()
    completed, failed, _pending = ask(client, study_id, count=3)
    tell(client, study_id, completed["id"], 1.0)
    fail = {"trial_id": failed["id"], "status": "failed"}
    assert client.post(f"/v1/studies/{study_id}/tell", json=fail).status_code == 200
    before = stored_state(client, study_id)
    assert_no_model()  # one completed trial; failed and pending ones carry no value
    assert stored_state(client, study_id) == before


@pytest.mark.parametrize(
    "kernel", ["auto", "trajectory", "euclidean", "ppk-smooth", "gmm-ard", "gmm"]
)
def test_model_summary_and_predictions(client: httpx.Client, kernel: str) -> None:
    study_id = create_study(client, kernel=kernel, n_initial=3)
    rng = random.Random(1)
    policies = [random_policy(rng) for _ in range(12)]
    costs = [cost_of(p) for p in policies]
    for policy, cost in zip(policies, costs, strict=True):
        attach(client, study_id, policy, cost)
    (pending,) = ask(client, study_id, worker_id="robot")  # pending: not an observation

    response = client.get(f"/v1/studies/{study_id}/model")

    assert response.status_code == 200, response.text
    summary = ModelSummary.model_validate(response.json())
    assert set(response.json()) == set(ModelSummary.model_fields)
    assert summary.n_observations == 12 and summary.requested_kernel == kernel
    if kernel == "auto":
        assert summary.selection == "loo"
        compared = {c.kernel for c in summary.candidates}
        assert compared == {"euclidean", "trajectory", "ppk-smooth", "gmm-ard"}
        assert summary.kernel in compared
        assert all(c.n_observations == 12 for c in summary.candidates)
        scores = {c.kernel: c.loo_log_density for c in summary.candidates}
        assert all(v is not None and math.isfinite(v) for v in scores.values())
        assert scores[summary.kernel] == max(scores.values())  # type: ignore[type-var]
    else:
        assert summary.kernel == kernel
        assert summary.candidates == [] and summary.selection is None
    assert len(summary.component_relevance) == 3
    assert all(r >= 0 for r in summary.component_relevance)
    assert math.isclose(sum(summary.component_relevance), 1.0, abs_tol=1e-6)
    if kernel == "gmm-ard":
        assert summary.component_lengthscales is not None
        assert len(summary.component_lengthscales) == 3
        assert all(ls > 0 for ls in summary.component_lengthscales)
    else:
        assert summary.component_lengthscales is None
    assert summary.lengthscales and all(ls > 0 for ls in summary.lengthscales)
    assert summary.outputscale > 0 and summary.noise > 0
    if kernel == "gmm-ard":
        # The objective is mostly component 1's, and the per-component lengthscales see it.
        assert summary.component_relevance.index(max(summary.component_relevance)) == 1

    probes = [*policies[:4], pending["policy"], random_policy(rng)]
    predicted = client.post(f"/v1/studies/{study_id}/predict", json={"policies": probes})

    assert predicted.status_code == 200, predicted.text
    prediction = PredictResponse.model_validate(predicted.json())
    assert len(prediction.mean) == len(prediction.std) == len(probes)
    assert all(math.isfinite(m) for m in prediction.mean)
    assert all(s >= 0 and math.isfinite(s) for s in prediction.std)
    spread = max(costs) - min(costs)
    for i in range(4):  # at an observed policy the posterior mean is close to its value
        assert abs(prediction.mean[i] - costs[i]) < 0.1 * spread, (i, prediction, costs[:4])


def test_predict_refuses_a_policy_outside_the_space(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=3)
    rng = random.Random(2)
    for _ in range(3):
        policy = random_policy(rng)
        attach(client, study_id, policy, cost_of(policy))
    outside = random_policy(rng)
    outside["means"][2][0] = 0.0  # component 2's first mean lies in [-2, -1]
    body = {"policies": [random_policy(rng), outside]}

    response = client.post(f"/v1/studies/{study_id}/predict", json=body)

    assert_error(response, 422, field="policies[1].means[2][0]")


def test_the_auto_choice_survives_a_restart(database_url: str) -> None:
    settings = service_settings(database_url)
    rng = random.Random(7)
    policies = [random_policy(rng) for _ in range(12)]
    with live_server(settings) as first, first.client() as client:
        study_id = create_study(client, kernel="auto", n_initial=3)
        for policy in policies:
            attach(client, study_id, policy, cost_of(policy))
        before = ModelSummary.model_validate(client.get(f"/v1/studies/{study_id}/model").json())
    assert before.candidates
    with live_server(settings) as second, second.client() as client:
        response = client.get(f"/v1/studies/{study_id}/model")
        assert response.status_code == 200, response.text
        after = ModelSummary.model_validate(response.json())
    assert after.kernel == before.kernel
    # The candidates' scores come from the stored state, not from a new comparison.
    assert [(c.kernel, c.n_observations) for c in after.candidates] == [
        (c.kernel, c.n_observations) for c in before.candidates
    ]
    others = {c.kernel: c.loo_log_density for c in after.candidates if c.kernel != after.kernel}
    assert others == {
        c.kernel: c.loo_log_density for c in before.candidates if c.kernel != before.kernel
    }


def test_model_reports_the_trust_region_of_a_study_that_has_one(client: httpx.Client) -> None:
    """``trust_region: {}`` (TuRBO-1's defaults): ``/model`` shows the box around the best
    trial; its GP asks land inside it; a study without one reports none."""
    plain = create_study(client, n_initial=4)
    study_id = create_study(client, name="boxed", n_initial=4, trust_region={})
    assert client.get(f"/v1/studies/{study_id}").json()["trust_region"]["initial_length"] == 0.8
    costs = {}
    for target in (plain, study_id):
        for _ in range(5):
            (trial,) = ask(client, target)
            costs[trial["id"]] = cost_of(trial["policy"])
            tell(client, target, trial["id"], costs[trial["id"]])
    assert client.get(f"/v1/studies/{plain}/model").json()["trust_region"] is None
    summary = ModelSummary.model_validate(client.get(f"/v1/studies/{study_id}/model").json())
    region = summary.trust_region
    assert region is not None and 0 < region.length <= 1.6
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    best = min(trials, key=lambda t: (costs[t["id"]], t["number"]))
    assert region.centre_trial == best["number"]
    assert all(low <= high for low, high in zip(region.lower, region.upper, strict=True))
    assert region.successes + region.failures == 1  # one GP trial after the 4 of the design

"""Several objectives and outcome constraints over HTTP (issue 14 parts 1 and 2): the
study's fields and their validation, tells that must carry every modelled metric, GP asks
(qLogNEHVI, constrained LogEI and qLogNEI), ``/best`` and ``/pareto``."""

from __future__ import annotations

from typing import Any

import httpx
import pytest

from gmmbo.client.schema import StudyCreate, TrialList
from tests.service.api.bodies import ask, assert_error, create_study, study_body

TWO_OBJECTIVES = [{"metric": "f1", "goal": "maximize"}, {"metric": "f2", "goal": "minimize"}]


def metrics_of(policy: dict[str, Any]) -> dict[str, float]:
    """Two conflicting metrics of a policy of ``study_body()``'s space, and a third."""
    a, b = policy["means"][0]
    return {"f1": a, "f2": (a - 0.2) ** 2 + 0.1 * b, "g": b}


def tell_values(client: httpx.Client, study_id: str, trial: dict[str, Any], **drop: bool) -> Any:
    values = {k: v for k, v in metrics_of(trial["policy"]).items() if not drop.get(k)}
    return client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": values}
    )


def run(client: httpx.Client, study_id: str, n: int, count: int = 1) -> None:
    for _ in range(n):
        for trial in ask(client, study_id, count):
            response = tell_values(client, study_id, trial)
            assert response.status_code == 200, response.text


def dominates(p: dict[str, float], q: dict[str, float]) -> bool:
    """``p`` dominates ``q`` with f1 maximised and f2 minimised."""
    better_or_equal = p["f1"] >= q["f1"] and p["f2"] <= q["f2"]
    return better_or_equal and (p["f1"] > q["f1"] or p["f2"] < q["f2"])


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"objectives": TWO_OBJECTIVES}, "objectives"),  # and `objective`
        ({"objective": None}, "objective"),
        ({"objective": None, "objectives": [TWO_OBJECTIVES[0]] * 2}, "objectives[1].metric"),
        (
            {"objective": None, "objectives": [{"metric": f"m{i}"} for i in range(5)]},
            "objectives",
        ),
        ({"objective": None, "objectives": []}, "objectives"),
        (
            {"objective": None, "objectives": TWO_OBJECTIVES, "reference_point": [0.0]},
            "reference_point",
        ),
        ({"reference_point": [0.0, 1.0]}, "reference_point"),
        (
            {
                "objective": None,
                "objectives": TWO_OBJECTIVES,
                "constraints": [{"metric": "f2", "op": "<=", "bound": 1.0}],
            },
            "constraints[0].metric",
        ),
        (
            {"constraints": [{"metric": "g", "op": "<", "bound": 1.0}]},
            "constraints[0].op",
        ),
        (
            {"constraints": [{"metric": "g", "op": "<=", "bound": 1}] * 2},
            "constraints[1].metric",
        ),
        (
            {"constraints": [{"metric": "g", "op": "<=", "bound": 1}], "trust_region": {}},
            "trust_region",
        ),
    ],
    ids=[
        "both",
        "neither",
        "duplicated",
        "five",
        "empty",
        "reference-length",
        "reference-single",
        "constraint-on-objective",
        "bad-op",
        "duplicated-constraint",
        "trust-region",
    ],
)
def test_bad_outcome_fields_are_a_422_naming_the_field_and_store_nothing(
    client: httpx.Client, overrides: dict[str, Any], field: str
) -> None:
    before = client.get("/v1/studies").json()
    body = study_body(**overrides)
    if body.get("objective") is None:
        body.pop("objective")
    assert_error(client.post("/v1/studies", json=body), 422, field=field)
    assert client.get("/v1/studies").json() == before


def test_a_multi_objective_study_asks_the_gp_and_answers_its_pareto_front(
    client: httpx.Client,
) -> None:
    study_id = create_study(client, objective=None, objectives=TWO_OBJECTIVES, n_initial=3)
    study = client.get(f"/v1/studies/{study_id}").json()
    assert study["objectives"] == TWO_OBJECTIVES and study["objective"] == TWO_OBJECTIVES[0]
    (trial,) = ask(client, study_id)
    # A tell must carry every objective: the trial stays pending.
    assert_error(tell_values(client, study_id, trial, f1=True), 422, field="values.f1")
    assert client.get(f"/v1/studies/{study_id}/trials/{trial['id']}").json()["status"] == (
        "pending"
    )
    assert tell_values(client, study_id, trial).status_code == 200
    run(client, study_id, 3)
    run(client, study_id, 1, count=2)  # a batch: qLogNEHVI with the first as X_pending
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert len(trials) == 6
    assert [t["suggested_kernel"] is not None for t in trials] == [False] * 3 + [True] * 3

    best = client.get(f"/v1/studies/{study_id}/best")
    error = assert_error(best, 409)
    assert error.error == "multi_objective" and "/pareto" in error.detail
    front = TrialList.model_validate(client.get(f"/v1/studies/{study_id}/pareto").json())
    values = {t["id"]: t["values"] for t in trials}
    expected = [
        t["id"]
        for t in trials
        if not any(dominates(values[o], values[t["id"]]) for o in values if o != t["id"])
    ]
    assert [t.id for t in front.trials] == expected and expected
    progress = client.get(f"/v1/studies/{study_id}/progress").json()
    assert progress["best_value"] is None and progress["n_completed"] == 6


def test_a_constrained_study_reports_feasible_trials_only(client: httpx.Client) -> None:
    # Minimise f2 subject to g >= 0.2: g is the first component's second mean coordinate,
    # in [-0.5, 0.5], so about a third of the space is feasible.
    constraint = {"metric": "g", "op": ">=", "bound": 0.2}
    study_id = create_study(
        client, objective={"metric": "f2", "goal": "minimize"}, constraints=[constraint]
    )
    assert client.get(f"/v1/studies/{study_id}").json()["constraints"] == [constraint]
    trial = ask(client, study_id)[0]
    assert_error(tell_values(client, study_id, trial, g=True), 422, field="values.g")
    infeasible = {"f2": -1.0, "g": 0.0}  # the best f2 there is, but infeasible
    response = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": infeasible}
    )
    assert response.status_code == 200
    assert assert_error(client.get(f"/v1/studies/{study_id}/best"), 409).error == (
        "no_feasible_trials"
    )
    assert client.get(f"/v1/studies/{study_id}/progress").json()["best_value"] is None
    run(client, study_id, 4)  # 2 more Sobol trials, then the constrained LogEI
    run(client, study_id, 1, count=2)  # constrained qLogNEI with X_pending
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [t["suggested_kernel"] is not None for t in trials] == [False] * 3 + [True] * 4
    feasible = [t for t in trials if t["values"]["g"] >= 0.2]
    if not feasible:  # the draw of this seed has a feasible trial: else the test is void
        pytest.fail("no feasible trial in 7")
    best = min(feasible, key=lambda t: (t["values"]["f2"], t["number"]))
    assert client.get(f"/v1/studies/{study_id}/best").json()["id"] == best["id"]
    front = client.get(f"/v1/studies/{study_id}/pareto").json()["trials"]
    assert [t["id"] for t in front] == [best["id"]]
    progress = client.get(f"/v1/studies/{study_id}/progress").json()
    assert progress["best_value"] == pytest.approx(best["values"]["f2"])
    history = client.get(f"/v1/studies/{study_id}/history").json()
    assert history["best"][0] is None and history["best"][-1] == pytest.approx(best["values"]["f2"])


def test_old_specs_without_the_new_fields_still_load() -> None:
    spec = study_body()
    model = StudyCreate.model_validate(spec)
    assert [o.metric for o in model.all_objectives] == ["cost"] and model.constraints == []
    assert model.outcome_metrics == ["cost"] and not model.multi_objective


def test_each_modelled_metric_has_its_own_model_and_predictions(client: httpx.Client) -> None:
    constraint = {"metric": "g", "op": ">=", "bound": 0.2}
    study_id = create_study(
        client, objective={"metric": "f2", "goal": "minimize"}, constraints=[constraint]
    )
    run(client, study_id, 5)
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    path = f"/v1/studies/{study_id}"
    first = client.get(f"{path}/model").json()
    of_g = client.get(f"{path}/model", params={"metric": "g"}).json()
    assert first["metric"] == "f2" and of_g["metric"] == "g"
    assert of_g["n_observations"] == first["n_observations"] == len(trials)
    assert of_g["trust_region"] is None  # carried by the first objective's summary
    policies = [t["policy"] for t in trials]
    mean_g = client.post(f"{path}/predict", json={"policies": policies, "metric": "g"}).json()
    mean_f2 = client.post(f"{path}/predict", json={"policies": policies}).json()
    told_g = [t["values"]["g"] for t in trials]
    told_f2 = [t["values"]["f2"] for t in trials]
    assert mean_g["mean"] == pytest.approx(told_g, abs=0.05)  # g ranges over [-0.5, 0.5]
    assert mean_f2["mean"] == pytest.approx(told_f2, abs=0.05)
    assert max(abs(a - b) for a, b in zip(told_g, told_f2, strict=True)) > 0.1  # not alike

    for response in (
        client.get(f"{path}/model", params={"metric": "nope"}),
        client.post(f"{path}/predict", json={"policies": policies, "metric": "nope"}),
    ):
        assert "'g'" in assert_error(response, 422, field="metric").detail
    assert client.get(f"{path}/trials").json()["trials"] == trials

"""Ask, tell and attach over HTTP, and the reads of a study's trials (``/trials``, ``/best``)."""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import pytest

from gmmbo.client.schema import TrialList, TrialPublic
from tests.service.api.bodies import (
    ask,
    asks_by_source,
    assert_error,
    assert_inside_space,
    create_study,
    policy_body,
    policy_distance,
    stored_state,
    study_body,
    tell,
)
from tests.service.api.live_server import live_server, service_settings

#: Two policies closer than this (largest absolute difference) count as the same policy.
SAME_POLICY = 1e-6

FULL_LEARNED_SPACE = {
    "n_components": 2,
    "n_dims": 3,
    "mean_bounds": [[-1.0, 1.0], [0.0, 2.0], [5.0, 6.0]],
    "std_bounds": [0.1, 0.5],
    "covariance": "full",
    "weights": "learned",
    "correlation_bound": 0.8,
}


def assert_distinct(policies: list[dict[str, Any]]) -> None:
    for (i, a), (j, b) in itertools.combinations(enumerate(policies), 2):
        assert policy_distance(a, b) > SAME_POLICY, f"policies {i} and {j} are the same"


def study_of(client: httpx.Client, study_id: str) -> dict[str, Any]:
    response = client.get(f"/v1/studies/{study_id}")
    assert response.status_code == 200
    study: dict[str, Any] = response.json()
    return study


# ------------------------------------------------------------------------------ ask


@pytest.mark.parametrize("space", [study_body()["space"], FULL_LEARNED_SPACE], ids=["diag", "full"])
def test_initial_asks_are_distinct_sobol_policies_inside_the_space(
    client: httpx.Client, space: dict[str, Any]
) -> None:
    study_id = create_study(client, space=space, n_initial=5, seed=5)
    trials = [ask(client, study_id)[0] for _ in range(5)]

    assert [t["number"] for t in trials] == [0, 1, 2, 3, 4]
    assert all(t["status"] == "pending" and t["values"] is None for t in trials)
    policies = [TrialPublic.model_validate(t).policy.model_dump() for t in trials]
    for policy in policies:
        assert_inside_space(policy, space)
    assert_distinct(policies)
    assert asks_by_source(client) == {"sobol": 5}

    # The design is the study's seed's: the same seed gives the same policies; another gives
    # the same trial 0 (the space's centre) and other Sobol points.
    again = create_study(client, space=space, n_initial=5, seed=5)
    other = create_study(client, space=space, n_initial=5, seed=6)
    assert [t["policy"] for t in ask(client, again, count=5)] == policies
    centre, first_sobol = (t["policy"] for t in ask(client, other, count=2))
    assert policy_distance(centre, policies[0]) < SAME_POLICY
    assert policy_distance(first_sobol, policies[1]) > SAME_POLICY


def test_asks_after_the_initial_design_come_from_the_gp(client: httpx.Client) -> None:
    space = study_body()["space"]
    study_id = create_study(client, n_initial=3)
    initial = ask(client, study_id, count=3)
    for trial, cost in zip(initial, [3.0, 1.0, 2.0], strict=True):
        tell(client, study_id, trial["id"], cost)
    assert asks_by_source(client) == {"sobol": 1}

    (suggested,) = ask(client, study_id)

    assert asks_by_source(client) == {"sobol": 1, "gp": 1}
    assert suggested["number"] == 3
    assert_inside_space(suggested["policy"], space)
    assert_distinct([t["policy"] for t in initial] + [suggested["policy"]])


def test_retried_ask_returns_the_same_pending_trials(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=10)
    first = ask(client, study_id, count=2, worker_id="robot-1")
    ids = [t["id"] for t in first]
    assert all(t["worker_id"] == "robot-1" for t in first)

    for count in (2, 1, 5):
        response = client.post(
            f"/v1/studies/{study_id}/ask", json={"count": count, "worker_id": "robot-1"}
        )
        assert response.status_code == 200
        assert [t["id"] for t in response.json()["trials"]] == ids
    assert study_of(client, study_id)["n_trials"] == 2
    assert len(client.get(f"/v1/studies/{study_id}/trials").json()["trials"]) == 2
    assert asks_by_source(client) == {"sobol": 1}

    # Another worker gets new trials; the first, once one trial is told, gets the other back.
    (other,) = ask(client, study_id, worker_id="robot-2")
    assert other["id"] not in ids and other["number"] == 2
    tell(client, study_id, ids[0], 1.0)
    assert [t["id"] for t in ask(client, study_id, count=1, worker_id="robot-1")] == ids[1:]
    tell(client, study_id, ids[1], 2.0)
    (fresh,) = ask(client, study_id, worker_id="robot-1")
    assert fresh["id"] not in ids and fresh["number"] == 3
    assert study_of(client, study_id)["n_trials"] == 4


def test_batch_asks_return_distinct_policies_before_and_after_the_gp(
    client: httpx.Client,
) -> None:
    space = study_body()["space"]
    study_id = create_study(client, n_initial=4)
    sobol = ask(client, study_id, count=4)
    assert_distinct([t["policy"] for t in sobol])
    for trial, cost in zip(sobol, [0.4, 0.1, 0.3, 0.2], strict=True):
        tell(client, study_id, trial["id"], cost)

    batch = ask(client, study_id, count=4, worker_id="cluster")

    assert asks_by_source(client) == {"sobol": 1, "gp": 1}
    assert [t["number"] for t in batch] == [4, 5, 6, 7]
    for trial in batch:
        assert_inside_space(trial["policy"], space)
    assert_distinct([t["policy"] for t in sobol + batch])
    # A retry of the GP batch returns it again and computes nothing new.
    retried = ask(client, study_id, count=4, worker_id="cluster")
    assert [t["id"] for t in retried] == [t["id"] for t in batch]
    assert study_of(client, study_id)["n_trials"] == 8
    assert asks_by_source(client) == {"sobol": 1, "gp": 1}


def test_concurrent_asks_get_distinct_trials_and_retries_get_the_same(
    client: httpx.Client,
) -> None:
    """Six workers ask at once, and one worker sends the same ask four times at once (a
    client retrying on a timeout): seven trials, numbered without gaps, all distinct."""
    study_id = create_study(client, n_initial=20)
    workers = [f"robot-{i}" for i in range(6)] + ["impatient"] * 4
    with ThreadPoolExecutor(max_workers=len(workers)) as pool:
        results = list(pool.map(lambda w: ask(client, study_id, worker_id=w)[0], workers))

    assert len({r["id"] for r in results[6:]}) == 1  # every retry got the one trial
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [t["number"] for t in trials] == list(range(7))
    assert {t["id"] for t in trials} == {r["id"] for r in results}
    assert sorted(t["worker_id"] for t in trials) == sorted(set(workers))
    assert_distinct([t["policy"] for t in trials])


def test_ask_beyond_the_limits_is_refused_and_creates_nothing(database_url: str) -> None:
    settings = service_settings(database_url, max_ask_count=4, max_pending_per_study=5)
    with live_server(settings) as server, server.client() as client:
        study_id = create_study(client, n_initial=20)
        ask(client, study_id, count=4)
        before = stored_state(client, study_id)

        too_many = client.post(f"/v1/studies/{study_id}/ask", json={"count": 5})
        assert_error(too_many, 422, field="count")
        over_pending = client.post(f"/v1/studies/{study_id}/ask", json={"count": 2})
        assert assert_error(over_pending, 409).error == "too_many_pending"

        assert stored_state(client, study_id) == before


# ----------------------------------------------------------------------------- tell


def test_tell_completes_the_trial(client: httpx.Client) -> None:
    study_id = create_study(client)
    (asked,) = ask(client, study_id, worker_id="robot-1")

    told = tell_values(client, study_id, asked["id"], {"cost": 0.25, "f1": -3.5})

    assert told.status_code == 200, told.text
    trial = TrialPublic.model_validate(told.json())
    assert trial.status == "completed"
    assert trial.values == {"cost": 0.25, "f1": -3.5}
    assert (trial.id, trial.number, trial.worker_id) == (asked["id"], 0, "robot-1")
    assert trial.policy.model_dump() == asked["policy"]
    assert trial.finished_at is not None and trial.finished_at >= trial.created_at
    study = study_of(client, study_id)
    assert (study["n_trials"], study["n_completed"]) == (1, 1)
    listed = TrialList.model_validate(client.get(f"/v1/studies/{study_id}/trials").json())
    assert listed.trials == [trial]


def tell_values(
    client: httpx.Client, study_id: str, trial_id: str, values: dict[str, float]
) -> httpx.Response:
    return client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial_id, "values": values}
    )


def test_identical_tell_returns_the_same_trial(client: httpx.Client) -> None:
    study_id = create_study(client)
    (asked,) = ask(client, study_id)
    first = tell_values(client, study_id, asked["id"], {"cost": 1.5})
    before = stored_state(client, study_id)

    again = tell_values(client, study_id, asked["id"], {"cost": 1.5})

    assert again.status_code == 200
    assert again.json() == first.json()
    assert stored_state(client, study_id) == before


def test_different_tell_on_a_finished_trial_is_409(client: httpx.Client) -> None:
    study_id = create_study(client)
    completed, failed = ask(client, study_id, count=2)
    tell(client, study_id, completed["id"], 1.5)
    fail = {"trial_id": failed["id"], "status": "failed"}
    assert client.post(f"/v1/studies/{study_id}/tell", json=fail).status_code == 200
    before = stored_state(client, study_id)

    conflicts = [
        tell_values(client, study_id, completed["id"], {"cost": 2.5}),
        tell_values(client, study_id, completed["id"], {"cost": 1.5, "f1": 0.0}),
        client.post(
            f"/v1/studies/{study_id}/tell", json={"trial_id": completed["id"], "status": "failed"}
        ),
        tell_values(client, study_id, failed["id"], {"cost": 1.5}),
    ]

    for response in conflicts:
        assert assert_error(response, 409).error == "trial_finished"
    assert stored_state(client, study_id) == before


def test_tell_failed_marks_the_trial_failed(client: httpx.Client) -> None:
    study_id = create_study(client)
    (asked,) = ask(client, study_id, worker_id="robot-1")
    body = {"trial_id": asked["id"], "status": "failed"}

    response = client.post(f"/v1/studies/{study_id}/tell", json=body)

    assert response.status_code == 200, response.text
    trial = response.json()
    assert (trial["status"], trial["values"]) == ("failed", None)
    assert trial["finished_at"] is not None
    assert client.post(f"/v1/studies/{study_id}/tell", json=body).json() == trial
    study = study_of(client, study_id)
    assert (study["n_trials"], study["n_completed"]) == (1, 0)
    no_best = assert_error(client.get(f"/v1/studies/{study_id}/best"), 409)
    assert no_best.error == "no_completed_trials"  # a failed trial is not a completed one
    # The worker has nothing pending any more: its next ask creates a new trial.
    assert ask(client, study_id, worker_id="robot-1")[0]["number"] == 1


def test_tell_without_the_objective_metric_is_422(client: httpx.Client) -> None:
    study_id = create_study(client)
    (asked,) = ask(client, study_id)
    before = stored_state(client, study_id)

    response = tell_values(client, study_id, asked["id"], {"f1": 0.5})

    error = assert_error(response, 422, field="values.cost")
    assert "cost" in error.detail
    assert stored_state(client, study_id) == before


def test_tell_of_an_unknown_trial_is_404(client: httpx.Client) -> None:
    study_id = create_study(client)
    other_id = create_study(client, name="other")
    (foreign,) = ask(client, other_id)
    ask(client, study_id)
    before = stored_state(client, study_id)

    assert_error(tell_values(client, study_id, "f" * 32, {"cost": 1.0}), 404)
    # A trial of another study is not a trial of this one.
    assert_error(tell_values(client, study_id, foreign["id"], {"cost": 1.0}), 404)

    assert stored_state(client, study_id) == before
    assert client.get(f"/v1/studies/{other_id}/trials").json()["trials"][0]["status"] == "pending"


# --------------------------------------------------------------------------- attach


def test_attach_stores_a_completed_trial(client: httpx.Client) -> None:
    study_id = create_study(client)
    ask(client, study_id, worker_id="robot-1")
    policy = policy_body(0.5)

    response = client.post(
        f"/v1/studies/{study_id}/trials", json={"policy": policy, "values": {"cost": -1.0}}
    )

    assert response.status_code == 201, response.text
    trial = TrialPublic.model_validate(response.json())
    assert (trial.status, trial.number, trial.worker_id) == ("completed", 1, None)
    assert trial.values == {"cost": -1.0}
    assert policy_distance(trial.policy.model_dump(), policy) < 1e-12
    assert trial.finished_at is not None
    study = study_of(client, study_id)
    assert (study["n_trials"], study["n_completed"]) == (2, 1)
    assert client.get(f"/v1/studies/{study_id}/best").json()["id"] == trial.id
    # An attached trial belongs to no worker: a worker's retried ask still returns its own.
    assert [t["number"] for t in ask(client, study_id, worker_id="robot-1")] == [0]


OUT_OF_SPACE = {
    "mean of component 1, dimension 1": (
        lambda p: p["means"][1].__setitem__(1, 0.3),
        "policy.means[1][1]",
    ),
    "mean of component 2, dimension 0": (
        lambda p: p["means"][2].__setitem__(0, -0.5),
        "policy.means[2][0]",
    ),
    "standard deviation too large": (
        lambda p: p["covariances"][0][1].__setitem__(1, 0.09),
        "policy.covariances[0]",
    ),
    "standard deviation too small": (
        lambda p: p["covariances"][2][0].__setitem__(0, 0.0001),
        "policy.covariances[2]",
    ),
    "unequal weights in an equal-weights space": (
        lambda p: p.__setitem__("weights", [0.5, 0.25, 0.25]),
        "policy.weights[0]",
    ),
    "correlation in a diagonal space": (
        lambda p: (
            p["covariances"][1].__setitem__(0, [0.04, 0.01])
            or p["covariances"][1].__setitem__(1, [0.01, 0.02])
        ),
        "policy.covariances[1]",
    ),
    "two components in a three-component space": (
        lambda p: (
            [p[key].pop() for key in ("means", "covariances")]
            and p.__setitem__("weights", [0.5, 0.5])
        ),
        "policy.weights",
    ),
    "three dimensions in a two-dimensional space": (
        lambda p: (
            [m.append(0.0) for m in p["means"]]
            and p.__setitem__(
                "covariances", [[[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]] for _ in range(3)]
            )
        ),
        "policy.means",
    ),
}


def test_attach_of_a_policy_outside_the_space_is_422(client: httpx.Client) -> None:
    study_id = create_study(client)
    ask(client, study_id)
    failures = []
    for case, (change, field) in OUT_OF_SPACE.items():
        policy = policy_body(0.5)
        change(policy)
        before = stored_state(client, study_id)
        response = client.post(
            f"/v1/studies/{study_id}/trials", json={"policy": policy, "values": {"cost": 1.0}}
        )
        try:
            assert_error(response, 422, field=field)
            assert stored_state(client, study_id) == before, "the stored trials changed"
        except AssertionError as exc:
            failures.append(f"{case}: {exc}")
    assert not failures, "\n".join(failures)


def test_attach_without_the_objective_metric_is_422(client: httpx.Client) -> None:
    study_id = create_study(client)
    before = stored_state(client, study_id)
    response = client.post(
        f"/v1/studies/{study_id}/trials", json={"policy": policy_body(), "values": {"f1": 1.0}}
    )
    assert_error(response, 422, field="values.cost")
    assert stored_state(client, study_id) == before


# ---------------------------------------------------------------------------- reads


def test_trials_are_listed_by_number(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=10)
    created = ask(client, study_id, count=2, worker_id="a")
    for shift in (0.1, 0.9):
        response = client.post(
            f"/v1/studies/{study_id}/trials",
            json={"policy": policy_body(shift), "values": {"cost": shift}},
        )
        created.append(response.json())
    created += ask(client, study_id, count=3, worker_id="b")
    tell(client, study_id, created[0]["id"], 5.0)

    listed = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]

    assert [t["number"] for t in listed] == list(range(7))
    assert [t["id"] for t in listed] == [t["id"] for t in created]
    assert [t["status"] for t in listed] == ["completed", "pending"] + ["completed"] * 2 + [
        "pending"
    ] * 3


@pytest.mark.parametrize(("goal", "best_cost"), [("minimize", -2.0), ("maximize", 7.0)])
def test_best_is_the_best_completed_trial(
    client: httpx.Client, goal: str, best_cost: float
) -> None:
    study_id = create_study(client, n_initial=10, objective={"metric": "cost", "goal": goal})
    # The study exists: 409 like `/model`, not the 404 of a study that does not.
    assert assert_error(client.get(f"/v1/studies/{study_id}/best"), 409).error == (
        "no_completed_trials"
    )
    trials = ask(client, study_id, count=5)
    no_best = assert_error(client.get(f"/v1/studies/{study_id}/best"), 409)
    assert no_best.error == "no_completed_trials"  # pending is not completed
    for trial, cost in zip(trials[:4], [3.0, -2.0, 7.0, 0.5], strict=True):
        tell(client, study_id, trial["id"], cost)
    client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trials[4]["id"], "status": "failed"}
    )

    response = client.get(f"/v1/studies/{study_id}/best")

    assert response.status_code == 200
    best = TrialPublic.model_validate(response.json())
    assert best.values == {"cost": best_cost}
    costs = [3.0, -2.0, 7.0, 0.5]
    assert best.id == trials[costs.index(best_cost)]["id"]

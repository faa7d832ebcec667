"""``Client`` against a real service: every call, and every error mapped to its type."""

from __future__ import annotations

import httpx
import pytest

from gmmbo.client import (
    Client,
    ConflictError,
    InvalidInputError,
    NotFoundError,
    PayloadTooLargeError,
    UnauthorizedError,
)
from gmmbo.client.schema import GMMPolicy, StudyPublic
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY, MAX_BODY_BYTES, cost_of, tiny_policy, tiny_space
from tests.client.transports import Counting


def test_studies_are_created_read_listed_and_deleted(client: Client) -> None:
    created = client.create_study(
        "crud", tiny_space(), metric="f2", goal="maximize", kernel="gmm", n_initial=2, seed=7
    )
    assert (created.name, created.kernel, created.n_initial, created.seed) == ("crud", "gmm", 2, 7)
    assert created.objective.metric == "f2"
    assert created.objective.goal == "maximize"
    assert created.space == tiny_space()
    assert client.get_study(created.id) == created
    assert created.id in [s.id for s in client.list_studies()]
    client.delete_study(created.id)
    assert created.id not in [s.id for s in client.list_studies()]
    with pytest.raises(NotFoundError):
        client.get_study(created.id)


def test_ask_tell_and_the_trials(client: Client, study: StudyPublic) -> None:
    asked = client.ask(study.id, count=2, worker_id="w")
    assert [t.number for t in asked] == [0, 1]
    assert all(t.status == "pending" and t.worker_id == "w" for t in asked)
    # Asking again while the worker's trials are pending returns them, creates none.
    assert [t.id for t in client.ask(study.id, count=2, worker_id="w")] == [t.id for t in asked]
    first = client.tell(study.id, asked[0].id, {"cost": 0.5, "f1": 2.0})
    assert first.status == "completed"
    assert first.values == {"cost": 0.5, "f1": 2.0}
    failed = client.tell(study.id, asked[1].id, failed=True)
    assert failed.status == "failed"
    assert failed.values is None
    trials = client.trials(study.id)
    assert [(t.number, t.status) for t in trials] == [(0, "completed"), (1, "failed")]
    info = client.get_study(study.id)
    assert (info.n_trials, info.n_completed) == (2, 1)


def test_trial_0_is_the_middle_of_every_box_unless_start_at_centre_is_off(
    client: Client,
) -> None:
    centred = client.create_study("centre", tiny_space(), n_initial=3, seed=4)
    assert centred.start_at_centre is True
    (first,) = client.ask(centred.id)
    assert first.policy.means == [[0.5, 0.5], [0.5, 0.5]]
    # Geometric middle of the std bounds [0.05, 0.3]: variance 0.05 * 0.3.
    assert first.policy.covariances[0][0][0] == pytest.approx(0.015, rel=1e-12)

    sobol = client.create_study("sobol", tiny_space(), n_initial=3, seed=4, start_at_centre=False)
    assert client.get_study(sobol.id).start_at_centre is False
    (other,) = client.ask(sobol.id)
    assert other.policy.means != first.policy.means
    # Trial 1 is Sobol point 1 in both: only trial 0 differs.
    assert (
        client.ask(centred.id, worker_id="b")[0].policy
        == client.ask(sobol.id, worker_id="b")[0].policy
    )


def test_attach_best_model_and_predict(client: Client, study: StudyPublic) -> None:
    with pytest.raises(ConflictError) as no_best:
        client.best(study.id)
    assert no_best.value.code == "no_completed_trials"
    assert no_best.value.status == 409
    with pytest.raises(ConflictError) as no_model:
        client.model(study.id)
    assert no_model.value.code == "no_model_yet"

    points = [(0.3, 0.7), (0.9, 0.1), (0.5, 0.5), (0.1, 0.2)]
    for x, y in points:
        policy = tiny_policy(x, y)
        attached = client.attach(study.id, policy, {"cost": cost_of(policy)})
        assert attached.status == "completed"
        assert attached.policy == policy
    best = client.best(study.id)
    assert best.policy == tiny_policy(0.3, 0.7)  # cost 0: the minimum

    summary = client.model(study.id)
    # The default kernel is auto: with 4 observations (fewer than 10) it uses euclidean.
    assert (summary.requested_kernel, summary.kernel) == ("auto", "euclidean")
    assert [c.kernel for c in summary.candidates] == ["euclidean"]
    assert summary.n_observations == len(points)
    assert len(summary.component_relevance) == 2
    assert summary.component_lengthscales is None  # gmm-ard only

    prediction = client.predict(study.id, [tiny_policy(0.3, 0.7), tiny_policy(0.9, 0.1)])
    assert len(prediction.mean) == len(prediction.std) == 2
    assert prediction.mean[0] < prediction.mean[1]  # it learned the observed order
    assert all(s >= 0 for s in prediction.std)
    assert summary.metric == "cost"
    with pytest.raises(InvalidInputError) as unmodelled:
        client.model(study.id, metric="f1")  # a single-objective study models its cost only
    assert unmodelled.value.field == "metric"
    with pytest.raises(InvalidInputError):
        client.predict(study.id, [tiny_policy()], metric="f1")


def test_the_model_and_predictions_of_a_constrained_metric(client: Client) -> None:
    constraint = {"metric": "g", "op": "<=", "bound": 0.5}
    study = client.create_study("constrained", tiny_space(), n_initial=3, constraints=[constraint])
    for x, y in [(0.3, 0.7), (0.9, 0.1), (0.5, 0.5), (0.1, 0.2)]:
        policy = tiny_policy(x, y)
        client.attach(study.id, policy, {"cost": cost_of(policy), "g": x})
    assert client.model(study.id, metric="g").metric == "g"
    low, high = client.predict(study.id, [tiny_policy(0.1, 0.5), tiny_policy(0.9, 0.5)], "g").mean
    assert low < high  # g is the first mean coordinate: not the cost's order


def test_a_study_id_stays_one_path_segment(client: Client, transport: Counting) -> None:
    with pytest.raises(NotFoundError):
        client.get_study("../../healthz")
    assert transport.requests[-1].url.raw_path.endswith(b"/v1/studies/..%2F..%2Fhealthz")


# ---------------------------------------------------------------------------------- errors


def test_404_is_not_found_and_not_retried(client: Client, transport: Counting) -> None:
    with pytest.raises(NotFoundError) as info:
        client.trials("no-such-study")
    error = info.value
    assert (error.status, error.code) == (404, "not_found")
    assert "no-such-study" in error.detail
    assert error.request.url.path == "/v1/studies/no-such-study/trials"
    assert error.response.status_code == 404
    assert transport.count("GET", "/trials") == 1


def test_409_is_a_conflict_and_not_retried(
    client: Client, study: StudyPublic, transport: Counting
) -> None:
    (trial,) = client.ask(study.id, worker_id="w")
    client.tell(study.id, trial.id, {"cost": 1.0})
    assert client.tell(study.id, trial.id, {"cost": 1.0}).values == {"cost": 1.0}  # same tell
    with pytest.raises(ConflictError) as info:
        client.tell(study.id, trial.id, {"cost": 2.0})
    assert (info.value.status, info.value.code) == (409, "trial_finished")
    assert transport.count("POST", "/tell") == 3


def test_422_names_the_field_and_is_not_retried(
    client: Client, study: StudyPublic, transport: Counting
) -> None:
    (trial,) = client.ask(study.id, worker_id="w")
    with pytest.raises(InvalidInputError) as info:
        client.tell(study.id, trial.id, {"f2": 1.0})  # the objective's metric is "cost"
    assert (info.value.status, info.value.field) == (422, "values.cost")
    assert transport.count("POST", "/tell") == 1

    outside = tiny_policy(x=2.0)  # a valid GMM, outside the study's mean box
    with pytest.raises(InvalidInputError) as info:
        client.attach(study.id, outside, {"cost": 1.0})
    assert info.value.field is not None
    assert info.value.field.startswith("policy.means")


def test_local_checks_refuse_a_malformed_request_before_sending(
    client: Client, study: StudyPublic, transport: Counting
) -> None:
    sent = len(transport.requests)
    with pytest.raises(ValueError, match="values"):
        client.tell(study.id, "some-trial")  # neither values nor failed
    with pytest.raises(ValueError, match="sum to 1"):
        malformed = {"weights": [0.9, 0.9], "means": [[0.0]] * 2, "covariances": [[[1.0]]] * 2}
        client.attach(study.id, malformed, {"cost": 1.0})
    assert len(transport.requests) == sent


def test_413_payload_too_large(client: Client, study: StudyPublic) -> None:
    policy = tiny_policy()
    n = MAX_BODY_BYTES // len(policy.model_dump_json()) + 10
    with pytest.raises(PayloadTooLargeError) as info:
        client.predict(study.id, [policy] * n)
    assert (info.value.status, info.value.code) == (413, "payload_too_large")


@pytest.mark.parametrize("key", [None, "wrong-key-" + "w" * 20])
def test_401_without_a_known_key(
    service: LocalService, key: str | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("GMMBO_API_KEY", raising=False)
    transport = Counting()
    anonymous = Client(service.url, api_key=key, transport=transport)
    with anonymous, pytest.raises(UnauthorizedError) as info:
        anonymous.list_studies()
    assert info.value.status == 401
    assert info.value.response.headers["WWW-Authenticate"].startswith("Bearer")
    assert transport.count("GET", "/v1/studies") == 1
    sent = transport.requests[0].headers.get("authorization")
    assert sent == (None if key is None else f"Bearer {key}")


def test_the_environment_configures_the_client(
    service: LocalService, study: StudyPublic, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GMMBO_URL", service.url)
    monkeypatch.setenv("GMMBO_API_KEY", API_KEY)
    with Client() as from_env:
        assert from_env.get_study(study.id).id == study.id
        assert "Bearer" not in repr(from_env)
        assert API_KEY not in repr(from_env)


def test_a_bad_base_url_is_refused() -> None:
    with pytest.raises(ValueError, match="base_url"):
        Client("ftp://example.org")


def test_policies_come_back_as_models(client: Client, study: StudyPublic) -> None:
    (trial,) = client.ask(study.id)
    assert isinstance(trial.policy, GMMPolicy)
    assert trial.policy.n_components == 2
    low, high = 0.0, 1.0
    assert all(low <= v <= high for mean in trial.policy.means for v in mean)


def test_the_user_agent_says_what_is_calling(client: Client, transport: Counting) -> None:
    client.list_studies()
    agent = transport.requests[-1].headers["user-agent"]
    assert agent.startswith("gmmbo-client/")
    assert f"httpx/{httpx.__version__}" in agent

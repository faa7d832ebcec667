"""What watchers read (the dashboard's data), on each database backend: progress, history
columns, trial pages and a policy's GMR reference."""

from __future__ import annotations

from datetime import datetime
from typing import Any

import httpx
import numpy as np
import pytest
from gmr import GMM

from gmmbo.client.schema import GMMPolicy
from gmmbo.service.progress import _gmm_tensors
from tests.service.api.bodies import (
    ask,
    assert_error,
    create_study,
    policy_body,
    study_body,
    tell,
)

COSTS = [0.9, 0.4, 0.7, 0.2, 0.5, 0.3]


def _attach(client: httpx.Client, study_id: str, shift: float, cost: float) -> dict[str, Any]:
    response = client.post(
        f"/v1/studies/{study_id}/trials",
        json={"policy": policy_body(shift), "values": {"cost": cost, "other": 1.0}},
    )
    assert response.status_code == 201, response.text
    trial: dict[str, Any] = response.json()
    return trial


@pytest.fixture
def study(client: httpx.Client) -> dict[str, Any]:
    """Six attached trials (``COSTS``), then three Sobol asks: one told, one failed, one
    left pending."""
    study_id = create_study(client, n_initial=50)  # every ask is a Sobol point: fast
    for i, cost in enumerate(COSTS):
        _attach(client, study_id, i / len(COSTS), cost)
    told, failed, pending = ask(client, study_id, count=3, worker_id="arm-1")
    tell(client, study_id, told["id"], 0.25)
    response = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": failed["id"], "status": "failed"}
    )
    assert response.status_code == 200, response.text
    return {"id": study_id, "pending": pending, "told": told, "failed": failed}


def test_progress_counts_trials_and_finds_the_best(
    client: httpx.Client, study: dict[str, Any]
) -> None:
    progress = client.get(f"/v1/studies/{study['id']}/progress").json()
    assert progress["n_trials"] == 9
    assert (progress["n_completed"], progress["n_pending"], progress["n_failed"]) == (7, 1, 1)
    assert progress["best_value"] == min([*COSTS, 0.25])
    assert (progress["metric"], progress["goal"], progress["kernel"]) == (
        "cost",
        "minimize",
        "gmm-ard",
    )
    created = datetime.fromisoformat(progress["created_at"])
    assert datetime.fromisoformat(progress["last_activity_at"]) > created
    listed = client.get("/v1/progress").json()["studies"]
    assert [s["id"] for s in listed] == [study["id"]]
    assert listed[0] == progress
    assert client.get("/v1/progress", params={"name": "no-such-name"}).json() == {"studies": []}

    before = progress["version"]
    tell(client, study["id"], study["pending"]["id"], 0.1)
    after = client.get(f"/v1/studies/{study['id']}/progress").json()
    assert after["version"] > before
    assert (after["n_pending"], after["n_completed"], after["best_value"]) == (0, 8, 0.1)


def test_a_maximised_study_reports_its_largest_value(client: httpx.Client) -> None:
    study_id = create_study(client, objective={"metric": "cost", "goal": "maximize"})
    for i, cost in enumerate(COSTS):
        _attach(client, study_id, i / len(COSTS), cost)
    assert client.get(f"/v1/studies/{study_id}/progress").json()["best_value"] == max(COSTS)
    history = client.get(f"/v1/studies/{study_id}/history").json()
    assert history["best"] == list(np.maximum.accumulate(COSTS))


def test_history_has_one_column_entry_per_trial(
    client: httpx.Client, study: dict[str, Any]
) -> None:
    history = client.get(f"/v1/studies/{study['id']}/history").json()
    assert history["number"] == list(range(9))
    assert history["status"] == ["completed"] * 7 + ["failed", "pending"]
    assert history["source"] == ["attach"] * 6 + ["sobol"] * 3  # n_initial 50
    assert history["value"] == [*COSTS, 0.25, None, None]
    assert history["best"] == list(np.minimum.accumulate([*COSTS, 0.25, 0.25, 0.25]))
    assert history["kernel"] == [None] * 9  # no GP suggestion
    assert (history["metric"], history["goal"], history["n_initial"]) == ("cost", "minimize", 50)
    assert set(history) == {
        "metric",
        "goal",
        "n_initial",
        "number",
        "status",
        "source",
        "value",
        "best",
        "kernel",
    }


def test_trial_pages_slice_filter_and_sort(client: httpx.Client, study: dict[str, Any]) -> None:
    base = f"/v1/studies/{study['id']}/trial-page"
    everything = client.get(f"/v1/studies/{study['id']}/trials").json()["trials"]
    page = client.get(base, params={"offset": 2, "limit": 3}).json()
    assert (page["total"], page["offset"], page["limit"]) == (9, 2, 3)
    assert page["trials"] == everything[2:5]
    assert client.get(base, params={"offset": 8, "limit": 5}).json()["trials"] == everything[8:]
    assert client.get(base, params={"offset": 20}).json()["trials"] == []

    newest_first = client.get(base, params={"order": "-number", "limit": 2}).json()["trials"]
    assert [t["number"] for t in newest_first] == [8, 7]

    by_value = [t["number"] for t in client.get(base, params={"order": "value"}).json()["trials"]]
    completed = sorted(range(7), key=lambda i: [*COSTS, 0.25][i])
    assert by_value == [*completed, 7, 8]  # no value (failed, pending) last, by number
    by_value_down = client.get(base, params={"order": "-value"}).json()["trials"]
    assert [t["number"] for t in by_value_down] == [*reversed(completed), 7, 8]

    pending = client.get(base, params={"status": "pending"}).json()
    assert pending["total"] == 1
    assert [t["id"] for t in pending["trials"]] == [study["pending"]["id"]]
    assert pending["trials"][0]["worker_id"] == "arm-1"


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"order": "cost"}, "order"),
        ({"limit": 0}, "limit"),
        ({"limit": 1001}, "limit"),
        ({"offset": -1}, "offset"),
        ({"status": "running"}, "status"),
    ],
)
def test_a_bad_trial_page_query_is_422_naming_the_parameter(
    client: httpx.Client, study: dict[str, Any], params: dict[str, Any], field: str
) -> None:
    response = client.get(f"/v1/studies/{study['id']}/trial-page", params=params)
    error = assert_error(response, 422)
    assert error.field is not None and error.field.endswith(field), error


def test_unknown_studies_are_404_everywhere(client: httpx.Client) -> None:
    missing = "0" * 32
    for path in ("progress", "history", "trial-page", f"trials/{'1' * 32}/reference"):
        assert_error(client.get(f"/v1/studies/{missing}/{path}"), 404)


def test_the_reference_is_the_gmr_conditional_mean(
    client: httpx.Client, study: dict[str, Any]
) -> None:
    trial = _attach(client, study["id"], 0.5, 0.6)
    reference = client.get(f"/v1/studies/{study['id']}/trials/{trial['id']}/reference").json()
    assert (reference["inputs"], reference["outputs"]) == ([0], [1])
    points = np.asarray(reference["points"])
    assert points.shape == (21, 1)
    np.testing.assert_allclose(points[:, 0], np.linspace(-2.0, 2.0, 21))
    policy = trial["policy"]
    independent = GMM(
        n_components=3,
        priors=np.asarray(policy["weights"]),
        means=np.asarray(policy["means"]),
        covariances=np.asarray(policy["covariances"]),
    )
    expected = independent.predict(np.array([0]), points)  # gmr, not our code
    np.testing.assert_allclose(np.asarray(reference["mean"]), expected, rtol=1e-9, atol=1e-12)
    stds = np.asarray(reference["std"])
    assert stds.shape == (21, 1) and np.all(stds > 0)


def test_a_space_without_gmr_has_no_reference(client: httpx.Client) -> None:
    space = {k: v for k, v in study_body()["space"].items() if k != "gmr"}
    study_id = create_study(client, space=space)
    trial = _attach(client, study_id, 0.1, 0.5)
    response = client.get(f"/v1/studies/{study_id}/trials/{trial['id']}/reference")
    assert assert_error(response, 409).error == "no_gmr"


def test_policy_tensors_keep_full_covariances() -> None:
    covariances = [[[0.04, 0.012], [0.012, 0.01]], [[0.09, -0.02], [-0.02, 0.02]]]
    policy = GMMPolicy(weights=[0.4, 0.6], means=[[0.0, 1.0], [1.0, 0.0]], covariances=covariances)
    tensors = _gmm_tensors(policy)
    assert tensors.corr_cholesky is not None
    np.testing.assert_allclose(tensors.covariances[0].numpy(), covariances, rtol=1e-12)
    np.testing.assert_allclose(tensors.log_weights.exp()[0].numpy(), [0.4, 0.6], rtol=1e-12)


def test_the_history_says_which_asks_came_from_the_design_and_which_from_the_gp(
    client: httpx.Client,
) -> None:
    study_id = create_study(client, kernel="ppk-smooth", n_initial=2)
    design = ask(client, study_id, count=2)
    for i, trial in enumerate(design):
        tell(client, study_id, trial["id"], 0.3 + 0.1 * i)
    _attach(client, study_id, 0.5, 0.2)
    (asked,) = ask(client, study_id)  # 3 completed, past n_initial: the GP's suggestion
    history = client.get(f"/v1/studies/{study_id}/history").json()
    assert history["source"] == ["sobol", "sobol", "attach", "gp"]
    # ... and which kernel's model suggested it (the trial says so too, when read back).
    assert history["kernel"] == [None, None, None, "ppk-smooth"]
    assert asked["suggested_kernel"] == "ppk-smooth"
    trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [t["suggested_kernel"] for t in trials] == [None, None, None, "ppk-smooth"]

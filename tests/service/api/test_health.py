"""``/healthz`` and ``/metrics``."""

from __future__ import annotations

import httpx

from tests.service.api.bodies import ask, asks_by_source, create_study, metric_samples, tell


def test_healthz_is_200(client: httpx.Client) -> None:
    response = client.get("/healthz")
    assert response.status_code == 200, response.text
    assert response.json() == {"status": "ok"}


def test_metrics_report_requests_asks_fits_studies_and_trials(client: httpx.Client) -> None:
    study_id = create_study(client, n_initial=2)
    create_study(client, name="idle")
    first = ask(client, study_id, count=2)
    tell(client, study_id, first[0]["id"], 1.0)
    tell(client, study_id, first[1]["id"], 2.0)
    ask(client, study_id, worker_id="robot")  # from the GP: one fit at least
    failing = ask(client, study_id, worker_id="other")[0]
    fail = {"trial_id": failing["id"], "status": "failed"}
    assert client.post(f"/v1/studies/{study_id}/tell", json=fail).status_code == 200

    response = client.get("/metrics")

    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    for name in (
        "gmmbo_request_seconds",
        "gmmbo_ask_seconds",
        "gmmbo_gp_fit_seconds",
        "gmmbo_studies",
        "gmmbo_trials",
    ):
        assert f"# TYPE {name} " in response.text, name
    assert metric_samples(client, "gmmbo_studies") == {(): 2.0}
    trials = {dict(k)["status"]: v for k, v in metric_samples(client, "gmmbo_trials").items()}
    assert trials == {"pending": 1.0, "completed": 2.0, "failed": 1.0}
    assert asks_by_source(client) == {"sobol": 1, "gp": 2}
    (fits,) = metric_samples(client, "gmmbo_gp_fit_seconds_count").values()
    assert fits >= 1
    requests = metric_samples(client, "gmmbo_request_seconds_count")
    ask_route = (("method", "POST"), ("route", "/v1/studies/{study_id}/ask"), ("status", "200"))
    assert requests[ask_route] == 3

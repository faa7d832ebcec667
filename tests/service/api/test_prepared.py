"""Prepared suggestions over HTTP (issue 13 part 1): while several workers run a study, their
next asks are computed in the background and served from that stock, within the tolerance
and only while the stock has seen every trial of the study."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import torch

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.service.bo.space import PolicySpace
from tests.service.api.bodies import (
    ask,
    asks_by_source,
    create_study,
    metric_samples,
    policy_body,
    policy_distance,
    study_body,
    tell,
)
from tests.service.api.live_server import LiveServer, live_server, service_settings

SPACE = PolicySpace.from_spec(SpaceSpec.model_validate(study_body()["space"]))
TARGET = policy_body(0.5)
PREPARED = (("source", "prepared"),)


def cost(trial: dict[str, Any]) -> float:
    return policy_distance(trial["policy"], TARGET)


def encoded(trial: dict[str, Any]) -> torch.Tensor:
    return SPACE.encode(GMMPolicy.model_validate(trial["policy"]))


def prepared(server: LiveServer) -> None:
    """Wait until the preparations queued so far are done (if the server prepares)."""
    executor = server.app.state.operations._prepare_executor
    if executor is not None:
        executor.submit(lambda: None).result()


def settled(server: LiveServer) -> None:
    """Wait until the background refits queued so far and the preparations they queued
    are done (a robot whose reset outlasts them)."""
    server.app.state.operations.models._executor.submit(lambda: None).result()
    prepared(server)


def stock(server: LiveServer, study_id: str) -> Any:
    return server.app.state.operations._prepared.get(study_id)


def served(client: httpx.Client) -> float:
    return metric_samples(client, "gmmbo_suggestions_total").get(PREPARED, 0.0)


def started_study(
    client: httpx.Client, server: LiveServer, second_count: int = 1
) -> tuple[str, list[dict[str, Any]]]:
    """A study past its 3-trial design with two workers' GP trials pending (asked in turn,
    each waiting for the preparations its ask queued; the second worker asks for
    ``second_count`` trials): its id and the pending trials."""
    study_id = create_study(client, kernel="euclidean", n_initial=3)
    for _ in range(3):
        (trial,) = ask(client, study_id, worker_id="robot-0")
        tell(client, study_id, trial["id"], cost(trial))
    (first,) = ask(client, study_id, worker_id="robot-0")
    settled(server)
    # One worker with its trial pending: it asks after telling, so nothing is prepared.
    alone = stock(server, study_id)
    assert alone is None or not alone.items
    second = ask(client, study_id, second_count, worker_id="robot-1")
    prepared(server)
    return study_id, [first, *second]


def test_a_worker_that_tells_and_asks_again_is_served_the_prepared_suggestion(
    tmp_path: Path,
) -> None:
    settings = service_settings(f"sqlite:///{tmp_path / 'prepared.db'}")
    with live_server(settings, background_fits=True) as server, server.client() as client:
        study_id, (first, second) = started_study(client, server)
        ready = stock(server, study_id)
        assert ready is not None and len(ready.items) == 2  # one per pending trial's worker
        assert ready.pending == {first["id"], second["id"]}
        expected = ready.items[0].x[0].clone()
        before = served(client)
        tell(client, study_id, first["id"], cost(first))
        (third,) = ask(client, study_id, worker_id="robot-0")
        assert served(client) == before + 1
        assert torch.allclose(encoded(third), expected, rtol=0.0, atol=1e-9)
        assert third["suggested_kernel"] == "euclidean"
        # The suggestion was conditioned on both pending trials, so it repeats neither.
        for other in (first, second):
            assert (encoded(third) - encoded(other)).abs().max() > 1e-6
        trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
        assert [t["number"] for t in trials] == list(range(6))
        assert trials[-1]["id"] == third["id"] and trials[-1]["status"] == "pending"

        # The other worker takes the second prepared ask, which uses the stock up: the next
        # stock is prepared at once, with both workers' new trials pending, and an ask that
        # comes while it is computed waits for it instead of computing beside it.
        tell(client, study_id, second["id"], cost(second))
        (fourth,) = ask(client, study_id, worker_id="robot-1")
        assert served(client) == before + 2
        tell(client, study_id, third["id"], cost(third))
        (fifth,) = ask(client, study_id, worker_id="robot-0")
        assert served(client) == before + 3
        renewed = stock(server, study_id)
        assert renewed is not ready and renewed.pending == {third["id"], fourth["id"]}
        assert renewed.served == [fifth["id"]]


def test_an_idle_worker_is_served_what_it_would_have_computed(tmp_path: Path) -> None:
    """A seeded study's only worker who asks after the refit gets the suggestion prepared
    on exactly its data: the same trials as a service that prepares nothing."""
    trials: dict[int, list[dict[str, Any]]] = {}
    for max_lag in (4, 0):
        settings = service_settings(
            f"sqlite:///{tmp_path / f'idle{max_lag}.db'}", prepared_max_lag=max_lag
        )
        with live_server(settings, background_fits=True) as server, server.client() as client:
            study_id = create_study(client, kernel="euclidean", n_initial=3, seed=11)
            for _ in range(6):
                (trial,) = ask(client, study_id, worker_id="robot")
                tell(client, study_id, trial["id"], cost(trial))
                settled(server)
                if max_lag:  # after the design, the next ask is ready before it comes
                    assert (stock(server, study_id) is not None) == (trial["number"] >= 2)
            assert served(client) == (3 if max_lag else 0)  # the GP asks 4-6
            trials[max_lag] = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    for with_stock, without in zip(trials[4], trials[0], strict=True):
        assert with_stock["policy"] == without["policy"]
        assert with_stock["suggested_kernel"] == without["suggested_kernel"]


def test_a_stock_is_not_served_past_the_tolerance(tmp_path: Path) -> None:
    """With ``prepared_max_lag = 1``, two of the three trials the stock treated as pending
    finishing makes it stale: the next ask computes its own suggestion on the new data."""
    settings = service_settings(f"sqlite:///{tmp_path / 'lag.db'}", prepared_max_lag=1)
    with live_server(settings, background_fits=True) as server, server.client() as client:
        study_id, (first, second, _) = started_study(client, server, second_count=2)
        ready = stock(server, study_id)
        assert ready is not None and len(ready.items) == 1  # at most the tolerance
        before = served(client)
        gp_before = asks_by_source(client).get("gp", 0)
        tell(client, study_id, first["id"], cost(first))
        tell(client, study_id, second["id"], cost(second))  # the third one stays pending
        ask(client, study_id, worker_id="robot-0")
        assert served(client) == before
        assert asks_by_source(client).get("gp", 0) == gp_before + 1
        prepared(server)
        # Stale on arrival and never served: dropped, and the preparation after this
        # ordinary ask skipped (the back-off after one miss).
        assert stock(server, study_id) is None


def test_a_stock_is_not_served_after_a_trial_it_did_not_see(tmp_path: Path) -> None:
    """An attached trial (or one asked elsewhere) was not pending when the stock was
    prepared: a suggestion from it could repeat that trial, so the ask computes anew."""
    settings = service_settings(f"sqlite:///{tmp_path / 'unseen.db'}")
    with live_server(settings, background_fits=True) as server, server.client() as client:
        study_id, (first, _) = started_study(client, server)
        assert stock(server, study_id) is not None
        attached = client.post(
            f"/v1/studies/{study_id}/trials",
            json={"policy": policy_body(0.45), "values": {"cost": 0.01}},
        )
        assert attached.status_code == 201, attached.text
        before = served(client)
        tell(client, study_id, first["id"], cost(first))
        ask(client, study_id, worker_id="robot-0")
        assert served(client) == before


def test_nothing_is_prepared_without_a_tolerance(tmp_path: Path) -> None:
    settings = service_settings(f"sqlite:///{tmp_path / 'off.db'}", prepared_max_lag=0)
    with live_server(settings, background_fits=True) as server, server.client() as client:
        assert server.app.state.operations._prepare_executor is None
        study_id = create_study(client, kernel="euclidean", n_initial=2)
        for worker in ("a", "b", "c", "d"):
            ask(client, study_id, worker_id=worker)
        assert stock(server, study_id) is None
        assert served(client) == 0

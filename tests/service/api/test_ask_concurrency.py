"""Asks over HTTP when background fits and other asks run at the same time: a seeded study
is reproducible whatever finished first, and asks that wait are served together."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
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
from tests.service.api.live_server import live_server, service_settings
from tests.service.gated_fits import GatedFits, wait_until

SPACE = PolicySpace.from_spec(SpaceSpec.model_validate(study_body()["space"]))
TARGET = policy_body(0.5)


def cost(policy: dict[str, Any]) -> float:
    return policy_distance(policy, TARGET)


def run_study(
    client: httpx.Client, n_trials: int, rollout_seconds: float, settle: Callable[[], None]
) -> list[Any]:
    """One worker's ask/tell loop on a new seeded study: its trials as unit-cube points.

    A rollout takes ``rollout_seconds``; after each tell, ``settle()`` runs before the next
    ask (e.g. waits for the background refit).
    """
    study_id = create_study(
        client, name=f"repro-{rollout_seconds}", kernel="euclidean", n_initial=9, seed=7
    )
    trials = []
    for _ in range(n_trials):
        (trial,) = ask(client, study_id, worker_id="robot")
        time.sleep(rollout_seconds)
        tell(client, study_id, trial["id"], cost(trial["policy"]))
        settle()
        trials.append(trial)
    # The initial design, then the GP (which names its kernel).
    assert [t["suggested_kernel"] for t in trials] == [None] * 9 + ["euclidean"] * (n_trials - 9)
    return [SPACE.encode(GMMPolicy.model_validate(t["policy"])) for t in trials]


def test_a_seeded_study_gives_the_same_trials_whether_or_not_refits_finished_first(
    tmp_path: Path,
) -> None:
    """The same seeded study twice on a server with background refits: with instant
    rollouts (each ask arrives while the refit after the last tell runs), and with slow
    rollouts while another process loads the CPU, each ask waiting until that refit is done.
    The trials are the same. 12 trials, 9 of them the initial design: from 10 observations
    on, an ask could carry hyperparameters over while a refit runs (``MAX_FIT_LAG``), which
    a seeded study's only worker must never do (before the model cache, trial 10
    differed)."""
    settings = service_settings(f"sqlite:///{tmp_path / 'repro.db'}")
    with live_server(settings, background_fits=True) as server, server.client() as client:
        refits = server.app.state.operations.models._executor

        def refitted() -> None:
            refits.submit(lambda: None).result()  # the refits queued before it are done

        instant = run_study(client, 12, 0.0, lambda: None)
        burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            slow = run_study(client, 12, 0.3, refitted)
        finally:
            burner.kill()
            burner.wait()
    for number, (a, b) in enumerate(zip(instant, slow, strict=True)):
        assert torch.allclose(a, b, rtol=0.0, atol=1e-6), f"trial {number} differs"


def waiting(operations: Any, study_id: str) -> int:
    """How many asks are queued on the study (the computing one's included until it takes
    the batch)."""
    queue = operations._ask_queues.get(study_id)
    return 0 if queue is None else len(queue.waiting)


def held_study(client: httpx.Client, operations: Any) -> tuple[str, GatedFits]:
    """A study whose 3 initial-design trials are told, the background fit after the last
    tell held at its gate (until ``asks_while_held`` opens it)."""
    fits = GatedFits(held_n=3)
    operations.models._fits = fits
    study_id = create_study(client, n_initial=3)
    for _ in range(3):
        (trial,) = ask(client, study_id, worker_id="first")
        tell(client, study_id, trial["id"], cost(trial["policy"]))
    return study_id, fits


def asks_while_held(
    client: httpx.Client,
    operations: Any,
    study_id: str,
    fits: GatedFits,
    workers: list[str],
    hold_seconds: float = 0.0,
) -> list[dict[str, Any]]:
    """One ask per worker, all arrived (one computes, it waits for the fit; the others
    wait) before the fit's gate opens, ``hold_seconds`` later: the workers' trials."""
    try:
        with ThreadPoolExecutor(max_workers=len(workers)) as pool:
            asked = [pool.submit(ask, client, study_id, 1, worker) for worker in workers]
            wait_until(lambda: waiting(operations, study_id) == len(workers))
            time.sleep(hold_seconds)
            fits.gate.set()
            return [future.result()[0] for future in asked]
    finally:
        fits.gate.set()


def test_asks_that_arrive_while_the_study_computes_are_served_by_one_computation(
    tmp_path: Path,
) -> None:
    """Four workers ask while the study's model is being fitted: one computation (one
    snapshot, one model, the trials suggested in turn) answers all four, with four distinct
    trials."""
    settings = service_settings(f"sqlite:///{tmp_path / 'batch.db'}")
    with live_server(settings, background_fits=True) as server, server.client() as client:
        operations = server.app.state.operations
        study_id, fits = held_study(client, operations)
        before = metric_samples(client, "gmmbo_suggestions_total")
        workers = [f"robot-{i}" for i in range(4)]
        results = asks_while_held(client, operations, study_id, fits, workers)
        after = metric_samples(client, "gmmbo_suggestions_total")
        gp = (("source", "gp"),)
        assert after[gp] - before.get(gp, 0.0) == 1  # four asks, one computation
        answered = metric_samples(client, "gmmbo_suggested_asks_total")
        assert answered[gp] == 4
        trials = client.get(f"/v1/studies/{study_id}/trials").json()["trials"]
    assert [t["number"] for t in trials] == list(range(7))
    assert sorted(t["worker_id"] for t in trials[3:]) == workers
    assert {t["id"] for t in trials[3:]} == {r["id"] for r in results}
    points = torch.stack([SPACE.encode(GMMPolicy.model_validate(t["policy"])) for t in trials])
    distances = torch.cdist(points, points, p=float("inf"))
    assert distances[~torch.eye(7, dtype=torch.bool)].min() > 1e-6  # no two alike


def test_asks_served_together_report_where_their_time_went(tmp_path: Path) -> None:
    """Four workers ask while the fit their GP needs is held: ``/metrics`` reports each
    ask's phases, and how each GP ask's computation got its GP. The fit is held 0.5 s after
    all four arrived, so each ask spent at least that long waiting for it: in the ``model``
    phase, or in ``preparation`` when the suggestion prepared for the idle study after an
    earlier refit waits for the held fit first (its leader is then served from it)."""
    settings = service_settings(f"sqlite:///{tmp_path / 'phases.db'}")
    with live_server(settings, background_fits=True) as server, server.client() as client:
        operations = server.app.state.operations
        study_id, fits = held_study(client, operations)
        wait_until(lambda: fits.held_calls == 1)  # the refit after the last tell is held
        workers = [f"robot-{i}" for i in range(4)]
        asks_while_held(client, operations, study_id, fits, workers, hold_seconds=0.5)
        counts = metric_samples(client, "gmmbo_ask_phase_seconds_count")
        sums = {
            dict(k)["phase"]: v
            for k, v in metric_samples(client, "gmmbo_ask_phase_seconds_sum").items()
        }
        ways = metric_samples(client, "gmmbo_ask_models_total")
        latency = sum(metric_samples(client, "gmmbo_ask_seconds_sum").values())
        sources = asks_by_source(client)
    phases = {"queue", "read", "preparation", "model", "suggest", "insert", "other"}
    assert {dict(k)["phase"] for k in counts} == phases
    assert all(value == 7 for value in counts.values())  # 3 initial-design asks, 4 others
    assert sources.get("gp", 0) + sources.get("prepared", 0) == 4
    assert sum(ways.values()) == sources.get("gp", 0) > 0  # one way per GP ask
    assert {dict(k)["way"] for k in ways} <= {"cached", "carried", "awaited", "fitted"}
    assert sums["model"] + sums["preparation"] >= 4 * 0.5
    assert sums["suggest"] > 0.0
    assert sums["insert"] > 0.0
    # An ask's phases add up to its time in the operations layer, inside the route's.
    assert sum(sums.values()) <= latency

"""End to end: the service with ``gmm-ard`` beats random search on a synthetic GMM objective.

The objective is cheap and known: the squared distance of component 1's mean to a target,
plus a ten times smaller term on component 0's mean. Standard deviations are fixed, so the
search space is the four mean coordinates. Over three seeds, the mean best value after 30
trials asked of the service must beat the mean best of 30 uniform random policies. The
numbers are printed (``pytest -s``) and kept as the test's user properties.

Fits run on the request path (``background_fits=False``): every ask sees a GP fitted to
all the data told so far, which makes the run reproducible from the seeds. (With background
fits and an objective that answers at once, asks outrun the fits and use hyperparameters
several observations old; real rollouts take long enough for the fits to catch up.)
"""

from __future__ import annotations

import random
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from tests.service.api.bodies import ask, create_study, tell
from tests.service.api.live_server import live_server, service_settings

N_TRIALS = 30
SEEDS = (0, 1, 2)
BOX = [[-1.0, 1.0], [-1.0, 1.0]]
TARGET_1 = (0.55, -0.35)
TARGET_0 = (-0.4, 0.6)
SPACE = {
    "n_components": 2,
    "n_dims": 2,
    "mean_bounds": BOX,
    "std_bounds": [0.1, 0.1],  # fixed: only the means are searched
    "covariance": "diagonal",
    "weights": "equal",
}


def objective(policy: dict[str, Any]) -> float:
    (x0, y0), (x1, y1) = policy["means"]
    far_1 = (x1 - TARGET_1[0]) ** 2 + (y1 - TARGET_1[1]) ** 2
    far_0 = (x0 - TARGET_0[0]) ** 2 + (y0 - TARGET_0[1]) ** 2
    return far_1 + 0.1 * far_0


def random_search(seed: int) -> float:
    """Best objective of ``N_TRIALS`` policies drawn uniformly from the space."""
    rng = random.Random(seed)
    draws = (
        {"means": [[rng.uniform(lo, hi) for lo, hi in BOX] for _ in range(2)]}
        for _ in range(N_TRIALS)
    )
    return min(objective(policy) for policy in draws)


def service_search(client: httpx.Client, seed: int) -> float:
    """Best objective of ``N_TRIALS`` policies asked of the service, told one by one."""
    study_id = create_study(
        client,
        name=f"e2e-{seed}",
        space=SPACE,
        kernel="gmm-ard",
        n_initial=10,
        seed=seed,
        objective={"metric": "cost", "goal": "minimize"},
    )
    best = float("inf")
    for _ in range(N_TRIALS):
        (trial,) = ask(client, study_id)
        value = objective(trial["policy"])
        tell(client, study_id, trial["id"], value)
        best = min(best, value)
    reported = client.get(f"/v1/studies/{study_id}/best").json()["values"]["cost"]
    assert reported == best
    return best


def test_gmm_ard_beats_random_search(
    tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    settings = service_settings(f"sqlite:///{tmp_path / 'e2e.db'}")
    with live_server(settings, background_fits=False) as server, server.client() as client:
        bo = [service_search(client, seed) for seed in SEEDS]
    uniform = [random_search(seed) for seed in SEEDS]

    record_property("bo_best", bo)
    record_property("random_best", uniform)
    print(f"\nbest after {N_TRIALS} trials: gmm-ard {bo}, random {uniform}")
    print(f"mean: gmm-ard {statistics.mean(bo):.4g}, random {statistics.mean(uniform):.4g}")
    assert statistics.mean(bo) < statistics.mean(uniform)

"""Shared fixtures of the simulator tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from gmmbo.client.schema import GMMPolicy
from gmmbo.simulator.task import ReachingTask, default_task


@pytest.fixture(scope="session")
def task() -> ReachingTask:
    return default_task()


MovedPolicy = Callable[[ReachingTask, dict[int, tuple[float, float]]], GMMPolicy]


def _policy_with_means(task: ReachingTask, xy: dict[int, tuple[float, float]]) -> GMMPolicy:
    centre = task.example_policy()
    means = np.array(centre.means)
    for k, point in xy.items():
        means[k, 1:] = point
    return GMMPolicy(weights=centre.weights, means=means.tolist(), covariances=centre.covariances)


@pytest.fixture(scope="session")
def policy_with_means() -> MovedPolicy:
    """``f(task, {k: (x, y)})``: the centre policy of ``task`` with component ``k``'s mean
    moved to ``(x, y)``."""
    return _policy_with_means

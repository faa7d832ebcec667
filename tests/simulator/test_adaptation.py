"""The adaptation task A1: a demonstration policy, a moved target, an obstacle on its path."""

from __future__ import annotations

import numpy as np
import pytest

from gmmbo.service.bo.space import PolicySpace
from gmmbo.simulator.adaptation import (
    CONTACT_PENALTY,
    AdaptationTask,
    Obstacle,
    adaptation_task,
    adaptation_task_named,
)
from gmmbo.simulator.errors import RolloutAbortedError
from gmmbo.simulator.sampling import SpaceSampler


@pytest.fixture(scope="module")
def task() -> AdaptationTask:
    return adaptation_task()


def test_the_demonstration_hits_the_obstacle_and_misses_the_moved_target(
    task: AdaptationTask,
) -> None:
    metrics = task.evaluate(task.demonstration)

    assert metrics["contact"] == 1.0 and metrics["clearance"] < 0
    assert metrics["end_distance"] > 0.05  # the target moved by 6.4 cm
    assert metrics["cost"] == pytest.approx(
        metrics["end_distance"] + CONTACT_PENALTY - metrics["clearance"]
    )
    assert not task.succeeded(metrics)


def test_the_space_is_centred_on_the_demonstration_and_searches_means_and_weights(
    task: AdaptationTask,
) -> None:
    spec = task.space()
    space = PolicySpace.from_spec(spec)

    assert spec.centre == task.demonstration and spec.gmr is not None
    assert space.dim == 3 + 4 * 2  # weight logits, (x, y) means; times, stds, correlations fixed
    centre = space.encode(task.demonstration)
    np.testing.assert_allclose(centre.numpy(), 0.5, atol=1e-9)  # the box is symmetric about it
    # The simulator decodes the cube's centre to the demonstration too (CMA-ES's start).
    sampler = SpaceSampler(spec)
    decoded = sampler.decode(np.full(sampler.n_params, 0.5))
    np.testing.assert_allclose(decoded.means, task.demonstration.means, atol=1e-12)


def test_the_clearance_is_the_paths_distance_from_the_disc_negative_inside() -> None:
    obstacle = Obstacle((0.0, 0.0), 0.1)
    path = np.array([[0.5, 0.0], [0.2, 0.05], [0.0, 0.3]])
    inside = np.array([[0.5, 0.0], [0.05, 0.0], [0.0, 0.3]])

    assert obstacle.clearance(path) == pytest.approx(np.hypot(0.2, 0.05) - 0.1)
    assert obstacle.clearance(inside) == pytest.approx(-0.05)


def test_the_task_is_the_same_for_the_same_seed_and_differs_for_another(
    task: AdaptationTask,
) -> None:
    assert adaptation_task() is task  # cached: building it fits a GMM
    other = adaptation_task(seed=1)
    assert other.obstacle != task.obstacle
    assert other.demonstration != task.demonstration


def test_in_a1f_contact_aborts_the_rollout_and_other_rollouts_cost_what_they_cost_in_a1(
    task: AdaptationTask,
) -> None:
    aborting = adaptation_task_named("A1F")
    assert adaptation_task_named("A1") is task and adaptation_task_named("A1F") is aborting
    assert aborting.name == "A1F" and aborting.space() == task.space()
    with pytest.raises(RolloutAbortedError, match="contact"):
        aborting.evaluate(task.demonstration)  # it crosses the obstacle
    rng = np.random.default_rng(3)
    free = 0
    for _ in range(40):
        policy = task.sample_policy(rng)
        metrics = task.evaluate(policy)
        if metrics["contact"]:
            with pytest.raises(RolloutAbortedError):
                aborting.evaluate(policy)
        else:
            free += 1
            assert aborting.evaluate(policy) == metrics
    assert 0 < free < 40  # both kinds among random policies of the space
    with pytest.raises(ValueError, match="A1F"):
        adaptation_task_named("A2")

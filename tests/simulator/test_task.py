"""The default task's space, its random policies, and the dependencies it is built for."""

from __future__ import annotations

import numpy as np
import pytest

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.simulator.errors import InvalidConfigError
from gmmbo.simulator.sensitivity import component_sensitivity, pick_freeze
from gmmbo.simulator.task import DEFAULT_TARGET, ReachingTask, TaskConfig


def test_space_is_a_valid_spec_with_fixed_component_times(task: ReachingTask):
    space = SpaceSpec.model_validate(task.space().model_dump())
    assert (space.n_components, space.n_dims) == (4, 3)
    assert (space.covariance, space.weights) == ("diagonal", "equal")
    boxes = np.array(space.mean_bounds_per_component())
    np.testing.assert_allclose(boxes[:, 0, 0], [0.25, 0.75, 1.25, 1.75])
    np.testing.assert_allclose(boxes[:, 0, 0], boxes[:, 0, 1])  # time fixed: low == high
    (x0, x1), (y0, y1) = boxes[3, 1], boxes[3, 2]
    assert x0 < DEFAULT_TARGET[0] < x1 and y0 < DEFAULT_TARGET[1] < y1  # x_hat in the last box
    assert boxes[1, 1, 1] > 1.0 > boxes[1, 1, 0]  # component 2 reaches past the workspace


def test_space_is_a_copy(task: ReachingTask):
    space = task.space()
    space.n_components = 99
    assert task.space().n_components == 4


def test_sampled_and_example_policies_fit_and_roll_out(task: ReachingTask):
    rng = np.random.default_rng(0)
    for policy in [task.example_policy(), task.sample_policy(rng)]:
        assert isinstance(policy, GMMPolicy)
        policy.check_fits(task.space())
        result = task.rollout(policy)
        assert 0.0 <= result.f1 <= 0.25**2
        assert 0.0 <= result.f2 < 2.0


def test_components_split_the_two_costs(task: ReachingTask):
    # a small version of docs/simulator.md's measurement (N = 256 there)
    sens = component_sensitivity(task, n_base=32, seed=0)
    f1, f2 = sens.total[:, 0], sens.total[:, 1]
    assert int(np.argmax(f1)) == 1 and f1[1] > 0.5
    assert int(np.argmax(f2)) == 3 and f2[3] > 0.5
    assert f1[1] > 20 * max(f1[[0, 2, 3]]) and f2[3] > 20 * max(f2[[0, 1, 2]])


def test_pick_freeze_recovers_known_indices():
    # f = u0 + 2 u1 (+ nothing from u2): variances 1/12 and 4/12, so S = (0.2, 0.8, 0)
    def model(u: np.ndarray) -> np.ndarray:
        return np.array([u[0] + 2 * u[1], u[0] * u[1]])

    groups = [slice(0, 1), slice(1, 2), slice(2, 3)]
    sens = pick_freeze(model, 3, groups, 4000, np.random.default_rng(0), n_bootstrap=50)
    np.testing.assert_allclose(sens.total[:, 0], [0.2, 0.8, 0.0], atol=0.03)
    np.testing.assert_allclose(sens.first[:, 0], [0.2, 0.8, 0.0], atol=0.05)
    assert sens.total[2, 1] == 0.0
    # u0 u1 has an interaction: total effects add up to more than one
    assert sens.total[0, 1] + sens.total[1, 1] > 1.0
    assert sens.n_evaluations == 4000 * 5
    assert (sens.total_low <= sens.total + 1e-12).all() and (
        sens.total <= sens.total_high + 1e-12
    ).all()


def test_task_config_is_checked():
    with pytest.raises(InvalidConfigError):
        TaskConfig(boxes=(((1.0, 0.0), (0.0, 1.0)),))
    with pytest.raises(InvalidConfigError):
        TaskConfig(time_std_bounds=(0.0, 0.1))


def test_any_number_of_components(task: ReachingTask):
    boxes = (((0.4, 0.5), (-0.4, -0.3)), ((0.5, 0.6), (0.4, 0.5)))
    two = ReachingTask(TaskConfig(boxes=boxes, covariance="full", weights="learned"))
    space = two.space()
    assert space.n_components == 2 and space.covariance == "full"
    policy = two.sample_policy(np.random.default_rng(4))
    assert len(policy.weights) == 2
    result = two.rollout(policy)
    assert np.isfinite([result.f1, result.f2]).all()

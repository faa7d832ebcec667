"""Rollouts: costs from the simulated arm, determinism, noise, physics checks, bad policies."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from gmmbo.client.schema import GMMPolicy
from gmmbo.simulator.arm import ArmConfig, PlanarArm
from gmmbo.simulator.control import ControllerConfig
from gmmbo.simulator.errors import InvalidConfigError, InvalidPolicyError
from gmmbo.simulator.kinematics import forward_kinematics, manipulability
from gmmbo.simulator.rollout import RolloutConfig, correlated_noise, rollout
from gmmbo.simulator.task import DEFAULT_TARGET, ReachingTask, TaskConfig

MAX_DET = 0.25**2  # (l1 l2)^2 of the default arm


def test_last_component_at_target_ends_at_target(task: ReachingTask, policy_with_means):
    result = task.rollout(policy_with_means(task, {3: DEFAULT_TARGET}))
    final_error = float(np.linalg.norm(result.hand[-1] - result.hand_reference[-1]))
    assert result.f2 < 0.005
    assert result.f2 <= final_error + 0.001  # within the tracking error of x_hat
    far = task.rollout(policy_with_means(task, {3: (0.2, 0.7)}))
    assert far.f2 == pytest.approx(math.dist((0.2, 0.7), DEFAULT_TARGET), abs=0.01)


def test_motion_through_the_stretched_arm_gives_f1_near_zero(task: ReachingTask, policy_with_means):
    stretched = task.rollout(policy_with_means(task, {1: (1.4, 0.0)}))  # beyond reach
    comfortable = task.rollout(policy_with_means(task, {1: (0.72, 0.0)}))
    assert stretched.f1 < 1e-3 * MAX_DET
    assert stretched.diagnostics.unreachable_fraction > 0.1
    assert 0.5 < stretched.diagnostics.f1_time < 1.0  # while component 2 is active
    assert comfortable.f1 > 0.85 * MAX_DET
    assert comfortable.diagnostics.unreachable_fraction == 0.0


def test_costs_come_from_the_simulated_angles_not_the_reference(
    task: ReachingTask, policy_with_means
):
    weak = dataclasses.replace(
        task.config.rollout.controller, torque_limits=(2.0, 1.0), kp=(20.0, 10.0)
    )
    config = dataclasses.replace(task.config.rollout, controller=weak)
    result = rollout(policy_with_means(task, {1: (1.4, 0.0)}), config)
    reference_f1 = float(manipulability(result.q_reference, (0.5, 0.5)).min())
    assert reference_f1 < 1e-9  # the reference does pass through the stretched arm
    assert result.f1 == pytest.approx(float(result.manipulability.min()))
    assert result.f1 > 100 * max(reference_f1, 1e-6)  # the weak arm never gets there
    assert result.f2 == pytest.approx(
        float(np.linalg.norm(forward_kinematics(result.q[-1], (0.5, 0.5)) - DEFAULT_TARGET))
    )
    assert result.diagnostics.saturated_fraction > 0.5
    assert (np.abs(result.torques) <= np.array([2.0, 1.0]) + 1e-12).all()


def test_recorded_arrays_have_one_row_per_control_step(task: ReachingTask):
    result = task.rollout(task.example_policy())
    n = 200
    assert result.t.shape == (n + 1,) and result.t[-1] == pytest.approx(2.0)
    for name in ("q", "qd", "hand", "q_reference", "hand_reference"):
        assert getattr(result, name).shape == (n + 1, 2), name
    assert result.torques.shape == (n, 2)
    assert result.manipulability.shape == (n + 1,)
    np.testing.assert_allclose(result.q[0], task.config.rollout.start, atol=1e-12)
    np.testing.assert_allclose(result.qd[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(result.hand, forward_kinematics(result.q, (0.5, 0.5)))
    assert 0.0 <= result.diagnostics.saturated_fraction <= 1.0
    assert result.diagnostics.tracking_rms <= result.diagnostics.tracking_max


def test_joints_hold_together(task: ReachingTask):
    rng = np.random.default_rng(5)
    for _ in range(3):
        result = task.rollout(task.sample_policy(rng))
        assert result.diagnostics.constraint_error_max < 2e-3  # metres of joint drift


def test_deterministic_rollouts_repeat_and_ignore_the_seed(task: ReachingTask):
    policy = task.sample_policy(np.random.default_rng(2))
    a, b = task.rollout(policy), task.rollout(policy, seed=99)
    np.testing.assert_array_equal(a.q, b.q)
    assert (a.f1, a.f2) == (b.f1, b.f2)
    assert a.seed is None and not a.stochastic


def test_same_seed_same_stochastic_rollout_and_different_seeds_differ(task: ReachingTask):
    policy = task.sample_policy(np.random.default_rng(2))
    a = task.rollout(policy, seed=7, stochastic=True)
    b = task.rollout(policy, seed=7, stochastic=True)
    c = task.rollout(policy, seed=8, stochastic=True)
    deterministic = task.rollout(policy)
    np.testing.assert_array_equal(a.q, b.q)
    assert (a.f1, a.f2) == (b.f1, b.f2)
    assert not np.allclose(a.hand_reference, c.hand_reference)
    assert a.f2 != c.f2
    assert not np.allclose(a.hand_reference, deterministic.hand_reference)
    assert a.seed == 7


def test_stochastic_rollout_without_seed_records_one_that_repeats_it(task: ReachingTask):
    policy = task.example_policy()
    a = task.rollout(policy, stochastic=True)
    assert isinstance(a.seed, int)
    b = task.rollout(policy, stochastic=True, seed=a.seed)
    np.testing.assert_array_equal(a.q, b.q)


def test_noise_scales_with_the_components_spread(task: ReachingTask):
    base = task.example_policy()
    deterministic = task.rollout(base)
    cov = np.array(base.covariances)
    deviations = []
    for std in (1e-4, 0.05):
        cov[:, 1:, 1:] = np.eye(2) * std**2
        policy = GMMPolicy(weights=base.weights, means=base.means, covariances=cov.tolist())
        noisy = task.rollout(policy, seed=3, stochastic=True)
        gap = noisy.hand_reference - deterministic.hand_reference
        deviations.append(float(np.sqrt(np.mean(gap**2))))
    assert deviations[0] < 1e-3
    assert 0.01 < deviations[1] < 0.15
    assert deviations[1] > 100 * deviations[0]


def test_correlated_noise_has_unit_variance_and_is_smooth():
    z = correlated_noise(20000, 2, 0.0025, 0.1, np.random.default_rng(0))
    assert z.shape == (20000, 2)
    np.testing.assert_allclose(z.var(axis=0), 1.0, atol=0.25)
    lag1 = np.mean(z[1:] * z[:-1]) / np.mean(z * z)
    assert lag1 > 0.99  # theory: exp(-(0.0025)^2 / (4 * 0.1^2))
    lag_far = np.mean(z[400:] * z[:-400]) / np.mean(z * z)  # 1 s apart
    assert abs(lag_far) < 0.2


def test_joint_space_policy_ends_at_its_last_component():
    task = ReachingTask(
        TaskConfig(rollout=dataclasses.replace(TaskConfig().rollout, policy_space="joint"))
    )
    space = task.space()
    boxes = np.array(space.mean_bounds_per_component())
    assert boxes.shape == (4, 3, 2)
    policy = task.sample_policy(np.random.default_rng(0))
    q_last = np.array(policy.means[-1][1:])
    result = task.rollout(policy)
    np.testing.assert_allclose(result.q[-1], q_last, atol=0.01)
    np.testing.assert_allclose(
        result.hand_reference[-1], forward_kinematics(q_last, (0.5, 0.5)), atol=0.01
    )
    # the joint-space boxes hold the joint angles of the task-space boxes' corners
    start = task.config.rollout.start
    assert boxes[0, 1, 0] - 1 < start[0] < boxes[0, 1, 1] + 1


def test_gravity_is_compensated_in_a_vertical_plane():
    arm = ArmConfig(gravity=(0.0, -9.81))
    start = (0.3, -1.2)
    hold = forward_kinematics(start, arm.lengths)
    policy = {
        "weights": [1.0],
        "means": [[1.0, float(hold[0]), float(hold[1])]],
        "covariances": [np.diag([1.0, 0.01, 0.01]).tolist()],
    }
    errors = {}
    for compensate in (True, False):
        controller = ControllerConfig(gravity_compensation=compensate)
        config = RolloutConfig(start=start, target=(0.0, 0.0), arm=arm, controller=controller)
        errors[compensate] = rollout(policy, config).diagnostics.tracking_max
    assert errors[True] < 1e-3
    assert errors[False] > 10 * errors[True]  # PD alone sags under gravity


def test_arm_state_round_trips_through_pymunk():
    arm = PlanarArm(ArmConfig(lengths=(0.7, 0.3)), q0=(0.4, -1.1), qd0=(0.5, -2.0))
    q1, q2, w1, w2 = arm.joint_state()
    assert (q1, q2) == pytest.approx((0.4, -1.1))
    assert (w1, w2) == pytest.approx((0.5, -2.0))
    np.testing.assert_allclose(arm.hand(), forward_kinematics((0.4, -1.1), (0.7, 0.3)), atol=1e-12)
    arm.space.step(0.001)  # consistent velocities: the joints do not jerk apart
    q = arm.joint_state()[:2]
    np.testing.assert_allclose(arm.hand(), forward_kinematics(q, (0.7, 0.3)), atol=1e-6)


def test_joint_limits_stop_the_elbow():
    arm = ArmConfig(joint_limits=((-math.pi, math.pi), (-1.0, 1.0)))
    policy = {  # asks for q2 = -2.5 rad (folded) in joint space
        "weights": [1.0],
        "means": [[1.0, 0.0, -2.5]],
        "covariances": [np.eye(3).tolist()],
    }
    config = RolloutConfig(start=(0.0, -0.5), target=(0.0, 0.0), arm=arm, policy_space="joint")
    result = rollout(policy, config)
    assert result.q_reference[:, 1].min() == pytest.approx(-1.0)  # clipped reference
    assert result.q[:, 1].min() > -1.0 - 0.02  # and the limit joint holds
    assert result.diagnostics.unreachable_fraction == 1.0


@pytest.mark.parametrize(
    ("policy", "needle"),
    [
        (
            {"weights": [1.0], "means": [[0.0, 1.0]], "covariances": [np.eye(2).tolist()]},
            "3-dimensional",
        ),
        (
            {
                "weights": [1.0],
                "means": [[0.0, 1.0, 0.0]],
                "covariances": [[[1, 2, 0], [2, 1, 0], [0, 0, 1]]],
            },
            "positive definite",
        ),
        (
            {
                "weights": [1.0],
                "means": [[0.0, float("nan"), 0.0]],
                "covariances": [np.eye(3).tolist()],
            },
            "means[0][1]",
        ),
        (
            {
                "weights": [0.5, 0.6],
                "means": [[0, 0, 0]] * 2,
                "covariances": [np.eye(3).tolist()] * 2,
            },
            "sum to 1",
        ),
        ({"weights": [1.0], "means": [[0, 0, 0]]}, "covariances"),
        ([1, 2, 3], "JSON object"),
    ],
)
def test_bad_policies_are_refused_naming_the_field(task: ReachingTask, policy: object, needle: str):
    with pytest.raises(InvalidPolicyError) as info:
        task.rollout(policy)  # type: ignore[arg-type]
    assert needle in str(info.value)
    assert "\n" not in str(info.value)


def test_degenerate_time_variance_is_an_invalid_policy(task: ReachingTask):
    policy = {
        "weights": [1.0],
        "means": [[100.0, 0.5, 0.5]],  # 100 s away with a 1e-154 s spread: no finite density
        "covariances": [np.diag([1e-308, 0.01, 0.01]).tolist()],
    }
    with pytest.raises(InvalidPolicyError, match="covariances"):
        task.rollout(policy)


def test_inconsistent_configurations_are_refused():
    with pytest.raises(InvalidConfigError, match="elbow"):
        ArmConfig(elbow="up", joint_limits=((-3.0, 3.0), (0.1, 2.0)))
    with pytest.raises(InvalidConfigError, match="multiple of dt"):
        RolloutConfig(start=(0.0, -1.0), target=(0.0, 0.0), horizon=1.005)
    with pytest.raises(InvalidConfigError, match="joint limits"):
        RolloutConfig(start=(0.0, 3.0), target=(0.0, 0.0))
    with pytest.raises(InvalidConfigError):
        ControllerConfig(torque_limits=(0.0, 1.0))


def test_result_serialises_to_json(task: ReachingTask):
    result = task.rollout(task.example_policy())
    body = json.loads(json.dumps(result.to_json_dict(arrays=True), allow_nan=False))
    assert body["f1"] == result.f1 and body["f2"] == result.f2
    assert set(body["diagnostics"]) >= {"tracking_rms", "tracking_max", "saturated_fraction"}
    assert len(body["q"]) == 201
    assert "q" not in result.to_json_dict()

"""The planar two-link arm of the paper's Fig. 3, simulated in pymunk and driven by GMM policies.

Public API::

    from gmmbo.simulator import default_task
    task = default_task()                       # the ReachingTask of gmmbo.simulator.task
    space = task.space()                        # gmmbo.client.schema.SpaceSpec of a study
    policy = task.sample_policy(np.random.default_rng(0))
    result = task.rollout(policy)               # RolloutResult: f1, f2, diagnostics, arrays
    result = task.rollout(policy, stochastic=True, seed=3)

Pictures: ``gmmbo.simulator.picture.draw_rollout`` (imports matplotlib on first use only).

Named tasks, each a study-ready objective: ``gmmbo.simulator.suite.suite_task("T1")`` (a
``SuiteTask`` with ``space()``, ``evaluate(policy, seed=...)``, ``metric``, ``goal``; the
names are ``gmmbo.simulator.suite.SUITE``).
"""

from gmmbo.simulator.arm import ArmConfig, PlanarArm
from gmmbo.simulator.control import ControllerConfig
from gmmbo.simulator.errors import (
    InvalidConfigError,
    InvalidPolicyError,
    SimulationError,
    SimulatorError,
)
from gmmbo.simulator.rollout import RolloutConfig, RolloutDiagnostics, RolloutResult, rollout
from gmmbo.simulator.sampling import SpaceSampler, sample_policy
from gmmbo.simulator.task import ReachingTask, TaskConfig, default_task

__all__ = [
    "ArmConfig",
    "ControllerConfig",
    "InvalidConfigError",
    "InvalidPolicyError",
    "PlanarArm",
    "ReachingTask",
    "RolloutConfig",
    "RolloutDiagnostics",
    "RolloutResult",
    "SimulationError",
    "SimulatorError",
    "SpaceSampler",
    "TaskConfig",
    "default_task",
    "rollout",
    "sample_policy",
]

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

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

#: The public names and the modules that define them. They are imported on first use
#: (PEP 562), so that the simulator's numpy-only modules (``pick_freeze``, ``sampling``)
#: import without pymunk: the service uses ``pick_freeze`` and does not install it.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "arm": ("ArmConfig", "PlanarArm"),
    "control": ("ControllerConfig",),
    "errors": ("InvalidConfigError", "InvalidPolicyError", "SimulationError", "SimulatorError"),
    "rollout": ("RolloutConfig", "RolloutDiagnostics", "RolloutResult", "rollout"),
    "sampling": ("SpaceSampler", "sample_policy"),
    "task": ("ReachingTask", "TaskConfig", "default_task"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

if TYPE_CHECKING:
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


def __getattr__(name: str) -> object:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # found directly from now on
    return value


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

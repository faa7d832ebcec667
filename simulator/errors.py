"""The simulator's one error tree.

Everything the simulator raises on purpose derives from :class:`SimulatorError`, so a caller
(the client, the CLI) can catch the family with one ``except`` and a bug with another.
"""

from __future__ import annotations


class SimulatorError(Exception):
    """Base of every error the simulator raises on purpose."""


class InvalidPolicyError(SimulatorError, ValueError):
    """The policy cannot be rolled out: malformed (shapes, NaN, not positive definite) or of a
    dimension the task does not take. The message is one line and names the field."""


class InvalidConfigError(SimulatorError, ValueError):
    """An arm, controller or task configuration is inconsistent (e.g. a joint-limit range that
    excludes the chosen elbow branch)."""


class SimulationError(SimulatorError, RuntimeError):
    """The physics produced non-finite states (a diverged simulation)."""


class RolloutAbortedError(SimulatorError, RuntimeError):
    """A task's safety limit stopped the rollout (task F1: the elbow reached its joint
    limit): the policy failed, and the evaluation has no metrics. The message is one line."""

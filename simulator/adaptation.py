"""Adapting a demonstrated policy: a moved target and an obstacle on the demonstrated path.

The workflow of BOpt-GMM (robot-learning-freiburg/bopt_gmm) on the simulated arm: a person
demonstrates a reach (:mod:`gmmbo.simulator.demonstrator`), a GMM is fitted to the
demonstrations by EM (:func:`gmmbo.simulator.demonstrations.fit_policy`), and then the world
changes: the target has moved and an obstacle stands where the demonstrated hand passed. A
study searches a space around the demonstration policy (``SpaceSpec.around``) for a policy
that reaches the new target without touching the obstacle.

The cost of one deterministic rollout, in metres::

    cost = ||x_T − x̂'||                              without contact,
           ||x_T − x̂'|| + CONTACT_PENALTY + depth    if the hand entered the obstacle,

with ``depth`` the deepest penetration of the hand's recorded path into the disc: every
contact-free policy that ends within 0.5 m beats every colliding one, and among colliding
ones shallower is better (a gradient out of the obstacle). A rollout **succeeds** when it
has no contact and ends within ``SUCCESS_DISTANCE`` of x̂'. Only the hand is checked (the
links may sweep the disc): the obstacle stands for a region the tool must not enter.

**A1F** is the same task where contact is what it is on a robot with a safety stop: the
rollout is aborted (``RolloutAbortedError``, a failed trial with no metrics) instead of
penalised; its cost is ``||x_T − x̂'||`` of the contact-free rollouts. A study learns where
rollouts fail from the failed trials (the service's failure model, issue 14); the penalty
of A1 is a 0.5 m jump that a stationary GP of the cost has to smooth over instead.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from gmmbo.client.schema import GMMPolicy, Goal, SpaceSpec
from gmmbo.simulator.demonstrations import fit_policy
from gmmbo.simulator.demonstrator import simulate_demonstrations
from gmmbo.simulator.errors import RolloutAbortedError
from gmmbo.simulator.kinematics import Pair
from gmmbo.simulator.policy import PolicyLike, parse_policy
from gmmbo.simulator.rollout import RolloutResult
from gmmbo.simulator.sampling import SpaceSampler
from gmmbo.simulator.task import ReachingTask, default_task

#: Added to the cost of a rollout whose hand entered the obstacle (metres).
CONTACT_PENALTY = 0.5
#: A rollout succeeds without contact and within this distance of the new target (metres).
SUCCESS_DISTANCE = 0.01
#: The adaptation tasks by name (benchmarks.search runs them with ``--tasks A1,A1F``).
ADAPTATION_TASKS: tuple[str, ...] = ("A1", "A1F")


@dataclass(frozen=True)
class Obstacle:
    """A disc in the plane the hand must not enter (metres)."""

    centre: Pair
    radius: float

    def clearance(self, hand: np.ndarray) -> float:
        """The smallest distance of the path (``n x 2``) from the disc; negative inside."""
        distances = np.linalg.norm(hand - np.asarray(self.centre), axis=1) - self.radius
        return float(distances.min())


@dataclass(frozen=True, eq=False)
class AdaptationTask:
    """Adapt a demonstration policy to a moved target around an obstacle.

    Attributes:
        name: ``"A1"``.
        description: one sentence.
        demonstrations: the ``(t, x, y)`` demonstrations the policy was fitted to.
        demonstration: the fitted policy (``K`` components, full covariances, sorted by time).
        obstacle: the disc on the demonstrated path.
        reaching_task: the arm and rollout, with ``x̂'`` as the target.
        around: the keyword arguments of ``SpaceSpec.around`` that make :meth:`space`.
        contact: what touching the obstacle does: ``"penalty"`` (A1: the cost above) or
            ``"abort"`` (A1F: the rollout fails).
    """

    name: str
    description: str
    demonstrations: list[np.ndarray]
    demonstration: GMMPolicy
    obstacle: Obstacle
    reaching_task: ReachingTask
    around: dict[str, Any]
    metric: str = "cost"
    goal: Goal = "minimize"
    #: A cost below this is a success (contact costs at least CONTACT_PENALTY, or fails).
    success_cost: float = SUCCESS_DISTANCE
    contact: Literal["penalty", "abort"] = "penalty"

    @property
    def target(self) -> Pair:
        return self.reaching_task.config.rollout.target

    def space(self) -> SpaceSpec:
        """The space around the demonstration policy (``centre`` is that policy)."""
        return SpaceSpec.around(self.demonstration, **self.around)

    def sample_policy(self, rng: np.random.Generator) -> GMMPolicy:
        """A random policy of :meth:`space`."""
        return SpaceSampler(self.space()).sample(rng)

    def rollout(self, policy: PolicyLike) -> RolloutResult:
        return self.reaching_task.rollout(parse_policy(policy))

    def metrics_of(self, result: RolloutResult) -> dict[str, float]:
        """``cost``, ``end_distance`` (= ``f2``), ``clearance``, ``contact`` (0/1), ``f1``."""
        clearance = self.obstacle.clearance(result.hand)
        contact = clearance < 0.0
        cost = result.f2 + (CONTACT_PENALTY - clearance if contact else 0.0)
        return {
            "cost": cost,
            "end_distance": result.f2,
            "clearance": clearance,
            "contact": float(contact),
            "f1": result.f1,
            "f2": result.f2,
        }

    def evaluate(self, policy: PolicyLike, *, seed: int = 0) -> dict[str, float]:
        """The metrics of one deterministic rollout of ``policy`` (``seed`` is unused).

        Raises:
            RolloutAbortedError: with ``contact="abort"``, if the hand entered the obstacle.
        """
        metrics = self.metrics_of(self.rollout(policy))
        if self.contact == "abort" and metrics["contact"]:
            raise RolloutAbortedError(
                f"contact: the hand entered the obstacle ({-metrics['clearance'] * 1000:.1f} mm "
                "deep); the rollout was stopped"
            )
        return metrics

    @staticmethod
    def succeeded(metrics: dict[str, float]) -> bool:
        """No contact, and the hand ends within ``SUCCESS_DISTANCE`` of the new target."""
        return metrics["contact"] == 0.0 and metrics["end_distance"] < SUCCESS_DISTANCE


def adaptation_task_named(name: str) -> AdaptationTask:
    """The adaptation task ``name`` of :data:`ADAPTATION_TASKS` (built once per process)."""
    task = adaptation_task()
    if name == "A1":
        return task
    if name == "A1F":
        return _aborting(task)
    raise ValueError(f"no adaptation task {name!r}; choose from {', '.join(ADAPTATION_TASKS)}")


@functools.lru_cache(maxsize=8)
def _aborting(task: AdaptationTask) -> AdaptationTask:
    return dataclasses.replace(
        task,
        name=f"{task.name}F",
        description=task.description.removesuffix(".") + "; contact stops the rollout (failed).",
        contact="abort",
    )


@functools.lru_cache(maxsize=8)  # building it fits a GMM by EM: a second or two
def adaptation_task(
    *,
    seed: int = 0,
    n_demonstrations: int = 8,
    n_components: int = 4,
    target_shift: Pair = (0.05, -0.04),
    obstacle_time: float = 1.0,
    obstacle_radius: float = 0.05,
) -> AdaptationTask:
    """The adaptation task A1 (deterministic given its arguments).

    Args:
        seed: the demonstrations' seed (and EM's).
        n_demonstrations: how many demonstrations the policy is fitted to.
        n_components: ``K`` of the fitted policy.
        target_shift: how far the target moved from the demonstrated one (metres).
        obstacle_time: the obstacle is centred where the demonstration policy's rollout has
            its hand at this time (seconds), so the demonstrated path crosses it.
        obstacle_radius: the disc's radius (metres).
    """
    base = default_task()
    rollout_config = base.config.rollout
    demonstrations = simulate_demonstrations(rollout_config, n_demonstrations, seed=seed)
    demonstration = fit_policy(demonstrations, n_components, seed=seed).policy
    demonstrated = base.rollout(demonstration)
    step = int(np.argmin(np.abs(demonstrated.t - obstacle_time)))
    hand = demonstrated.hand[step]
    obstacle = Obstacle((float(hand[0]), float(hand[1])), obstacle_radius)
    x_hat = rollout_config.target
    target = (x_hat[0] + target_shift[0], x_hat[1] + target_shift[1])
    moved = dataclasses.replace(rollout_config, target=target)
    reaching_task = ReachingTask(dataclasses.replace(base.config, rollout=moved))
    return AdaptationTask(
        name="A1",
        description=(
            f"Adapt the {n_components}-component policy of {n_demonstrations} demonstrated "
            f"reaches to a target moved by ({target_shift[0]:+.2f}, {target_shift[1]:+.2f}) m, "
            f"around a {obstacle_radius * 100:.0f} cm obstacle on the demonstrated path."
        ),
        demonstrations=demonstrations,
        demonstration=demonstration,
        obstacle=obstacle,
        reaching_task=reaching_task,
        # Times stay; means move by up to 6 cm plus one of their own stds; stds and
        # correlations stay the demonstration's; weights within e^±0.5 of its ratios.
        around={
            "mean_radius": [0.0, 0.06, 0.06],
            "mean_radius_stds": 1.0,
            "fixed_mean_dims": [0],
            "std_factor": 1.0,
            "weight_logit_radius": 0.5,
            "correlation_radius": 0.0,
            "gmr": base.config.gmr(),
        },
    )

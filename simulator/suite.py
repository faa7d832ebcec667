"""A suite of named tasks on the simulated arm, each a study-ready objective (issue 11, §4).

Every task is a policy space (a :class:`gmmbo.client.schema.SpaceSpec` that declares its GMR
execution: time, dimension 0, is the input; the outputs are x and y) and an objective
computed from rollouts of the arm::

    from gmmbo.simulator.suite import SUITE, suite_task
    task = suite_task("T1")
    space = task.space()                           # fresh SpaceSpec, gmr declared
    policy = task.sample_policy(np.random.default_rng(0))
    metrics = task.evaluate(policy, seed=0)        # {"cost": ..., "f1": ..., "f2": ...}
    metrics[task.metric], task.goal                # what a study optimises, and which way

===========  ===  ==========  ========  ============================================
name         K    covariance  weights   objective
===========  ===  ==========  ========  ============================================
``T0-f1``    4    diagonal    equal     maximize f1 = min_t det(J^T J) (default task)
``T0-f2``    4    diagonal    equal     minimize f2 = ||x_T - x_hat|| (default task)
``T1``       4    diagonal    equal     via point at t = 1.0 s between components 2 and 3,
                                        then the end point
``T2``       6    diagonal    equal     free component times in [0.1, 1.9] s, one shared
                                        box: two via points in order, then the end point
``T3``       4    full        learned   a via point beyond every mean box, reachable only
                                        along a correlated component's slope
``T4``       4    diagonal    equal     mean f2 of 5 stochastic rollouts (default task)
``T5``       12   diagonal    equal     mean squared distance to a figure eight over 3 s
===========  ===  ==========  ========  ============================================

A via-point cost is ``sum_i ||x(t_i) - v_i|| + ||x(T) - x_hat||`` in metres, with ``x(t)``
the simulated hand **exactly at** the recorded step of ``t_i`` (the via times are multiples of
the 0.01 s control step): the timing of the hand-over is part of the task, and the servo's
lag (often 0.1-0.2 m during a hand-over) has to be planned for by the policy.

``python -m gmmbo.simulator.suite --measure`` measures every task (centre policy, 200 random
policies, a CMA-ES run, per-component sensitivities); ``--pictures DIR`` draws them. The
numbers and pictures are in docs/simulator.md, "Task suite".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from gmmbo.client.schema import GMMPolicy, Goal, SpaceSpec
from gmmbo.simulator.errors import InvalidConfigError, RolloutAbortedError
from gmmbo.simulator.kinematics import FloatArray, Pair
from gmmbo.simulator.policy import PolicyLike, parse_policy
from gmmbo.simulator.rollout import RolloutConfig, RolloutResult
from gmmbo.simulator.task import (
    DEFAULT_ARM,
    DEFAULT_BOXES,
    DEFAULT_CONTROLLER,
    DEFAULT_START_HAND,
    DEFAULT_TARGET,
    Box,
    ReachingTask,
    TaskConfig,
    default_task,
    start_pose_for,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: The names of the suite, in order.
SUITE: tuple[str, ...] = ("T0-f1", "T0-f2", "T1", "T2", "T3", "T4", "T5")
#: Variants whose rollouts can fail (``RolloutAbortedError``): not in the suite's
#: measurements, but named like its tasks (``suite_task``, ``gmmbo rollout --task``).
FAILING_TASKS: tuple[str, ...] = ("F1",)
#: F1's elbow limit (radians): a rollout whose elbow straightens to ``|q2|`` below it
#: aborts. About a third of random policies of the default space hit it (36 % of 150),
#: and 43 % of the best fifth by f2: the limit lies across good policies.
F1_MIN_ELBOW = 0.3


# --------------------------------------------------------------------------------------------
# Objectives: metrics from rollouts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ViaPoint:
    """The hand should be at ``point`` (metres) at ``time`` (seconds, a multiple of dt)."""

    time: float
    point: Pair


def _step_of(result: RolloutResult, t: float) -> int:
    """The index of the recorded step at time ``t`` (``result.t`` is ``0, dt, ..., T``)."""
    dt = float(result.t[1] - result.t[0])
    return min(max(round(t / dt), 0), result.t.size - 1)


@dataclass(frozen=True)
class DefaultCosts:
    """The default task's costs of one deterministic rollout: ``{"f1", "f2"}``."""

    def metrics(self, results: Sequence[RolloutResult]) -> dict[str, float]:
        (result,) = results
        return {"f1": result.f1, "f2": result.f2}


@dataclass(frozen=True)
class ViaPointCost:
    """``cost = sum_i ||x(t_i) - v_i|| + f2`` of one deterministic rollout (metres).

    Metrics: ``cost``; ``via_error`` (the sum over the via points) and ``via_<i>_error`` for
    each (1-based); ``end_error`` (= ``f2``); ``f1`` and ``f2``.
    """

    via_points: tuple[ViaPoint, ...]

    def metrics(self, results: Sequence[RolloutResult]) -> dict[str, float]:
        (result,) = results
        errors = [
            float(np.linalg.norm(result.hand[_step_of(result, via.time)] - np.asarray(via.point)))
            for via in self.via_points
        ]
        via_error = math.fsum(errors)
        out = {"cost": via_error + result.f2, "via_error": via_error}
        out.update({f"via_{i + 1}_error": e for i, e in enumerate(errors)})
        out.update(end_error=result.f2, f1=result.f1, f2=result.f2)
        return out


@dataclass(frozen=True)
class StochasticEndPoint:
    """``cost`` = the mean ``f2`` over stochastic rollouts (metres).

    Metrics: ``cost``; ``f2`` (the same mean), ``f2_std`` (population standard deviation over
    the rollouts), ``f2_max``; ``f1`` (the mean ``f1``).
    """

    def metrics(self, results: Sequence[RolloutResult]) -> dict[str, float]:
        f2 = np.array([r.f2 for r in results], dtype=np.float64)
        f1 = np.array([r.f1 for r in results], dtype=np.float64)
        mean = float(np.mean(f2))
        return {
            "cost": mean,
            "f2": mean,
            "f2_std": float(np.std(f2)),
            "f2_max": float(np.max(f2)),
            "f1": float(np.mean(f1)),
        }


@dataclass(frozen=True)
class FigureEight:
    """A figure eight traced once at a uniform parameter speed over ``horizon`` seconds.

    ``c(t) = centre + (a sin(2 pi t / T), b sin(4 pi t / T))``: it starts and ends at
    ``centre`` and crosses itself there at ``t = T / 2``.
    """

    centre: Pair
    half_width: float
    half_height: float
    horizon: float

    def points(self, t: npt.ArrayLike) -> FloatArray:
        """The curve at times ``t`` (an ``n`` array, seconds): an ``n x 2`` array."""
        s = np.asarray(t, dtype=np.float64) / self.horizon
        return np.stack(
            [
                self.centre[0] + self.half_width * np.sin(2 * np.pi * s),
                self.centre[1] + self.half_height * np.sin(4 * np.pi * s),
            ],
            axis=-1,
        )


@dataclass(frozen=True)
class CurveTracking:
    """``cost`` = the mean over the recorded steps of ``||x(t) - c(t)||^2`` (square metres).

    Metrics: ``cost``; ``curve_rms`` (its square root, metres), ``curve_max`` (the largest
    distance, metres); ``f1`` and ``f2``.
    """

    curve: FigureEight

    def metrics(self, results: Sequence[RolloutResult]) -> dict[str, float]:
        (result,) = results
        distance = np.linalg.norm(result.hand - self.curve.points(result.t), axis=1)
        mse = float(np.mean(distance**2))
        return {
            "cost": mse,
            "curve_rms": math.sqrt(mse),
            "curve_max": float(np.max(distance)),
            "f1": result.f1,
            "f2": result.f2,
        }


Objective = DefaultCosts | ViaPointCost | StochasticEndPoint | CurveTracking


@dataclass(frozen=True)
class ElbowLimit:
    """A joint limit that aborts a rollout: the elbow must stay bent, ``|q2| >= min_elbow``
    (radians) at every recorded step (a straight elbow is also the arm's singular pose)."""

    min_elbow: float

    def check(self, result: RolloutResult) -> None:
        """Raise ``RolloutAbortedError`` if ``result`` crossed the limit (at its first step)."""
        below = np.flatnonzero(np.abs(result.q[:, 1]) < self.min_elbow)
        if below.size:
            step = int(below[0])
            raise RolloutAbortedError(
                f"the elbow reached its joint limit at t = {float(result.t[step]):.2f} s "
                f"(|q2| = {abs(float(result.q[step, 1])):.3f} rad < {self.min_elbow} rad): "
                "rollout aborted"
            )


def rollout_seeds(seed: int, n: int) -> list[int]:
    """``n`` noise seeds derived deterministically from an evaluation seed (any int)."""
    state = np.random.SeedSequence(seed % 2**64).generate_state(n, dtype=np.uint32)
    return [int(s) for s in state]


# --------------------------------------------------------------------------------------------
# The task
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SuiteTask:
    """One named task: a policy space and an objective, ready for a study.

    Attributes:
        name: the suite name (``"T1"``, ...).
        description: one sentence on what the task asks for.
        metric: the metric a study optimises (a key of :meth:`evaluate`'s result).
        goal: ``"minimize"`` or ``"maximize"``.
        reaching_task: the arm, the rollout and the space (for rollouts and pictures).
        objective: how the metrics come from rollouts.
        matters: what the metric depends on (for the docs' table).
        n_rollouts: rollouts per evaluation.
        stochastic: whether the rollouts draw their reference from the GMR conditional
            (their seeds derive from the evaluation seed, see :func:`rollout_seeds`).
        limit: a joint limit that aborts rollouts (``RolloutAbortedError``), or ``None``.
    """

    name: str
    description: str
    metric: str
    goal: Goal
    reaching_task: ReachingTask
    objective: Objective
    matters: str
    n_rollouts: int = 1
    stochastic: bool = False
    limit: ElbowLimit | None = None

    @property
    def n_components(self) -> int:
        return self.reaching_task.config.n_components

    def space(self) -> SpaceSpec:
        """The policy space a study of this task is created with (a fresh copy, with gmr).

        Stochastic tasks declare ``reference: "sampled"``: their rollouts follow a reference
        drawn from the GMR conditional, so its spread matters as well as its mean."""
        spec = self.reaching_task.space()
        if self.stochastic and spec.gmr is not None:
            gmr = spec.gmr.model_copy(update={"reference": "sampled"})
            spec = spec.model_copy(update={"gmr": gmr})
        return spec

    def sample_policy(self, rng: np.random.Generator) -> GMMPolicy:
        """A random policy of the space: means uniform in their boxes, stds log-uniform."""
        return self.reaching_task.sample_policy(rng)

    def centre_policy(self) -> GMMPolicy:
        """The centre of the space (box centres, geometric-mean stds, equal weights)."""
        return self.reaching_task.example_policy()

    def rollouts(self, policy: PolicyLike, *, seed: int = 0) -> list[RolloutResult]:
        """The ``n_rollouts`` rollouts of one evaluation (deterministic ones ignore ``seed``)."""
        policy = parse_policy(policy)
        task = self.reaching_task
        if not self.stochastic:
            results = [task.rollout(policy) for _ in range(self.n_rollouts)]
        else:
            results = [
                task.rollout(policy, seed=s, stochastic=True)
                for s in rollout_seeds(seed, self.n_rollouts)
            ]
        for result in results:
            if self.limit is not None:
                self.limit.check(result)
        return results

    def evaluate(self, policy: PolicyLike, *, seed: int = 0) -> dict[str, float]:
        """All metrics of one evaluation of ``policy``, ``task.metric`` among them.

        Deterministic given ``(policy, seed)``; ``seed`` only matters for stochastic tasks.

        Raises:
            InvalidPolicyError: for a malformed policy (not for any policy of the space).
            SimulationError: if the physics diverged (a failed rollout).
            RolloutAbortedError: if the task's ``limit`` stopped a rollout (a failed trial).
        """
        return self.objective.metrics(self.rollouts(policy, seed=seed))

    def replace_config(self, **changes: Any) -> SuiteTask:
        """The same task with fields of its :class:`TaskConfig` replaced (for ablations)."""
        config = dataclasses.replace(self.reaching_task.config, **changes)
        return dataclasses.replace(self, reaching_task=ReachingTask(config))


# --------------------------------------------------------------------------------------------
# The suite's tasks
# --------------------------------------------------------------------------------------------


def _rollout_config(start_hand: Pair, target: Pair, horizon: float = 2.0) -> RolloutConfig:
    return RolloutConfig(
        start=start_pose_for(start_hand, DEFAULT_ARM),
        target=target,
        horizon=horizon,
        policy_space="task",
        arm=DEFAULT_ARM,
        controller=DEFAULT_CONTROLLER,
    )


#: T1: components 2 and 3 sit right of and above the via point, which lies outside both
#: boxes: the hand reaches it only while it hands over from one to the other.
T1_BOXES: tuple[Box, ...] = (
    DEFAULT_BOXES[0],
    ((0.55, 0.85), (-0.20, 0.10)),  # 2: right
    ((0.10, 0.40), (0.45, 0.75)),  # 3: upper left of the via point
    DEFAULT_BOXES[3],
)
T1_VIA = ViaPoint(time=1.0, point=(0.45, 0.30))  # halfway between t = 0.75 and 1.25 s

#: T2: one shared box, free times; two via points to pass in order, then x_hat.
T2_N_COMPONENTS = 6
T2_BOX: Box = ((-0.30, 0.90), (-0.50, 0.75))
T2_TIME_BOUNDS: Pair = (0.1, 1.9)
T2_VIAS = (ViaPoint(time=0.7, point=(0.70, -0.05)), ViaPoint(time=1.3, point=(0.30, 0.50)))

#: T3: component 2's box ends at x = 0.75, y = 0.10 and every other box is further in, so
#: the via point (0.82, 0.14) at t = 0.95 s (0.2 s after component 2) lies outside the
#: convex hull of all mean boxes: a blend of means cannot reach it, component 2's t-x and
#: t-y correlations (its slope) can.
T3_BOXES: tuple[Box, ...] = (
    DEFAULT_BOXES[0],
    ((0.55, 0.75), (-0.10, 0.10)),
    DEFAULT_BOXES[2],
    DEFAULT_BOXES[3],
)
T3_VIA = ViaPoint(time=0.95, point=(0.82, 0.14))

#: T5: a figure eight over 3 s, 12 components at fixed times 0.25 s apart. Each box is
#: 0.30 m wide around the curve's point at the component's time moved by 6 cm in a
#: direction that turns by the golden angle from one component to the next, so the box
#: centres are off the curve (the centre policy is not the answer) and the curve stays inside
#: every box.
T5_N_COMPONENTS = 12
T5_CURVE = FigureEight(centre=(0.50, 0.10), half_width=0.22, half_height=0.15, horizon=3.0)
T5_BOX_HALF_WIDTH = 0.15
T5_BOX_OFFSET = 0.06
#: Time stds up to 0.35 s (the components are 0.25 s apart): the smooth blends a curve needs
#: lie inside the bounds (with an upper bound of 0.2 s the optimum sat on it).
T5_TIME_STD_BOUNDS: Pair = (0.05, 0.35)


def _t5_boxes() -> tuple[Box, ...]:
    K, T = T5_N_COMPONENTS, T5_CURVE.horizon
    golden = math.pi * (3.0 - math.sqrt(5.0))
    boxes = []
    for k in range(K):
        x, y = T5_CURVE.points((k + 0.5) * T / K)
        cx = float(x) + T5_BOX_OFFSET * math.cos(golden * k)
        cy = float(y) + T5_BOX_OFFSET * math.sin(golden * k)
        w = T5_BOX_HALF_WIDTH
        boxes.append(((round(cx - w, 4), round(cx + w, 4)), (round(cy - w, 4), round(cy + w, 4))))
    return tuple(boxes)


def _t0(metric: str) -> SuiteTask:
    maximize = metric == "f1"
    return SuiteTask(
        name=f"T0-{metric}",
        description=(
            "The default task (control): "
            + (
                "maximize f1 = min_t det(J^T J), how far the arm stays from singular."
                if maximize
                else "minimize f2 = ||x_T - x_hat||, the distance from x_hat at the end."
            )
        ),
        metric=metric,
        goal="maximize" if maximize else "minimize",
        reaching_task=default_task(),
        objective=DefaultCosts(),
        matters=(
            "component 2's x (how far out it reaches)"
            if maximize
            else "component 4's mean (x_hat is in its box)"
        ),
    )


def _t1() -> SuiteTask:
    config = TaskConfig(rollout=_rollout_config(DEFAULT_START_HAND, DEFAULT_TARGET), boxes=T1_BOXES)
    return SuiteTask(
        name="T1",
        description=(
            "Pass the via point (0.45, 0.30) at t = 1.0 s, halfway between components 2 and "
            "3 and outside both their boxes, then end at x_hat."
        ),
        metric="cost",
        goal="minimize",
        reaching_task=ReachingTask(config),
        objective=ViaPointCost((T1_VIA,)),
        matters="components 2 and 3 together (means and time stds: the hand-over), and 4",
    )


def _t2() -> SuiteTask:
    K = T2_N_COMPONENTS
    config = TaskConfig(
        rollout=_rollout_config(DEFAULT_START_HAND, DEFAULT_TARGET),
        boxes=(T2_BOX,) * K,
        time_bounds=(T2_TIME_BOUNDS,) * K,
    )
    return SuiteTask(
        name="T2",
        description=(
            "Six components with free times in [0.1, 1.9] s and one shared box: pass "
            "(0.70, -0.05) at t = 0.7 s and (0.30, 0.50) at t = 1.3 s, then end at x_hat."
        ),
        metric="cost",
        goal="minimize",
        reaching_task=ReachingTask(config),
        objective=ViaPointCost(T2_VIAS),
        matters="whichever components are active at 0.7 s, 1.3 s and 2 s (order in time)",
    )


def _t3() -> SuiteTask:
    config = TaskConfig(
        rollout=_rollout_config(DEFAULT_START_HAND, DEFAULT_TARGET),
        boxes=T3_BOXES,
        covariance="full",
        weights="learned",
    )
    return SuiteTask(
        name="T3",
        description=(
            "Full covariances and learned weights: pass (0.82, 0.14) at t = 0.95 s, beyond "
            "every mean box, along component 2's slope, then end at x_hat."
        ),
        metric="cost",
        goal="minimize",
        reaching_task=ReachingTask(config),
        objective=ViaPointCost((T3_VIA,)),
        matters="component 2's t-x, t-y correlations, time std and weight; component 4",
    )


def _t4() -> SuiteTask:
    return SuiteTask(
        name="T4",
        description=(
            "The default task with stochastic rollouts: the mean f2 of 5 rollouts whose "
            "references are drawn from the GMR conditional (seeded from the evaluation seed)."
        ),
        metric="cost",
        goal="minimize",
        reaching_task=default_task(),
        objective=StochasticEndPoint(),
        matters="component 4's mean and its x, y stds (the noise at the end)",
        n_rollouts=5,
        stochastic=True,
    )


def _t5() -> SuiteTask:
    start = (float(T5_CURVE.centre[0]), float(T5_CURVE.centre[1]))
    config = TaskConfig(
        rollout=_rollout_config(start, start, horizon=T5_CURVE.horizon),
        boxes=_t5_boxes(),
        time_std_bounds=T5_TIME_STD_BOUNDS,
    )
    return SuiteTask(
        name="T5",
        description=(
            "Twelve components over 3 s: follow a figure eight (centre (0.50, 0.10), "
            "0.44 x 0.30 m) at uniform speed; cost = mean squared distance to it."
        ),
        metric="cost",
        goal="minimize",
        reaching_task=ReachingTask(config),
        objective=CurveTracking(T5_CURVE),
        matters="every component, each most around its own time",
    )


def _f1() -> SuiteTask:
    return SuiteTask(
        name="F1",
        description=(
            "T0-f2 with an elbow joint limit: a rollout whose elbow straightens to "
            f"|q2| < {F1_MIN_ELBOW} rad is aborted (a failed trial, no metrics)."
        ),
        metric="f2",
        goal="minimize",
        reaching_task=default_task(),
        objective=DefaultCosts(),
        matters="component 4's mean, and every component's reach (the elbow limit)",
        limit=ElbowLimit(F1_MIN_ELBOW),
    )


_BUILDERS: dict[str, Callable[[], SuiteTask]] = {
    "T0-f1": lambda: _t0("f1"),
    "T0-f2": lambda: _t0("f2"),
    "T1": _t1,
    "T2": _t2,
    "T3": _t3,
    "T4": _t4,
    "T5": _t5,
}
assert tuple(_BUILDERS) == SUITE
_BUILDERS["F1"] = _f1
assert tuple(_BUILDERS) == SUITE + FAILING_TASKS


def suite_task(name: str) -> SuiteTask:
    """The task called ``name`` (one of :data:`SUITE` or :data:`FAILING_TASKS`), freshly
    built.

    Raises:
        InvalidConfigError: for an unknown name (the message lists the names).
    """
    builder = _BUILDERS.get(name)
    if builder is None:
        names = ", ".join(SUITE + FAILING_TASKS)
        raise InvalidConfigError(f"unknown task {name!r}; the tasks are {names}")
    return builder()


# --------------------------------------------------------------------------------------------
# Measurements
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskMeasurement:
    """How one task's metric is distributed over its space.

    Attributes:
        name, metric, goal: the task's.
        centre: the metric of the centre policy.
        random: an ``n`` array, the metric of ``n`` random policies (seed 0).
        step_change: an ``n`` array, ``|metric(u + step) - metric(u)|`` at each random
            policy's cube point ``u`` for a random step of RMS length 0.05 per coordinate.
        optimised: the best metric a CMA-ES run found (``None`` if not run).
        optimised_u: its cube point (``P`` array) or ``None``.
        optimised_evaluations: the evaluations the run used.
        extra: further numbers (``optimised_other_seeds``: a stochastic task's optimised
            policy evaluated on seeds 1-20, the run having seen seed 0 only).
        total_effects: a ``K`` array of pick-freeze total-effect indices of the metric per
            component (see :mod:`gmmbo.simulator.sensitivity`), or ``None``.
        seconds: wall time of the measurement.
    """

    name: str
    metric: str
    goal: Goal
    centre: float
    random: FloatArray
    step_change: FloatArray
    optimised: float | None = None
    optimised_u: FloatArray | None = None
    optimised_evaluations: int = 0
    total_effects: FloatArray | None = None
    seconds: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def best_random(self) -> float:
        return float(np.max(self.random) if self.goal == "maximize" else np.min(self.random))

    @property
    def flat_fraction(self) -> float:
        """Share of random policies where the step changed the metric by < 1e-6 of its std."""
        scale = float(np.std(self.random))
        return float(np.mean(self.step_change <= 1e-6 * scale))

    def summary(self) -> dict[str, Any]:
        """A JSON-ready dict of the numbers."""
        r = self.random
        body: dict[str, Any] = {
            "name": self.name,
            "metric": self.metric,
            "goal": self.goal,
            "centre": self.centre,
            "best_random": self.best_random,
            "random_p10": float(np.percentile(r, 10)),
            "random_median": float(np.median(r)),
            "random_p90": float(np.percentile(r, 90)),
            "random_std": float(np.std(r)),
            "n_random": int(r.size),
            "step_change_median_over_std": float(np.median(self.step_change) / np.std(r)),
            "flat_fraction": self.flat_fraction,
            "optimised": self.optimised,
            "optimised_evaluations": self.optimised_evaluations,
            "seconds": self.seconds,
        }
        if self.optimised_u is not None:
            body["optimised_u"] = self.optimised_u.tolist()
        if self.total_effects is not None:
            body["total_effects"] = self.total_effects.tolist()
        body.update(self.extra)
        return body


def _cube_metric(task: SuiteTask, seed: int) -> Callable[[FloatArray], float]:
    sampler = task.reaching_task.sampler

    def metric(u: FloatArray) -> float:
        policy = sampler.decode(np.clip(u, 0.0, 1.0))
        return task.evaluate(policy, seed=seed)[task.metric]

    return metric


def optimise(
    task: SuiteTask, budget: int = 3000, *, seed: int = 0
) -> tuple[float, FloatArray, int]:
    """A CMA-ES run on the space's unit cube from the centre (``sigma0 = 0.25``).

    Needs the ``cma`` package (the ``dev`` extra). Evaluations use ``evaluate(seed=0)``.

    Returns:
        ``(best metric, its P cube point, evaluations used)``.
    """
    import cma  # type: ignore[import-untyped]

    f = _cube_metric(task, 0)
    sign = -1.0 if task.goal == "maximize" else 1.0
    P = task.reaching_task.sampler.n_params
    options = {"bounds": [0.0, 1.0], "seed": seed + 1, "maxfevals": budget, "verbose": -9}
    es = cma.CMAEvolutionStrategy(np.full(P, 0.5), 0.25, options)
    best, best_u, used = math.inf, np.full(P, 0.5), 0
    while not es.stop():
        points = [np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0) for x in es.ask()]
        values = [sign * f(u) for u in points]
        used += len(points)
        es.tell(points, values)
        i = int(np.argmin(values))
        if values[i] < best:
            best, best_u = values[i], points[i]
    return sign * best, best_u, used


def measure(
    task: SuiteTask,
    *,
    n_random: int = 200,
    budget: int = 3000,
    n_sensitivity: int = 64,
    seed: int = 0,
) -> TaskMeasurement:
    """Measure ``task``: centre, ``n_random`` random policies, a step from each, CMA-ES.

    Args:
        task: the task.
        n_random: random policies (the step test uses the same number of extra evaluations).
        budget: CMA-ES evaluations (0: no run).
        n_sensitivity: base sample size of the pick-freeze total effects (0: none).
        seed: the seed of the random policies, steps and sensitivity samples.
    """
    from gmmbo.simulator.sensitivity import pick_freeze

    start = time.perf_counter()
    sampler = task.reaching_task.sampler
    f = _cube_metric(task, 0)
    rng = np.random.default_rng(seed)
    points = rng.random((n_random, sampler.n_params))
    random = np.array([f(u) for u in points], dtype=np.float64)
    steps = rng.standard_normal(points.shape) * 0.05
    step_change = np.array(
        [
            abs(f(np.clip(u + du, 0.0, 1.0)) - value)
            for u, du, value in zip(points, steps, random, strict=True)
        ]
    )
    centre = task.evaluate(task.centre_policy())[task.metric]
    optimised: float | None = None
    optimised_u: FloatArray | None = None
    used = 0
    extra: dict[str, float] = {}
    if budget > 0:
        optimised, optimised_u, used = optimise(task, budget, seed=seed)
        if task.stochastic:  # the run saw seed 0 only: the same policy on 20 other seeds
            best = sampler.decode(optimised_u)
            others = [task.evaluate(best, seed=s)[task.metric] for s in range(1, 21)]
            extra["optimised_other_seeds"] = float(np.mean(others))
    total: FloatArray | None = None
    if n_sensitivity > 0:
        sens = pick_freeze(
            lambda u: np.array([f(u)]),
            sampler.n_params,
            sampler.component_slices(),
            n_sensitivity,
            np.random.default_rng(seed + 1),
            n_bootstrap=1,
        )
        total = sens.total[:, 0]
    return TaskMeasurement(
        name=task.name,
        metric=task.metric,
        goal=task.goal,
        centre=centre,
        random=random,
        step_change=step_change,
        optimised=optimised,
        optimised_u=optimised_u,
        optimised_evaluations=used,
        total_effects=total,
        seconds=time.perf_counter() - start,
        extra=extra,
    )


def _g(value: float | None) -> str:
    if value is None:
        return "–"
    if value == 0.0:
        return "0"
    return f"{value:.3g}" if 1e-3 <= abs(value) < 1e4 else f"{value:.2e}"


def format_measurements(measurements: Sequence[TaskMeasurement]) -> str:
    """A Markdown table of :func:`measure`'s numbers, one row per task."""
    head = (
        "| task | metric | centre | best of {n} random | random p10 / median / p90 | "
        "random std | step change / std (median) | flat | CMA-ES ({b} evals) | "
        "largest total effects |"
    )
    n = measurements[0].random.size if measurements else 0
    b = measurements[0].optimised_evaluations if measurements else 0
    lines = [head.format(n=n, b=b), "|---" * 10 + "|"]
    for m in measurements:
        s = m.summary()
        effects = "–"
        if m.total_effects is not None:
            order = np.argsort(-m.total_effects)[:3]
            effects = ", ".join(f"{k + 1}: {m.total_effects[k]:.2f}" for k in order)
        lines.append(
            f"| {m.name} | {'max' if m.goal == 'maximize' else 'min'} {m.metric} | "
            f"{_g(m.centre)} | {_g(m.best_random)} | {_g(s['random_p10'])} / "
            f"{_g(s['random_median'])} / {_g(s['random_p90'])} | {_g(s['random_std'])} | "
            f"{s['step_change_median_over_std']:.2f} | {m.flat_fraction:.0%} | "
            f"{_g(m.optimised)} | {effects} |"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------


def draw_objective(ax: Axes, task: SuiteTask) -> None:
    """Draw the task's via points (with their times) or its curve on the scene's axes."""
    objective = task.objective
    if isinstance(objective, ViaPointCost):
        for i, via in enumerate(objective.via_points):
            label = "via points" if i == 0 else None
            ax.plot(*via.point, "D", color="gold", mec="k", ms=9, zorder=8, label=label)
            ax.annotate(
                f"t = {via.time:g} s",
                via.point,
                xytext=(7, 5),
                textcoords="offset points",
                fontsize=8,
                zorder=8,
            )
    elif isinstance(objective, CurveTracking):
        curve = objective.curve
        points = curve.points(np.linspace(0.0, curve.horizon, 301))
        style = {"color": "gold", "lw": 3.0, "alpha": 0.8, "zorder": 1}
        ax.plot(points[:, 0], points[:, 1], "-", label="target curve", **style)  # type: ignore[arg-type]


def _error_over_time(task: SuiteTask, result: RolloutResult) -> list[tuple[str, FloatArray]]:
    """The task's distances over time (label, ``n + 1`` array) for the profile panel."""
    objective = task.objective
    target = np.asarray(task.reaching_task.config.rollout.target)
    end = ("distance to x_hat", np.linalg.norm(result.hand - target, axis=1))
    if isinstance(objective, ViaPointCost):
        return [
            (
                f"distance to via point {i + 1}",
                np.linalg.norm(result.hand - np.asarray(via.point), axis=1),
            )
            for i, via in enumerate(objective.via_points)
        ] + [end]
    if isinstance(objective, CurveTracking):
        points = objective.curve.points(result.t)
        return [("distance to c(t)", np.linalg.norm(result.hand - points, axis=1))]
    if task.metric == "f1":
        return [("det(J^T J)", result.manipulability)]
    return [end]


def _zoom_to_task(ax: Axes, task: SuiteTask, space: SpaceSpec, margin: float = 0.12) -> None:
    """Limit the axes to the base, the start, the mean boxes, the target and the objective's
    points, with a margin (metres), at equal aspect."""
    config = task.reaching_task.config.rollout
    boxes = np.array(space.mean_bounds_per_component(), dtype=np.float64)[:, 1:3, :]  # K x 2 x 2
    points = [
        np.asarray(config.arm.base, dtype=np.float64)[None],
        np.asarray(config.target, dtype=np.float64)[None],
        boxes[:, :, 0],
        boxes[:, :, 1],
    ]
    objective = task.objective
    if isinstance(objective, ViaPointCost):
        points.append(np.array([via.point for via in objective.via_points], dtype=np.float64))
    if isinstance(objective, CurveTracking):
        points.append(objective.curve.points(np.linspace(0.0, objective.curve.horizon, 101)))
    every = np.concatenate(points)
    low, high = every.min(axis=0) - margin, every.max(axis=0) + margin
    ax.set_xlim(float(low[0]), float(high[0]))
    ax.set_ylim(float(low[1]), float(high[1]))
    ax.set_aspect("equal")


def draw_task(
    task: SuiteTask,
    result: RolloutResult,
    policy: PolicyLike,
    path: str | Path | None = None,
    *,
    others: Sequence[RolloutResult] = (),
    title: str | None = None,
    dpi: int = 100,
) -> Figure:
    """The scene (components, boxes, rollouts, via points / curve) and the task's distances
    over time (the highlighted rollout in black, ``others`` in gray); saved as a PNG if a
    ``path`` is given."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from gmmbo.simulator.picture import component_colour, draw_scene

    fig = Figure(figsize=(10.0, 5.2), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, 2, width_ratios=(1.3, 1.0))
    ax = fig.add_subplot(grid[0, 0])
    config = task.reaching_task.config.rollout
    space = task.space()
    draw_scene(ax, result, policy, config, others=others, space=space)
    draw_objective(ax, task)
    _zoom_to_task(ax, task, space)
    ax.set_title(title or task.name, fontsize=10)
    handles, labels = ax.get_legend_handles_labels()
    keep = [i for i, lab in enumerate(labels) if not lab.startswith("component")]
    if task.n_components <= 6:
        keep = list(range(len(labels)))
    ax.legend(
        [handles[i] for i in keep],
        [labels[i] for i in keep],
        loc="lower left",
        fontsize=7,
        framealpha=0.85,
    )
    profile = fig.add_subplot(grid[0, 1])
    styles = ("-", "--", ":", "-.")
    for j, (label, values) in enumerate(_error_over_time(task, result)):
        profile.plot(result.t, values, styles[j % len(styles)], color="k", lw=1.6, label=label)
        if j == 0:  # the gray rollouts: the first distance only, to keep the panel readable
            for other in others:
                other_values = _error_over_time(task, other)[0][1]
                profile.plot(other.t, other_values, "-", color="0.6", lw=0.7, alpha=0.6)
    mixture_times = np.array(parse_policy(policy).means)[:, 0]
    for k, t in enumerate(mixture_times):
        profile.axvline(t, color=component_colour(k), lw=1.0, alpha=0.7)
    if isinstance(task.objective, ViaPointCost):
        for via in task.objective.via_points:
            profile.axvline(via.time, color="goldenrod", lw=2.0, ls="--", alpha=0.9)
    profile.set_xlabel("t [s]")
    profile.set_ylabel("det(J^T J)" if task.metric == "f1" else "distance [m]")
    profile.grid(True, lw=0.3, alpha=0.5)
    profile.legend(fontsize=7, loc="upper right")
    profile.set_title(task.description, fontsize=8, wrap=True)
    if path is not None:
        save_small_png(fig, path)
    return fig


def save_small_png(fig: Figure, path: str | Path, colours: int = 192) -> None:
    """Save ``fig`` as a palette PNG of at most ``colours`` colours (a few times smaller than
    matplotlib's RGBA output, and the figures are line art)."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    buffer.seek(0)
    with Image.open(buffer) as image:
        small = image.convert("RGB").quantize(colors=colours, method=Image.Quantize.FASTOCTREE)
        small.save(path, format="PNG", optimize=True)


def draw_pictures(directory: str | Path, n_random: int = 12) -> list[Path]:
    """Write ``suite_<name>.png`` for every task into ``directory``: the centre policy, its
    rollout, and ``n_random`` random policies' rollouts (T4: the 5 stochastic rollouts of the
    centre policy's evaluation) in gray."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name in SUITE:
        task = suite_task(name)
        centre = task.centre_policy()
        result = task.reaching_task.rollout(centre)
        value = task.evaluate(centre)[task.metric]
        if task.stochastic:
            others = task.rollouts(centre, seed=0)
            what = f"{len(others)} stochastic rollouts"
        else:
            rng = np.random.default_rng(0)
            others = [task.reaching_task.rollout(task.sample_policy(rng)) for _ in range(n_random)]
            what = f"{n_random} random policies"
        title = f"{name}: the centre policy (black; {task.metric} = {value:.4g}), {what} (gray)"
        path = out / f"suite_{name.lower()}.png"
        draw_task(task, result, centre, path, others=others, title=title)
        written.append(path)
    return written


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m gmmbo.simulator.suite``: list, measure or draw the suite's tasks."""
    parser = argparse.ArgumentParser(
        prog="python -m gmmbo.simulator.suite",
        description="The named task suite: list the tasks, measure them, draw them.",
    )
    parser.add_argument("--pictures", metavar="DIR", help="write suite_<name>.png into DIR")
    parser.add_argument("--measure", action="store_true", help="measure every task")
    parser.add_argument("--tasks", nargs="+", default=list(SUITE), help="tasks to measure")
    parser.add_argument("--n", type=int, default=200, help="random policies (default 200)")
    parser.add_argument(
        "--budget", type=int, default=3000, help="CMA-ES evaluations (0: none; needs cma)"
    )
    parser.add_argument(
        "--sensitivity", type=int, default=64, help="pick-freeze base sample size (0: none)"
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    args = parser.parse_args(argv)
    try:
        tasks = [suite_task(name) for name in args.tasks]
    except InvalidConfigError as exc:
        parser.error(str(exc))
    if args.pictures:
        for path in draw_pictures(args.pictures):
            print(f"wrote {path} ({path.stat().st_size // 1024} KiB)")
    if args.measure:
        results = []
        for task in tasks:
            m = measure(task, n_random=args.n, budget=args.budget, n_sensitivity=args.sensitivity)
            results.append(m)
            print(f"{task.name}: {m.seconds:.1f} s", file=sys.stderr, flush=True)
        if "T3" in args.tasks and args.budget > 0:
            diagonal = suite_task("T3").replace_config(covariance="diagonal")
            best, _, used = optimise(diagonal, args.budget)
            results[args.tasks.index("T3")].extra["optimised_diagonal"] = best
            print(f"T3 with diagonal covariances: CMA-ES best {best:.4g} ({used} evaluations)")
        if args.json:
            print(json.dumps([m.summary() for m in results], indent=2))
        else:
            print(format_measurements(results))
    if not (args.pictures or args.measure):
        for task in tasks:
            head = f"{task.name:6} {task.goal} {task.metric:5} K={task.n_components:<3}"
            print(f"{head} {task.description}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

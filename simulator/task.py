"""The default reaching task (the paper's Fig. 3) and its policy space.

A planar two-link arm (``l1 = l2 = 0.5 m``, base at the origin, horizontal plane) sweeps
counter-clockwise from the lower right to the top of its workspace, following a GMM policy
with ``K = 4`` components spaced evenly in time over a 2-second horizon. The space is built
so that the two costs depend on different components:

* **f1 (singularity)** depends on the arm's elbow angle only, ``det(J^T J) =
  (l1 l2 sin q2)^2``, i.e. on the hand's distance ``r`` from the base. Components 1, 3 and 4
  have boxes in the flat band around ``r = sqrt(l1^2 + l2^2) ≈ 0.71`` (``det(J^T J)`` at
  least 0.046, 0.055 and 0.058 there, the maximum is 0.0625). The box of component 2 reaches
  radially out from ``r = 0.80`` (0.058) to past the workspace boundary ``r = 1``, where
  the arm is stretched: its x-coordinate decides how close to singular the arm gets, and the
  minimum over time is almost always taken while component 2 is active.
* **f2 (end point)** is the distance of the final hand position from ``x_hat``. The last
  component sits 0.25 s before the end, so at ``t = T`` the regression returns its mean
  almost alone (component 3's responsibility is at most about 1 %); its box is wide
  tangentially (along the arc of comfortable ``r``) and contains ``x_hat``, so it decides
  ``f2`` without moving ``f1``.

The measured sensitivities (``python -m gmmbo.simulator.sensitivity``) are in docs/simulator.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gmmbo.client.schema import CovarianceKind, GMMPolicy, GMRGrid, GMRSpec, SpaceSpec, WeightsKind
from gmmbo.simulator.arm import ArmConfig
from gmmbo.simulator.control import ControllerConfig
from gmmbo.simulator.errors import InvalidConfigError
from gmmbo.simulator.kinematics import Pair, inverse_kinematics
from gmmbo.simulator.policy import PolicyLike
from gmmbo.simulator.rollout import PolicySpaceKind, RolloutConfig, RolloutResult, rollout
from gmmbo.simulator.sampling import SpaceSampler

Box = tuple[Pair, Pair]

#: The default arm and servo: 1 kg, 0.5 m links; PD gains for a ~25-35 rad/s joint bandwidth,
#: about critically damped (less overshoot at the hand-overs between components).
DEFAULT_ARM = ArmConfig(lengths=(0.5, 0.5), masses=(1.0, 1.0), elbow="up")
DEFAULT_CONTROLLER = ControllerConfig(
    kp=(300.0, 100.0), kd=(24.0, 6.0), torque_limits=(30.0, 15.0), dt=0.01, substeps=4
)  # the ControllerConfig defaults, spelled out
#: Hand position of the start pose (lower right, comfortable reach).
DEFAULT_START_HAND: Pair = (0.38, -0.52)
#: The reference point of f2, inside the last component's box.
DEFAULT_TARGET: Pair = (-0.1, 0.66)
#: (x, y) boxes of the components' means, in time order.
DEFAULT_BOXES: tuple[Box, ...] = (
    ((0.37, 0.53), (-0.48, -0.32)),  # 1: lower right, comfortable
    ((0.80, 1.08), (-0.10, 0.10)),  # 2: radial, from comfortable to beyond reach (singular)
    ((0.42, 0.58), (0.42, 0.58)),  # 3: upper right, comfortable
    ((-0.30, 0.22), (0.60, 0.72)),  # 4: tangential along the top arc, holds x_hat
)


def start_pose_for(hand: Pair, arm: ArmConfig) -> Pair:
    """The joint angles that put the hand at ``hand`` on the arm's elbow branch."""
    q, clamped = inverse_kinematics(
        [hand], arm.lengths, elbow=arm.elbow, joint_limits=arm.joint_limits, base=arm.base
    )
    if clamped[0]:
        raise InvalidConfigError(f"task: the start hand position {hand} is not reachable")
    return float(q[0, 0]), float(q[0, 1])


def _default_rollout() -> RolloutConfig:
    return RolloutConfig(
        start=start_pose_for(DEFAULT_START_HAND, DEFAULT_ARM),
        target=DEFAULT_TARGET,
        horizon=2.0,
        policy_space="task",
        arm=DEFAULT_ARM,
        controller=DEFAULT_CONTROLLER,
    )


@dataclass(frozen=True)
class TaskConfig:
    """A time-indexed reaching task: the rollout and the policy space a study searches.

    Attributes:
        rollout: the arm, servo, horizon, start pose, ``x_hat`` and policy kind.
        boxes: for each component, the ``((x_low, x_high), (y_low, y_high))`` box of its mean
            in the plane (``K`` boxes). For a joint-space task they are mapped to joint-angle
            boxes by inverse kinematics (see :meth:`ReachingTask.space`).
        time_std_bounds: bounds of the components' standard deviation in time (seconds).
        position_std_bounds: bounds of the standard deviation in x and y (metres) or, for a
            joint-space task, in q1 and q2 (radians).
        covariance: ``"diagonal"`` or ``"full"`` (see docs/simulator.md for the choice).
        weights: ``"equal"`` or ``"learned"``.
        time_bounds: for each component, the ``(low, high)`` bounds of its mean in time
            (seconds, ``K`` pairs), for a space in which the components' times are searched
            too; ``None`` (the default): each component's time is fixed at
            :meth:`component_times`.
        gmr_grid_points: how many evenly spaced times from 0 to the horizon the space's
            ``gmr`` declaration names as the query points of the regression.
    """

    rollout: RolloutConfig = field(default_factory=_default_rollout)
    boxes: tuple[Box, ...] = DEFAULT_BOXES
    time_std_bounds: Pair = (0.1, 0.2)
    position_std_bounds: Pair = (0.01, 0.08)
    covariance: CovarianceKind = "diagonal"
    weights: WeightsKind = "equal"
    time_bounds: tuple[Pair, ...] | None = None
    gmr_grid_points: int = 41

    def __post_init__(self) -> None:
        if not self.boxes:
            raise InvalidConfigError("task: at least one component box is needed")
        for k, box in enumerate(self.boxes):
            for low, high in box:
                if not low <= high:
                    raise InvalidConfigError(f"task: box {k} has low > high")
        if self.time_bounds is not None:
            if len(self.time_bounds) != len(self.boxes):
                raise InvalidConfigError(
                    f"task: {len(self.boxes)} components need {len(self.boxes)} time bounds, "
                    f"got {len(self.time_bounds)}"
                )
            for k, (low, high) in enumerate(self.time_bounds):
                if not 0.0 <= low <= high <= self.rollout.horizon:
                    raise InvalidConfigError(
                        f"task: time bounds {k} need 0 <= low <= high <= the horizon"
                    )
        if not 2 <= self.gmr_grid_points <= 512:
            raise InvalidConfigError("task: gmr_grid_points must be in 2..512")
        for low, high in (self.time_std_bounds, self.position_std_bounds):
            if not 0 < low <= high:
                raise InvalidConfigError("task: std bounds need 0 < low <= high")

    @property
    def n_components(self) -> int:
        return len(self.boxes)

    def component_times(self) -> list[float]:
        """Each component's time: the centres of ``K`` equal slices of the horizon."""
        K, T = self.n_components, self.rollout.horizon
        return [(k + 0.5) * T / K for k in range(K)]

    def component_time_bounds(self) -> list[Pair]:
        """Each component's ``(low, high)`` time bounds (``low == high``: a fixed time)."""
        if self.time_bounds is not None:
            return [(float(low), float(high)) for low, high in self.time_bounds]
        return [(t, t) for t in self.component_times()]

    def gmr(self) -> GMRSpec:
        """How the policies are executed: regression on time (dimension 0) at
        ``gmr_grid_points`` evenly spaced times over the horizon; the outputs are the other
        two dimensions ((x, y), or (q1, q2) for a joint-space task)."""
        grid = GMRGrid(low=0.0, high=self.rollout.horizon, n=self.gmr_grid_points)
        return GMRSpec(inputs=[0], grid=grid)


def _joint_box(box: Box, config: RolloutConfig, grid: int = 9) -> Box:
    """The joint-angle bounding box of the inverse kinematics over a grid on ``box``."""
    (x_low, x_high), (y_low, y_high) = box
    xs, ys = np.meshgrid(np.linspace(x_low, x_high, grid), np.linspace(y_low, y_high, grid))
    arm = config.arm
    q, _ = inverse_kinematics(
        np.c_[xs.ravel(), ys.ravel()],
        arm.lengths,
        elbow=arm.elbow,
        joint_limits=arm.joint_limits,
        base=arm.base,
        q1_near=config.start[0],
    )
    low, high = q.min(axis=0), q.max(axis=0)
    return (float(low[0]), float(high[0])), (float(low[1]), float(high[1]))


class ReachingTask:
    """The reaching task: its policy space, random policies, and rollouts.

    Args:
        config: the task; the default is the paper-style task of this module.
    """

    def __init__(self, config: TaskConfig | None = None) -> None:
        self.config = config or TaskConfig()
        self._space = self._build_space()
        self._sampler = SpaceSampler(self._space)

    @property
    def policy_space(self) -> PolicySpaceKind:
        return self.config.rollout.policy_space

    def _build_space(self) -> SpaceSpec:
        config = self.config
        boxes = config.boxes
        if self.policy_space == "joint":
            boxes = tuple(_joint_box(box, config.rollout) for box in boxes)
        mean_bounds = [
            [list(times), list(box[0]), list(box[1])]
            for times, box in zip(config.component_time_bounds(), boxes, strict=True)
        ]
        return SpaceSpec(
            n_components=config.n_components,
            n_dims=3,
            mean_bounds=mean_bounds,
            std_bounds=[list(config.time_std_bounds), *[list(config.position_std_bounds)] * 2],
            covariance=config.covariance,
            weights=config.weights,
            gmr=config.gmr(),
        )

    def space(self) -> SpaceSpec:
        """The policy space a study of this task is created with (a fresh copy)."""
        return self._space.model_copy(deep=True)

    @property
    def sampler(self) -> SpaceSampler:
        """The unit-cube parameterisation of :meth:`space` (for sensitivity analyses)."""
        return self._sampler

    def sample_policy(self, rng: np.random.Generator) -> GMMPolicy:
        """A random policy of the space: means uniform in their boxes, stds log-uniform."""
        return self._sampler.sample(rng)

    def example_policy(self) -> GMMPolicy:
        """The centre of the space: box centres, geometric-mean stds, equal weights."""
        return self._sampler.decode(np.full(self._sampler.n_params, 0.5))

    def rollout(
        self, policy: PolicyLike, *, seed: int | None = None, stochastic: bool = False
    ) -> RolloutResult:
        """Roll ``policy`` out (see :func:`gmmbo.simulator.rollout.rollout`)."""
        return rollout(policy, self.config.rollout, seed=seed, stochastic=stochastic)


def default_task() -> ReachingTask:
    """The default reaching task."""
    return ReachingTask()

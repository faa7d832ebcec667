"""One rollout: GMM policy -> reference trajectory -> simulated arm -> f1, f2 and diagnostics.

1. Gaussian mixture regression on time turns the policy (a GMM over ``(t, x, y)``, or
   ``(t, q1, q2)`` for a joint-space policy) into a reference at every servo step of the
   horizon (vectorised: one call for all steps).
2. Stochastic rollouts add temporally correlated noise drawn from the conditional
   distribution (see :func:`correlated_noise`); deterministic ones use the conditional mean.
3. A task-space reference goes through analytic inverse kinematics (one elbow branch,
   unreachable targets clamped onto the workspace); joint-space references are clipped to the
   joint limits. Reference velocities are finite differences of the joint reference.
4. The torque-limited PD servo drives the pymunk arm along it; the simulated joint angles are
   recorded at every control step.
5. The costs come from the simulated joint angles: ``f1 = min_t det(J_t^T J_t)`` (larger is
   farther from singular) and ``f2 = ||x_T - x_hat||`` (smaller is closer to the target).
"""

from __future__ import annotations

import dataclasses
import math
import secrets
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from gmmbo.simulator.arm import ArmConfig, PlanarArm
from gmmbo.simulator.control import ControllerConfig, track
from gmmbo.simulator.errors import InvalidConfigError, InvalidPolicyError
from gmmbo.simulator.gmr import condition
from gmmbo.simulator.kinematics import (
    FloatArray,
    Pair,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    manipulability,
)
from gmmbo.simulator.policy import MixtureArrays, PolicyLike, policy_arrays

PolicySpaceKind = Literal["task", "joint"]


@dataclass(frozen=True)
class RolloutConfig:
    """Everything a rollout needs besides the policy.

    Attributes:
        start: the start pose ``(q1, q2)``; the arm starts there at rest.
        target: the reference point ``x_hat`` of ``f2``.
        horizon: the rollout's duration ``T`` in seconds (a multiple of ``controller.dt``).
        policy_space: ``"task"`` for GMMs over ``(t, x, y)``, ``"joint"`` for ``(t, q1, q2)``.
        noise_timescale: the correlation time (seconds) of the noise of stochastic rollouts.
        arm: the arm.
        controller: the servo.
    """

    start: Pair
    target: Pair
    horizon: float = 2.0
    policy_space: PolicySpaceKind = "task"
    noise_timescale: float = 0.1
    arm: ArmConfig = field(default_factory=ArmConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    def __post_init__(self) -> None:
        n = self.horizon / self.controller.dt
        if not self.horizon > 0 or abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise InvalidConfigError("rollout: horizon must be a positive multiple of dt")
        if self.policy_space not in ("task", "joint"):
            raise InvalidConfigError("rollout: policy_space must be 'task' or 'joint'")
        if not self.noise_timescale > 0:
            raise InvalidConfigError("rollout: noise_timescale must be positive")
        (q1_low, q1_high), (q2_low, q2_high) = self.arm.joint_limits
        if not (q1_low <= self.start[0] <= q1_high and q2_low <= self.start[1] <= q2_high):
            raise InvalidConfigError("rollout: the start pose violates the joint limits")

    @property
    def n_steps(self) -> int:
        """Control steps in the horizon."""
        return round(self.horizon / self.controller.dt)


@dataclass(frozen=True)
class RolloutDiagnostics:
    """How the rollout went, besides the costs.

    Attributes:
        tracking_rms: root-mean-square distance (metres) between the simulated hand and the
            feasible reference hand position, over the control steps.
        tracking_max: the largest such distance.
        saturated_fraction: fraction of servo steps in which a joint torque was clipped.
        unreachable_fraction: fraction of reference samples outside the workspace or joint
            limits (clamped before tracking).
        f1_time: the time (seconds) at which ``det(J^T J)`` was smallest.
        final_hand_speed: hand speed (m/s) at the end of the horizon.
        constraint_error_max: largest distance (metres) between the physics' tip of link 2
            and the forward kinematics of the simulated joint angles (the joints' drift).
    """

    tracking_rms: float
    tracking_max: float
    saturated_fraction: float
    unreachable_fraction: float
    f1_time: float
    final_hand_speed: float
    constraint_error_max: float


@dataclass(frozen=True)
class RolloutResult:
    """The costs, diagnostics and recorded arrays of one rollout (``n`` control steps).

    Attributes:
        f1: ``min_t det(J_t^T J_t)`` of the simulated joint angles (larger is better).
        f2: ``||x_T - x_hat||_2`` of the simulated hand at the end (smaller is better).
        diagnostics: see :class:`RolloutDiagnostics`.
        t: an ``n + 1`` array of the recording times ``0, dt, ..., T``.
        q: an ``(n + 1) x 2`` array of simulated joint angles.
        qd: an ``(n + 1) x 2`` array of simulated joint velocities.
        hand: an ``(n + 1) x 2`` array of hand positions (forward kinematics of ``q``).
        q_reference: an ``(n + 1) x 2`` array of the (feasible) joint reference.
        hand_reference: an ``(n + 1) x 2`` array of the policy's reference before clamping
            (hand positions; for a joint-space policy, the forward kinematics of its output).
        torques: an ``n x 2`` array of the mean applied joint torques per control step.
        manipulability: an ``n + 1`` array of ``det(J^T J)`` along the rollout.
        target: ``x_hat``.
        stochastic: whether noise was drawn.
        seed: the seed of the noise (``None`` for deterministic rollouts).
    """

    f1: float
    f2: float
    diagnostics: RolloutDiagnostics
    t: FloatArray
    q: FloatArray
    qd: FloatArray
    hand: FloatArray
    q_reference: FloatArray
    hand_reference: FloatArray
    torques: FloatArray
    manipulability: FloatArray
    target: Pair
    stochastic: bool
    seed: int | None

    def to_json_dict(self, *, arrays: bool = False) -> dict[str, Any]:
        """A JSON-ready dict: ``f1``, ``f2``, ``diagnostics`` (and the arrays if asked)."""
        body: dict[str, Any] = {
            "f1": self.f1,
            "f2": self.f2,
            "diagnostics": dataclasses.asdict(self.diagnostics),
            "stochastic": self.stochastic,
            "seed": self.seed,
        }
        if arrays:
            for name in ("t", "q", "qd", "hand", "q_reference", "hand_reference", "torques"):
                body[name] = getattr(self, name).tolist()
            body["manipulability"] = self.manipulability.tolist()
        return body


def correlated_noise(
    n: int, dims: int, spacing: float, timescale: float, rng: np.random.Generator
) -> FloatArray:
    """Stationary Gaussian noise with unit variance and a smooth (Gaussian) correlation.

    White noise smoothed by a Gaussian kernel of standard deviation ``timescale``, scaled back
    to unit variance: the result has correlation ``exp(-dt^2 / (4 timescale^2))`` between
    samples ``dt`` apart, so a rollout's perturbation drifts smoothly instead of jittering.

    Args:
        n: the number of samples.
        dims: the number of independent channels.
        spacing: the time between samples (seconds).
        timescale: the kernel's standard deviation (seconds).
        rng: the random generator.

    Returns:
        An ``n x dims`` array.
    """
    width = max(timescale / spacing, 1e-9)
    half = math.ceil(4 * width)
    taps = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    taps /= np.sqrt(np.sum(taps**2))
    white = rng.standard_normal((n + 2 * half, dims))
    return np.stack([np.convolve(white[:, d], taps, mode="valid") for d in range(dims)], axis=1)


def reference_from_policy(
    mixture: MixtureArrays,
    times: FloatArray,
    *,
    stochastic: bool = False,
    rng: np.random.Generator | None = None,
    noise_timescale: float = 0.1,
) -> FloatArray:
    """The policy's output at ``times`` by Gaussian mixture regression on dimension 0.

    Args:
        mixture: a ``K``-component GMM over ``(t, a, b)``.
        times: an ``n`` array of times (evenly spaced when ``stochastic``).
        stochastic: draw around the conditional mean instead of returning it: the mean plus
            ``L(t) z(t)``, with ``L(t) L(t)^T = sum_k h_k(t) S_k,o|t`` the responsibility-
            weighted component covariance and ``z`` from :func:`correlated_noise`.
        rng: the generator of the noise (required when ``stochastic``).
        noise_timescale: the noise's correlation time in seconds.

    Returns:
        An ``n x 2`` array.

    Raises:
        InvalidPolicyError: if the regression is degenerate.
    """
    try:
        conditional = condition(
            mixture.weights, mixture.means, mixture.covariances, [0], times[:, None]
        )
    except ValueError as exc:
        raise InvalidPolicyError(f"covariances: {exc}") from None
    reference = conditional.mean()
    if stochastic:
        if rng is None:
            raise ValueError("a stochastic reference needs a random generator")
        spacing = float(times[1] - times[0]) if times.size > 1 else 1.0
        z = correlated_noise(times.size, reference.shape[1], spacing, noise_timescale, rng)
        chol = np.linalg.cholesky(conditional.within_covariance())
        reference = reference + np.einsum("nab,nb->na", chol, z)
    if not np.isfinite(reference).all():
        raise InvalidPolicyError("covariances: the policy gives a non-finite reference")
    return reference


def rollout(
    policy: PolicyLike | MixtureArrays,
    config: RolloutConfig,
    *,
    seed: int | None = None,
    stochastic: bool = False,
) -> RolloutResult:
    """Roll ``policy`` out on the simulated arm and score it.

    Args:
        policy: a ``GMMPolicy``, its JSON dict, or :class:`MixtureArrays` (taken as valid);
            ``D = 3`` with time first, any ``K``.
        config: arm, controller, horizon, start pose, target and policy space.
        seed: the noise seed of a stochastic rollout (``None``: a fresh seed, drawn from the
            operating system and recorded in the result so the rollout can be repeated).
        stochastic: sample around the conditional mean instead of following it.

    Returns:
        The :class:`RolloutResult`.

    Raises:
        InvalidPolicyError: for a malformed policy or one with ``D != 3``.
        SimulationError: if the physics diverged.
    """
    mixture = policy if isinstance(policy, MixtureArrays) else policy_arrays(policy)
    if mixture.n_dims != 3:
        names = "(t, x, y)" if config.policy_space == "task" else "(t, q1, q2)"
        raise InvalidPolicyError(
            f"means: this task takes 3-dimensional policies {names}, got {mixture.n_dims}"
        )
    if stochastic and seed is None:
        seed = secrets.randbits(32)
    rng = np.random.default_rng(seed) if stochastic else None
    output = reference_from_policy(
        mixture,
        servo_times(config),
        stochastic=stochastic,
        rng=rng,
        noise_timescale=config.noise_timescale,
    )
    result = follow_reference(output, config)
    return dataclasses.replace(result, stochastic=stochastic, seed=seed if stochastic else None)


def servo_times(config: RolloutConfig) -> FloatArray:
    """The times of the servo's reference samples: ``n_steps · substeps + 1`` from 0 to T."""
    n = config.n_steps * config.controller.substeps
    return np.arange(n + 1, dtype=np.float64) * config.controller.physics_dt


def follow_reference(output: FloatArray, config: RolloutConfig) -> RolloutResult:
    """Track a reference with the arm's servo and score the motion (a deterministic rollout).

    Args:
        output: the reference at :func:`servo_times` (``n x 2``): hand positions for a
            task-space ``config``, joint angles for a joint-space one.
        config: arm, controller, horizon, start pose, target and policy space.

    Raises:
        SimulationError: if the physics diverged.
    """
    arm_config, controller = config.arm, config.controller
    lengths = arm_config.lengths
    substeps = controller.substeps
    h = controller.physics_dt
    times = servo_times(config)
    if output.shape != (times.size, 2):
        raise ValueError(f"the reference must be {times.size} x 2, got {output.shape}")

    limits = arm_config.joint_limits
    if config.policy_space == "task":
        hand_reference = output
        q_ref, clamped = inverse_kinematics(
            output,
            lengths,
            elbow=arm_config.elbow,
            joint_limits=limits,
            base=arm_config.base,
            q1_near=config.start[0],
        )
    else:
        low = np.array([limits[0][0], limits[1][0]])
        high = np.array([limits[0][1], limits[1][1]])
        q_ref = np.clip(output, low, high)
        clamped = np.any(q_ref != output, axis=1)
        hand_reference = forward_kinematics(output, lengths, arm_config.base)
    qd_ref = np.gradient(q_ref, h, axis=0)

    arm = PlanarArm(arm_config, q0=config.start)
    trace = track(arm, q_ref, qd_ref, controller)

    every = slice(None, None, substeps)
    t = times[every]
    q = trace.q
    hand = forward_kinematics(q, lengths, arm_config.base)
    w = manipulability(q, lengths)
    hand_feasible = forward_kinematics(q_ref[every], lengths, arm_config.base)
    error = np.linalg.norm(hand - hand_feasible, axis=1)
    hand_velocity = jacobian(q[-1], lengths) @ trace.qd[-1]
    i_min = int(np.argmin(w))
    diagnostics = RolloutDiagnostics(
        tracking_rms=float(np.sqrt(np.mean(error**2))),
        tracking_max=float(np.max(error)),
        saturated_fraction=float(trace.saturated_fraction),
        unreachable_fraction=float(np.mean(clamped)),
        f1_time=float(t[i_min]),
        final_hand_speed=float(np.linalg.norm(hand_velocity)),
        constraint_error_max=float(np.max(np.linalg.norm(trace.hand - hand, axis=1))),
    )
    target = (float(config.target[0]), float(config.target[1]))
    return RolloutResult(
        f1=float(w[i_min]),
        f2=float(np.linalg.norm(hand[-1] - np.asarray(target))),
        diagnostics=diagnostics,
        t=t,
        q=q,
        qd=trace.qd,
        hand=hand,
        q_reference=q_ref[every],
        hand_reference=hand_reference[every],
        torques=trace.torques,
        manipulability=w,
        target=target,
        stochastic=False,
        seed=None,
    )

"""Torque-limited PD control of the arm along a joint-space reference.

The servo loop runs at the physics rate: in every substep it reads the joint state from the
bodies, computes ``tau = Kp (q_ref - q) + Kd (qd_ref - qd)`` (plus gravity compensation when
gravity is on), clips each joint's torque to its limit and applies it for that substep only
(Chipmunk resets body torques after each step). The state is recorded once per control step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gmmbo.simulator.arm import PlanarArm
from gmmbo.simulator.errors import InvalidConfigError, SimulationError
from gmmbo.simulator.kinematics import FloatArray, Pair


@dataclass(frozen=True)
class ControllerConfig:
    """Gains, torque limits and time steps of the servo.

    The defaults suit the default arm (two 0.5 m, 1 kg links): joint bandwidths of about
    25-35 rad/s, about critically damped, and torque limits the hand-overs between the default
    task's components saturate in part.

    Attributes:
        kp: proportional gains per joint (``N m / rad``).
        kd: derivative gains per joint (``N m s / rad``).
        torque_limits: the largest torque magnitude per joint (``N m``).
        dt: the control (and recording) step in seconds.
        substeps: physics steps per control step; the servo runs at ``substeps / dt`` Hz.
        gravity_compensation: add the model's gravity torques (only matters with gravity on).
    """

    kp: Pair = (300.0, 100.0)
    kd: Pair = (24.0, 6.0)
    torque_limits: Pair = (30.0, 15.0)
    dt: float = 0.01
    substeps: int = 4
    gravity_compensation: bool = True

    def __post_init__(self) -> None:
        if min(self.kp) < 0 or min(self.kd) < 0:
            raise InvalidConfigError("controller: gains must be non-negative")
        if min(self.torque_limits) <= 0:
            raise InvalidConfigError("controller: torque limits must be positive")
        if not self.dt > 0 or self.substeps < 1:
            raise InvalidConfigError("controller: dt must be positive and substeps at least 1")

    @property
    def physics_dt(self) -> float:
        """The physics (and servo) time step."""
        return self.dt / self.substeps


@dataclass(frozen=True)
class Trace:
    """What the servo recorded, once per control step.

    Attributes:
        q: an ``(n + 1) x 2`` array of simulated joint angles at ``t = 0, dt, ..., n dt``.
        qd: an ``(n + 1) x 2`` array of simulated joint velocities.
        hand: an ``(n + 1) x 2`` array of the physics' hand (tip of link 2) positions.
        torques: an ``n x 2`` array of the mean applied joint torque over each control step.
        saturated_fraction: the fraction of servo steps in which at least one joint's torque
            was clipped to its limit.
    """

    q: FloatArray
    qd: FloatArray
    hand: FloatArray
    torques: FloatArray
    saturated_fraction: float


def track(arm: PlanarArm, q_ref: FloatArray, qd_ref: FloatArray, config: ControllerConfig) -> Trace:
    """Drive ``arm`` along a joint-space reference sampled at the servo rate.

    Args:
        arm: the arm, already in its start state.
        q_ref: an ``(n * substeps + 1) x 2`` array of reference joint angles at the physics
            times ``0, h, 2h, ...`` with ``h = dt / substeps``.
        qd_ref: the reference joint velocities, same shape.
        config: gains, torque limits and steps.

    Returns:
        The :class:`Trace` of the ``n`` control steps.

    Raises:
        SimulationError: if the physics produced a non-finite state.
    """
    substeps = config.substeps
    n_servo = q_ref.shape[0] - 1
    if n_servo % substeps or q_ref.shape != qd_ref.shape or q_ref.shape[1:] != (2,):
        raise ValueError("q_ref and qd_ref must be (n * substeps + 1) x 2 arrays")
    h = config.physics_dt
    kp1, kp2 = config.kp
    kd1, kd2 = config.kd
    lim1, lim2 = config.torque_limits
    compensate = config.gravity_compensation and any(arm.config.gravity)
    # plain floats and bound methods: this loop is the rollout's hot path
    qr1, qr2 = q_ref[:, 0].tolist(), q_ref[:, 1].tolist()
    vr1, vr2 = qd_ref[:, 0].tolist(), qd_ref[:, 1].tolist()
    b2 = arm.link2
    step = arm.space.step
    apply_torques = arm.apply_joint_torques
    joint_state = arm.joint_state
    gravity_torques = arm.gravity_torques
    tip = (arm.config.lengths[1], 0.0)

    q_rec: list[tuple[float, float]] = []
    qd_rec: list[tuple[float, float]] = []
    hand_rec: list[tuple[float, float]] = []
    tau_rec: list[tuple[float, float]] = []
    n_saturated = 0
    sum1 = sum2 = 0.0
    for j in range(n_servo + 1):
        q1, q2, w1, w2 = joint_state()
        if j % substeps == 0:
            q_rec.append((q1, q2))
            qd_rec.append((w1, w2))
            p = b2.local_to_world(tip)
            hand_rec.append((p.x, p.y))
            if j:
                tau_rec.append((sum1 / substeps, sum2 / substeps))
                sum1 = sum2 = 0.0
            if j == n_servo:
                break
        tau1 = kp1 * (qr1[j] - q1) + kd1 * (vr1[j] - w1)
        tau2 = kp2 * (qr2[j] - q2) + kd2 * (vr2[j] - w2)
        if compensate:
            g1, g2 = gravity_torques(q1, q2)
            tau1 += g1
            tau2 += g2
        saturated = False
        if tau1 > lim1 or tau1 < -lim1:
            tau1 = math.copysign(lim1, tau1)
            saturated = True
        if tau2 > lim2 or tau2 < -lim2:
            tau2 = math.copysign(lim2, tau2)
            saturated = True
        n_saturated += saturated
        sum1 += tau1
        sum2 += tau2
        apply_torques(tau1, tau2)  # every substep: Chipmunk clears torques after each step
        step(h)

    q = np.array(q_rec, dtype=np.float64)
    qd = np.array(qd_rec, dtype=np.float64)
    if not (np.isfinite(q).all() and np.isfinite(qd).all()):
        raise SimulationError("the physics diverged (non-finite joint state)")
    return Trace(
        q=q,
        qd=qd,
        hand=np.array(hand_rec, dtype=np.float64),
        torques=np.array(tau_rec, dtype=np.float64).reshape(-1, 2),
        saturated_fraction=n_saturated / n_servo if n_servo else 0.0,
    )

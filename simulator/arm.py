"""The planar two-link arm as rigid bodies in pymunk (Chipmunk2D).

Two dynamic bodies (the links, uniform bars with mass and rotational inertia) hang on the
static body through revolute joints (``PivotJoint``) and carry joint limits
(``RotaryLimitJoint``). Nothing moves them but the joint torques the controller applies, the
constraint forces and (optionally) gravity: the hand position is never set kinematically.

Each link's body frame has its origin at the link's proximal joint and its x-axis along the
link, so the body angles give the joint angles directly: ``q1 = angle_1``,
``q2 = angle_2 - angle_1`` (Chipmunk does not wrap body angles).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pymunk

from gmmbo.simulator.errors import InvalidConfigError
from gmmbo.simulator.kinematics import Elbow, Pair, elbow_range


@dataclass(frozen=True)
class ArmConfig:
    """Geometry and mass of the arm.

    Attributes:
        lengths: link lengths ``(l1, l2)`` in metres.
        masses: link masses in kilograms (uniform bars).
        link_width: bar width in metres (enters the rotational inertia only).
        base: position of the shoulder joint in the plane.
        joint_limits: ``((q1_min, q1_max), (q2_min, q2_max))`` in radians; ``q2`` is relative.
        elbow: the inverse-kinematics branch, ``"up"`` (``q2 <= 0``) or ``"down"``.
        gravity: the gravity vector; ``(0, 0)`` is a horizontal table (the default).
        solver_iterations: Chipmunk's constraint-solver iterations per step.
        joint_error_bias: the fraction of a joint's positional drift left after one second
            (Chipmunk's ``error_bias``); the default removes 90 % of it every 1/60 s, keeping
            the joints within about a millimetre at the default task's speeds.
    """

    lengths: Pair = (0.5, 0.5)
    masses: Pair = (1.0, 1.0)
    link_width: float = 0.04
    base: Pair = (0.0, 0.0)
    joint_limits: tuple[Pair, Pair] = ((-math.pi, math.pi), (-2.8, 2.8))
    elbow: Elbow = "up"
    gravity: Pair = (0.0, 0.0)
    solver_iterations: int = 20
    joint_error_bias: float = 0.1**60

    def __post_init__(self) -> None:
        if min(self.lengths) <= 0 or min(self.masses) <= 0 or self.link_width <= 0:
            raise InvalidConfigError("arm: lengths, masses and link_width must be positive")
        for name, (low, high) in zip(("q1", "q2"), self.joint_limits, strict=True):
            if not low < high:
                raise InvalidConfigError(f"arm: joint limits of {name} need low < high")
        if self.elbow not in ("up", "down"):
            raise InvalidConfigError(f"arm: elbow must be 'up' or 'down', got {self.elbow!r}")
        try:
            elbow_range(self.elbow, self.joint_limits[1])
        except ValueError as exc:
            raise InvalidConfigError(f"arm: {exc}") from None
        if self.solver_iterations < 1:
            raise InvalidConfigError("arm: solver_iterations must be at least 1")
        if not 0.0 < self.joint_error_bias < 1.0:
            raise InvalidConfigError("arm: joint_error_bias must lie in (0, 1)")

    @property
    def reach(self) -> float:
        """Largest base-to-hand distance (the stretched arm)."""
        return self.lengths[0] + self.lengths[1]

    def link_inertias(self) -> Pair:
        """Each link's rotational inertia about its centre of mass (``kg m^2``)."""
        return (
            pymunk.moment_for_box(self.masses[0], (self.lengths[0], self.link_width)),
            pymunk.moment_for_box(self.masses[1], (self.lengths[1], self.link_width)),
        )


# The bodies' property accessors, called directly: pymunk routes ``body.x = v`` through a
# Python-level ``__setattr__`` hook that costs more than the Chipmunk call (hot servo loop).
def _getter(name: str) -> Callable[[pymunk.Body], float]:
    prop = getattr(pymunk.Body, name)
    assert isinstance(prop, property) and prop.fget is not None
    return prop.fget


def _setter(name: str) -> Callable[[pymunk.Body, float], None]:
    prop = getattr(pymunk.Body, name)
    assert isinstance(prop, property) and prop.fset is not None
    return prop.fset


_torque_setter = _setter("torque")
_angle_getter = _getter("angle")
_angular_velocity_getter = _getter("angular_velocity")


class PlanarArm:
    """A two-link arm in its own pymunk space.

    Args:
        config: the arm's geometry, masses, limits and gravity.
        q0: initial joint angles ``(q1, q2)``.
        qd0: initial joint velocities.
    """

    def __init__(self, config: ArmConfig, q0: Pair = (0.0, 0.0), qd0: Pair = (0.0, 0.0)) -> None:
        self.config = config
        l1, l2 = config.lengths
        i1, i2 = config.link_inertias()
        space = pymunk.Space()
        space.gravity = config.gravity
        space.iterations = config.solver_iterations
        self.space = space

        self.link1 = pymunk.Body(config.masses[0], i1)
        self.link1.center_of_gravity = (l1 / 2, 0.0)
        self.link2 = pymunk.Body(config.masses[1], i2)
        self.link2.center_of_gravity = (l2 / 2, 0.0)
        self.set_state(q0, qd0)

        ground = space.static_body
        (q1_min, q1_max), (q2_min, q2_max) = config.joint_limits
        self.shoulder = pymunk.PivotJoint(ground, self.link1, config.base, (0.0, 0.0))
        self.elbow = pymunk.PivotJoint(self.link1, self.link2, (l1, 0.0), (0.0, 0.0))
        # RotaryLimitJoint bounds angle_b - angle_a: link 1 against the ground, link 2 against 1
        self.shoulder_limit = pymunk.RotaryLimitJoint(ground, self.link1, q1_min, q1_max)
        self.elbow_limit = pymunk.RotaryLimitJoint(self.link1, self.link2, q2_min, q2_max)
        for joint in (self.shoulder, self.elbow):
            joint.error_bias = config.joint_error_bias
        space.add(self.link1, self.link2)
        space.add(self.shoulder, self.elbow, self.shoulder_limit, self.elbow_limit)

    def set_state(self, q: Pair, qd: Pair = (0.0, 0.0)) -> None:
        """Place the links at joint angles ``q`` with joint velocities ``qd`` (consistently)."""
        l1 = self.config.lengths[0]
        q1, q2 = float(q[0]), float(q[1])
        w1, w2 = float(qd[0]), float(qd[1])
        bx, by = self.config.base
        # angle before position: Chipmunk rotates a body about its centre of gravity
        self.link1.angle = q1
        self.link1.position = (bx, by)
        self.link1.angular_velocity = w1
        # pymunk velocities are those of the centre of gravity
        c1 = self.config.lengths[0] / 2
        self.link1.velocity = (-w1 * c1 * math.sin(q1), w1 * c1 * math.cos(q1))
        ex, ey = bx + l1 * math.cos(q1), by + l1 * math.sin(q1)
        self.link2.angle = q1 + q2
        self.link2.position = (ex, ey)
        self.link2.angular_velocity = w1 + w2
        c2 = self.config.lengths[1] / 2
        a12 = q1 + q2
        self.link2.velocity = (
            -w1 * l1 * math.sin(q1) - (w1 + w2) * c2 * math.sin(a12),
            w1 * l1 * math.cos(q1) + (w1 + w2) * c2 * math.cos(a12),
        )

    def joint_state(self) -> tuple[float, float, float, float]:
        """``(q1, q2, qd1, qd2)`` read from the bodies."""
        b1, b2 = self.link1, self.link2
        a1, a2 = _angle_getter(b1), _angle_getter(b2)
        w1, w2 = _angular_velocity_getter(b1), _angular_velocity_getter(b2)
        return a1, a2 - a1, w1, w2 - w1

    def hand(self) -> tuple[float, float]:
        """The tip of link 2 as the physics has it (differs from the forward kinematics of
        :meth:`joint_state` only by the joints' constraint error)."""
        tip = self.link2.local_to_world((self.config.lengths[1], 0.0))
        return float(tip.x), float(tip.y)

    def apply_joint_torques(self, tau1: float, tau2: float) -> None:
        """Apply motor torques at the shoulder (``tau1``) and the elbow (``tau2``).

        The elbow motor pushes link 2 and, by reaction, link 1. Chipmunk clears body torques
        after every step, so call this before every ``space.step``.
        """
        _torque_setter(self.link1, tau1 - tau2)
        _torque_setter(self.link2, tau2)

    def gravity_torques(self, q1: float, q2: float) -> tuple[float, float]:
        """Joint torques that cancel gravity at ``(q1, q2)``: ``-sum_i J_ci^T m_i g``."""
        gx, gy = self.config.gravity
        if gx == 0.0 and gy == 0.0:
            return 0.0, 0.0
        l1, l2 = self.config.lengths
        m1, m2 = self.config.masses
        c1, c2 = l1 / 2, l2 / 2
        s1, k1 = math.sin(q1), math.cos(q1)
        s12, k12 = math.sin(q1 + q2), math.cos(q1 + q2)
        # generalised gravity force of each joint: J^T (m g) summed over the centres of mass
        g1 = m1 * (-c1 * s1 * gx + c1 * k1 * gy) + m2 * (
            (-l1 * s1 - c2 * s12) * gx + (l1 * k1 + c2 * k12) * gy
        )
        g2 = m2 * (-c2 * s12 * gx + c2 * k12 * gy)
        return -g1, -g2

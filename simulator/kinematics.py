"""Closed-form kinematics of a planar two-link arm, vectorised over configurations.

Conventions (used everywhere in the simulator): ``q1`` is the angle of link 1 against the
world x-axis, ``q2`` the angle of link 2 relative to link 1 (counter-clockwise positive),
both in radians. The base sits at ``base``. With ``q2 < 0`` the elbow lies to the left of
the line from the base to the hand ("elbow up" when the arm reaches towards +x).

These functions need numpy only, so pictures and tests can use them without pymunk.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Elbow = Literal["up", "down"]
Pair = tuple[float, float]


def _as_configurations(q: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape[-1:] != (2,):
        raise ValueError(f"joint angles must have a last axis of length 2, got shape {arr.shape}")
    return arr


def joint_positions(q: npt.ArrayLike, lengths: Pair, base: Pair = (0.0, 0.0)) -> FloatArray:
    """Base, elbow and hand positions.

    Args:
        q: an ``n x 2`` array of joint angles (or a single pair).
        lengths: the link lengths ``(l1, l2)``.
        base: the base position in the plane.

    Returns:
        An ``n x 3 x 2`` array (``3 x 2`` for a single pair): base, elbow, hand.
    """
    q = _as_configurations(q)
    l1, l2 = lengths
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    base_xy = np.broadcast_to(np.asarray(base, dtype=np.float64), q.shape)
    elbow = base_xy + l1 * np.stack([np.cos(q1), np.sin(q1)], axis=-1)
    hand = elbow + l2 * np.stack([np.cos(q12), np.sin(q12)], axis=-1)
    return np.stack([base_xy, elbow, hand], axis=-2)


def forward_kinematics(q: npt.ArrayLike, lengths: Pair, base: Pair = (0.0, 0.0)) -> FloatArray:
    """Hand (end-effector) position: an ``n x 2`` array for an ``n x 2`` array of angles."""
    return joint_positions(q, lengths, base)[..., 2, :]


def jacobian(q: npt.ArrayLike, lengths: Pair) -> FloatArray:
    """The hand's Jacobian ``d(x, y) / d(q1, q2)``: an ``n x 2 x 2`` array for ``n x 2`` angles."""
    q = _as_configurations(q)
    l1, l2 = lengths
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    s1, c1, s12, c12 = np.sin(q1), np.cos(q1), np.sin(q12), np.cos(q12)
    row_x = np.stack([-l1 * s1 - l2 * s12, -l2 * s12], axis=-1)
    row_y = np.stack([l1 * c1 + l2 * c12, l2 * c12], axis=-1)
    return np.stack([row_x, row_y], axis=-2)


def manipulability(q: npt.ArrayLike, lengths: Pair) -> FloatArray:
    """``det(J^T J)`` in closed form, ``(l1 l2 sin q2)^2``: an ``n`` array for ``n x 2`` angles.

    Zero when the arm is stretched (``q2 = 0``) or folded (``q2 = ±pi``): the singular
    configurations in which the hand cannot move radially.
    """
    q = _as_configurations(q)
    l1, l2 = lengths
    return np.asarray((l1 * l2 * np.sin(q[..., 1])) ** 2, dtype=np.float64)


def reach_of_elbow_angle(q2: npt.ArrayLike, lengths: Pair) -> FloatArray:
    """Distance from base to hand when the elbow angle is ``q2`` (any shape)."""
    l1, l2 = lengths
    q2 = np.asarray(q2, dtype=np.float64)
    return np.asarray(np.sqrt(np.maximum(l1**2 + l2**2 + 2 * l1 * l2 * np.cos(q2), 0.0)))


def elbow_range(elbow: Elbow, q2_limits: Pair) -> Pair:
    """The interval of ``q2`` on the chosen elbow branch that the joint limits allow.

    Raises:
        ValueError: if the limits leave nothing of the branch (besides a single point).
    """
    low, high = q2_limits
    if elbow == "up":
        low, high = max(low, -np.pi), min(high, 0.0)
    else:
        low, high = max(low, 0.0), min(high, np.pi)
    if not low < high:
        raise ValueError(f"joint limits {q2_limits} leave no room for elbow {elbow!r}")
    return float(low), float(high)


def workspace_radii(lengths: Pair, elbow: Elbow, q2_limits: Pair) -> Pair:
    """Smallest and largest base-to-hand distance reachable on the elbow branch."""
    low, high = elbow_range(elbow, q2_limits)
    # reach decreases with |q2|, and the branch interval (one sign) holds |q2| in [a, b]
    a, b = sorted((abs(low), abs(high)))
    return float(reach_of_elbow_angle(b, lengths)), float(reach_of_elbow_angle(a, lengths))


def inverse_kinematics(
    x: npt.ArrayLike,
    lengths: Pair,
    *,
    elbow: Elbow = "up",
    joint_limits: Sequence[Pair] = ((-np.inf, np.inf), (-np.pi, np.pi)),
    base: Pair = (0.0, 0.0),
    q1_near: float | None = None,
) -> tuple[FloatArray, BoolArray]:
    """Analytic inverse kinematics on one elbow branch, clamping to the workspace.

    A target outside the reachable annulus is moved radially onto it (the arm then points at
    the target, stretched or folded as far as the limits allow); the shoulder angle is then
    unwrapped along the sequence (no jumps of 2 pi) and clipped to its limits.

    Args:
        x: an ``n x 2`` array of hand targets in the plane.
        lengths: the link lengths ``(l1, l2)``.
        elbow: ``"up"`` (``q2 <= 0``) or ``"down"`` (``q2 >= 0``).
        joint_limits: ``((q1_min, q1_max), (q2_min, q2_max))``.
        base: the base position.
        q1_near: the shoulder angle the first target's solution should lie nearest to
            (modulo 2 pi), e.g. the start pose; defaults to the principal value.

    Returns:
        ``(q, clamped)``: an ``n x 2`` array of joint angles and an ``n`` boolean array that
        is true where the target was not reachable as given.
    """
    l1, l2 = lengths
    x = np.atleast_2d(np.asarray(x, dtype=np.float64)) - np.asarray(base, dtype=np.float64)
    q2_low, q2_high = elbow_range(elbow, joint_limits[1])
    r_min, r_max = workspace_radii(lengths, elbow, joint_limits[1])
    r = np.hypot(x[:, 0], x[:, 1])
    r_clamped = np.clip(r, r_min, r_max)
    clamped = (r < r_min - 1e-12) | (r > r_max + 1e-12)
    direction = np.arctan2(x[:, 1], x[:, 0])  # atan2(0, 0) = 0: a target at the base points +x
    cos_q2 = np.clip((r_clamped**2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0)
    q2 = np.arccos(cos_q2) * (-1.0 if elbow == "up" else 1.0)
    q2 = np.clip(q2, q2_low, q2_high)
    q1 = direction - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
    q1 = np.unwrap(q1)
    if q1_near is not None and q1.size:
        q1 = q1 + 2 * np.pi * np.round((q1_near - q1[0]) / (2 * np.pi))
    q1_low, q1_high = joint_limits[0]
    clamped |= (q1 < q1_low) | (q1 > q1_high)
    q1 = np.clip(q1, q1_low, q1_high)
    return np.stack([q1, q2], axis=-1), clamped

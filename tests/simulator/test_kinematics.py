"""Forward kinematics, the Jacobian and its determinant, inverse kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gmmbo.simulator.kinematics import (
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    joint_positions,
    manipulability,
    workspace_radii,
)

LENGTHS = (0.6, 0.4)
angles = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)
lengths = st.tuples(
    st.floats(min_value=0.1, max_value=2.0), st.floats(min_value=0.1, max_value=2.0)
)


@pytest.mark.parametrize(
    ("q", "expected"),
    [
        ((0.0, 0.0), (1.0, 0.0)),
        ((math.pi / 2, 0.0), (0.0, 1.0)),
        ((0.0, math.pi / 2), (0.6, 0.4)),
        ((math.pi / 2, -math.pi / 2), (0.4, 0.6)),
        ((0.0, math.pi), (0.2, 0.0)),
    ],
)
def test_forward_kinematics_closed_form(q: tuple[float, float], expected: tuple[float, float]):
    np.testing.assert_allclose(forward_kinematics(q, LENGTHS), expected, atol=1e-12)


def test_joint_positions_and_base_offset():
    points = joint_positions([[0.0, math.pi / 2]], LENGTHS, base=(1.0, 2.0))
    np.testing.assert_allclose(points[0], [[1.0, 2.0], [1.6, 2.0], [1.6, 2.4]], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(q1=angles, q2=angles, ls=lengths)
def test_jacobian_matches_finite_differences(q1: float, q2: float, ls: tuple[float, float]):
    q = np.array([q1, q2])
    eps = 1e-6
    numeric = np.empty((2, 2))
    for j in range(2):
        step = np.zeros(2)
        step[j] = eps
        numeric[:, j] = (forward_kinematics(q + step, ls) - forward_kinematics(q - step, ls)) / (
            2 * eps
        )
    np.testing.assert_allclose(jacobian(q, ls), numeric, atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(q1=angles, q2=angles, ls=lengths)
def test_manipulability_is_det_jtj_and_closed_form(q1: float, q2: float, ls: tuple[float, float]):
    jac = jacobian([q1, q2], ls)
    det = float(np.linalg.det(jac.T @ jac))
    closed = (ls[0] * ls[1] * math.sin(q2)) ** 2
    assert float(manipulability([q1, q2], ls)) == pytest.approx(closed, abs=1e-12)
    assert det == pytest.approx(closed, rel=1e-6, abs=1e-10)


def test_manipulability_vanishes_stretched_and_folded():
    w = manipulability([[0.3, 0.0], [1.0, math.pi], [0.0, math.pi / 2]], LENGTHS)
    np.testing.assert_allclose(w, [0.0, 0.0, (0.6 * 0.4) ** 2], atol=1e-15)


@pytest.mark.parametrize("elbow", ["up", "down"])
def test_inverse_kinematics_round_trip_on_the_chosen_branch(elbow):
    rng = np.random.default_rng(0)
    r = rng.uniform(0.25, 0.95, 200)
    phi = rng.uniform(-math.pi, math.pi, 200)
    targets = np.c_[r * np.cos(phi), r * np.sin(phi)]
    q, clamped = inverse_kinematics(targets, LENGTHS, elbow=elbow)
    assert not clamped.any()
    np.testing.assert_allclose(forward_kinematics(q, LENGTHS), targets, atol=1e-9)
    assert (q[:, 1] <= 0).all() if elbow == "up" else (q[:, 1] >= 0).all()


def test_unreachable_targets_are_clamped_onto_the_workspace():
    limits = ((-math.pi, math.pi), (-2.5, 2.5))
    r_min, r_max = workspace_radii(LENGTHS, "up", limits[1])
    assert r_max == pytest.approx(1.0)
    assert r_min == pytest.approx(math.sqrt(0.52 + 0.48 * math.cos(2.5)))
    targets = np.array([[3.0, 0.0], [0.0, -2.0], [0.01, 0.0], [0.5, 0.5]])
    q, clamped = inverse_kinematics(targets, LENGTHS, elbow="up", joint_limits=limits)
    assert clamped.tolist() == [True, True, True, False]
    hands = forward_kinematics(q, LENGTHS)
    np.testing.assert_allclose(hands[0], [1.0, 0.0], atol=1e-9)  # stretched, pointing at it
    np.testing.assert_allclose(hands[1], [0.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(hands[2]), r_min, atol=1e-9)
    np.testing.assert_allclose(hands[3], [0.5, 0.5], atol=1e-9)
    assert (np.abs(q[:, 1]) <= 2.5 + 1e-12).all()


def test_shoulder_is_unwrapped_and_clipped_to_its_limits():
    phi = np.linspace(0.0, 4 * math.pi, 50)  # two turns around the base
    targets = 0.7 * np.c_[np.cos(phi), np.sin(phi)]
    q, clamped = inverse_kinematics(targets, LENGTHS, elbow="down")
    assert np.all(np.diff(q[:, 0]) > 0)  # no 2 pi jumps
    limited, clamped = inverse_kinematics(
        targets, LENGTHS, elbow="down", joint_limits=((-1.0, 1.0), (-3.0, 3.0))
    )
    assert limited[:, 0].max() == pytest.approx(1.0)
    assert clamped.any() and not clamped[0]


def test_q1_near_picks_the_turn_next_to_the_start():
    q, _ = inverse_kinematics([[0.0, 0.7]], LENGTHS, elbow="down", q1_near=2 * math.pi)
    assert 1.5 * math.pi < q[0, 0] < 2.5 * math.pi

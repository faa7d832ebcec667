"""The simulator's own demonstrator: noisy minimum-jerk reaches, executed by the arm's servo.

A kinesthetic demonstration is a motion a person guides the arm through; its recording is
the arm's hand trajectory, with the person's variability and the sensor's noise. Here the
person is a minimum-jerk reach (Flash & Hogan 1985) from the start pose's hand position to
a target, bent sideways away from the arm's base (a straight line would pass close to the
base, where the elbow folds), with a duration and a bend that vary from one demonstration
to the next. Each reach is tracked by the same servo as every rollout
(:func:`gmmbo.simulator.rollout.follow_reference`), and the recorded rows ``(t, x, y)`` are
the simulated hand plus Gaussian sensor noise. Fitting a GMM to them
(:func:`gmmbo.simulator.demonstrations.fit_policy`) gives the demonstration policy that a
study then adapts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gmmbo.simulator.errors import InvalidConfigError
from gmmbo.simulator.kinematics import FloatArray, Pair, forward_kinematics
from gmmbo.simulator.rollout import RolloutConfig, follow_reference, servo_times


@dataclass(frozen=True)
class Demonstrator:
    """How the simulated person demonstrates a reach.

    Attributes:
        duration: the reach's mean duration in seconds (it then holds still at the target);
            each demonstration draws ``duration · (1 + U(−duration_spread, duration_spread))``,
            capped at the horizon.
        duration_spread: the relative spread of the duration.
        bend: the mean sideways bend in metres at the middle of the reach, away from the
            base; each demonstration draws ``N(bend, bend_spread²)``.
        bend_spread: the bend's standard deviation in metres.
        sensor_noise: the standard deviation (metres) of the noise added to each recorded
            hand position.
        rows: recorded rows per demonstration, evenly spaced in time from 0 to the horizon.
    """

    duration: float = 1.6
    duration_spread: float = 0.1
    bend: float = 0.2
    bend_spread: float = 0.03
    sensor_noise: float = 0.002
    rows: int = 50

    def __post_init__(self) -> None:
        if not self.duration > 0 or not 0 <= self.duration_spread < 1:
            raise InvalidConfigError("demonstrator: duration > 0 and 0 <= duration_spread < 1")
        if not (self.bend_spread >= 0 and self.sensor_noise >= 0):
            raise InvalidConfigError("demonstrator: spreads and noise must be non-negative")
        if self.rows < 2:
            raise InvalidConfigError("demonstrator: at least 2 rows per demonstration")


def minimum_jerk(s: FloatArray) -> FloatArray:
    """The minimum-jerk profile ``10 s³ − 15 s⁴ + 6 s⁵`` of a phase ``s`` clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def reach_reference(
    times: FloatArray, start: Pair, target: Pair, duration: float, bend: float, base: Pair
) -> FloatArray:
    """A bent minimum-jerk reach from ``start`` to ``target`` at ``times`` (``n x 2``).

    The bend ``bend · sin(π s)`` is along the unit normal of the straight line that points
    away from ``base``; ``s`` is the minimum-jerk phase, so the bend is 0 at both ends.
    """
    a, b, o = np.asarray(start), np.asarray(target), np.asarray(base)
    along = b - a
    normal = np.array([-along[1], along[0]]) / np.linalg.norm(along)
    if normal @ (0.5 * (a + b) - o) < 0:
        normal = -normal
    s = minimum_jerk(times / duration)
    return a + s[:, None] * along + (bend * np.sin(np.pi * s))[:, None] * normal


def simulate_demonstrations(
    config: RolloutConfig,
    n: int = 8,
    *,
    demonstrator: Demonstrator | None = None,
    target: Pair | None = None,
    seed: int = 0,
) -> list[FloatArray]:
    """``n`` demonstrations of reaching ``target`` (default: the config's ``x_hat``).

    Args:
        config: a task-space rollout configuration (its start pose, arm and servo).
        n: how many demonstrations.
        demonstrator: the person's habits (default :class:`Demonstrator`).
        target: where the reaches end.
        seed: the seed of the variability and the sensor noise.

    Returns:
        ``n`` arrays of ``demonstrator.rows x 3`` rows ``(t, x, y)``.
    """
    if config.policy_space != "task":
        raise InvalidConfigError("demonstrations are recorded in task space (t, x, y)")
    if n < 1:
        raise InvalidConfigError("demonstrations: n >= 1")
    person = demonstrator or Demonstrator()
    rng = np.random.default_rng(seed)
    lengths, base = config.arm.lengths, config.arm.base
    start_hand = forward_kinematics(np.asarray(config.start), lengths, base)
    start = (float(start_hand[0]), float(start_hand[1]))
    goal = target if target is not None else config.target
    times = servo_times(config)
    recorded_at = np.linspace(0.0, config.horizon, person.rows)
    demonstrations = []
    for _ in range(n):
        spread = rng.uniform(-person.duration_spread, person.duration_spread)
        duration = min(person.duration * (1.0 + spread), config.horizon)
        bend = rng.normal(person.bend, person.bend_spread)
        reference = reach_reference(times, start, goal, duration, bend, base)
        result = follow_reference(reference, config)
        hand = np.stack([np.interp(recorded_at, result.t, result.hand[:, d]) for d in (0, 1)], 1)
        hand = hand + rng.normal(0.0, person.sensor_noise, hand.shape)
        demonstrations.append(np.column_stack([recorded_at, hand]))
    return demonstrations

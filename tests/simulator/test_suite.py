"""The named task suite: spaces with gmr, finite and deterministic metrics, the designs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.simulator.errors import InvalidConfigError, RolloutAbortedError
from gmmbo.simulator.suite import (
    F1_MIN_ELBOW,
    FAILING_TASKS,
    SUITE,
    T1_VIA,
    T2_VIAS,
    T3_VIA,
    T5_CURVE,
    CurveTracking,
    SuiteTask,
    ViaPointCost,
    draw_task,
    measure,
    rollout_seeds,
    suite_task,
)
from gmmbo.simulator.task import ReachingTask


@pytest.fixture(scope="module")
def tasks() -> dict[str, SuiteTask]:
    return {name: suite_task(name) for name in SUITE}


def _permuted(policy: GMMPolicy, order: list[int]) -> GMMPolicy:
    return GMMPolicy(
        weights=[policy.weights[k] for k in order],
        means=[policy.means[k] for k in order],
        covariances=[policy.covariances[k] for k in order],
    )


def test_the_suite_names_and_objectives(tasks: dict[str, SuiteTask]):
    assert SUITE == ("T0-f1", "T0-f2", "T1", "T2", "T3", "T4", "T5")
    assert [(t.metric, t.goal) for t in tasks.values()] == [
        ("f1", "maximize"),
        ("f2", "minimize"),
        *[("cost", "minimize")] * 5,
    ]
    for name, task in tasks.items():
        assert task.name == name and task.description and task.matters
        assert isinstance(task.reaching_task, ReachingTask)


def test_unknown_names_are_refused_with_the_list():
    with pytest.raises(InvalidConfigError) as info:
        suite_task("T6")
    assert "'T6'" in str(info.value)
    assert all(name in str(info.value) for name in SUITE)
    with pytest.raises(InvalidConfigError):
        suite_task("t1")


@pytest.mark.parametrize("name", SUITE)
def test_space_validates_and_declares_gmr(tasks: dict[str, SuiteTask], name: str):
    task = tasks[name]
    space = SpaceSpec.model_validate(task.space().model_dump(mode="json"))
    assert space.gmr is not None and space.gmr.inputs == [0]
    assert space.gmr.grid is not None
    horizon = task.reaching_task.config.rollout.horizon
    assert (space.gmr.grid.low, space.gmr.grid.high, space.gmr.grid.n) == (0.0, horizon, 41)
    assert space.gmr_outputs() == [1, 2] and space.n_dims == 3
    assert space.n_components == task.n_components
    # Stochastic rollouts follow a sampled reference; the others its mean.
    assert space.gmr.reference == ("sampled" if task.stochastic else "mean")
    copy = task.space()
    copy.n_components = 99
    assert task.space().n_components == task.n_components  # a fresh copy each time


def test_the_default_task_space_declares_gmr_without_changing_rollouts(
    task: ReachingTask, tasks: dict[str, SuiteTask]
):
    space = task.space()
    assert space.gmr is not None and space.gmr.query_points()[-1] == [2.0]
    policy = task.sample_policy(np.random.default_rng(5))
    result = task.rollout(policy)
    assert tasks["T0-f2"].evaluate(policy) == {"f1": result.f1, "f2": result.f2}


@pytest.mark.parametrize("name", SUITE)
def test_evaluate_is_finite_and_deterministic(tasks: dict[str, SuiteTask], name: str):
    task = tasks[name]
    rng = np.random.default_rng(1)
    space = task.space()
    for policy in [task.centre_policy(), task.sample_policy(rng)]:
        policy.check_fits(space)
        metrics = task.evaluate(policy, seed=3)
        assert task.metric in metrics and {"f1", "f2"} <= set(metrics)
        assert all(isinstance(v, float) and math.isfinite(v) for v in metrics.values())
        assert task.evaluate(policy.model_dump(), seed=3) == metrics  # a JSON dict works too
    if name != "T0-f1":
        assert metrics[task.metric] >= 0.0


def test_stochastic_task_depends_on_the_seed_only(tasks: dict[str, SuiteTask]):
    task = tasks["T4"]
    assert task.stochastic and task.n_rollouts == 5
    policy = task.centre_policy()
    a, b, c = (task.evaluate(policy, seed=s) for s in (0, 0, 1))
    assert a == b and a["cost"] != c["cost"]
    assert a["cost"] == a["f2"] and a["f2_std"] > 0.0
    runs = task.rollouts(policy, seed=0)
    assert a["cost"] == pytest.approx(np.mean([r.f2 for r in runs]), rel=1e-12)
    assert [r.seed for r in runs] == rollout_seeds(0, 5)
    assert len(set(rollout_seeds(0, 5))) == 5 and rollout_seeds(-1, 2) == rollout_seeds(-1, 2)
    # deterministic tasks ignore the seed
    t1 = tasks["T1"]
    assert t1.evaluate(policy, seed=0) == t1.evaluate(policy, seed=9)


def test_t2_has_six_components_with_free_times(tasks: dict[str, SuiteTask]):
    task = tasks["T2"]
    space = task.space()
    boxes = np.array(space.mean_bounds_per_component())
    assert space.n_components == 6
    np.testing.assert_allclose(boxes[:, 0], [[0.1, 1.9]] * 6)  # time free
    np.testing.assert_allclose(boxes[:, 1:], boxes[:1, 1:].repeat(6, axis=0))  # one shared box
    rng = np.random.default_rng(0)
    times = np.array([np.array(task.sample_policy(rng).means)[:, 0] for _ in range(20)])
    assert times.min() < 0.5 and times.max() > 1.5 and np.ptp(times, axis=0).min() > 0.5
    # the components can swap roles: a permuted policy is the same policy
    policy = task.sample_policy(rng)
    swapped = _permuted(policy, [5, 3, 1, 0, 2, 4])
    assert task.evaluate(swapped)["cost"] == pytest.approx(task.evaluate(policy)["cost"], abs=1e-9)
    # ... but the order in time matters: the via points are passed in time order
    assert [via.time for via in T2_VIAS] == sorted(via.time for via in T2_VIAS)


def test_t5_has_twelve_components_around_the_curve(tasks: dict[str, SuiteTask]):
    task = tasks["T5"]
    space = task.space()
    assert space.n_components == 12
    assert isinstance(task.objective, CurveTracking)
    boxes = np.array(space.mean_bounds_per_component())
    times = boxes[:, 0, 0]
    np.testing.assert_allclose(np.diff(times), 0.25)
    on_curve = T5_CURVE.points(times)  # the curve at each component's time is in its box
    assert ((boxes[:, 1:, 0] < on_curve) & (on_curve < boxes[:, 1:, 1])).all()
    centres = boxes[:, 1:].mean(axis=2)
    assert np.linalg.norm(centres - on_curve, axis=1).min() > 0.05  # centres are off it
    start = task.reaching_task.config.rollout
    np.testing.assert_allclose(start.target, T5_CURVE.points(0.0))
    policy = task.centre_policy()
    result = task.reaching_task.rollout(policy)
    assert result.t[-1] == pytest.approx(3.0)
    metrics = task.evaluate(policy)
    assert metrics["curve_rms"] == pytest.approx(math.sqrt(metrics["cost"]))


def _outside(point: tuple[float, float], box: list[list[float]]) -> bool:
    (x0, x1), (y0, y1) = box[1], box[2]
    return not (x0 <= point[0] <= x1 and y0 <= point[1] <= y1)


def test_via_points_lie_where_the_designs_say(tasks: dict[str, SuiteTask]):
    # T1: between components 2 and 3 in time, outside both boxes, reachable
    boxes = tasks["T1"].space().mean_bounds_per_component() or []
    assert boxes[1][0][0] < T1_VIA.time < boxes[2][0][0]
    assert _outside(T1_VIA.point, boxes[1]) and _outside(T1_VIA.point, boxes[2])
    assert 0.2 < math.hypot(*T1_VIA.point) < 0.95
    # T3: beyond every box in x (no blend of means reaches it), within reach
    space = tasks["T3"].space()
    assert (space.covariance, space.weights) == ("full", "learned")
    boxes = space.mean_bounds_per_component() or []
    assert all(T3_VIA.point[0] > box[1][1] for box in boxes)
    assert math.hypot(*T3_VIA.point) < 0.95
    for name in ("T1", "T2", "T3"):
        objective = tasks[name].objective
        assert isinstance(objective, ViaPointCost)
        dt = tasks[name].reaching_task.config.rollout.controller.dt
        assert all(abs(v.time / dt - round(v.time / dt)) < 1e-9 for v in objective.via_points)


def test_via_point_cost_adds_the_distances(tasks: dict[str, SuiteTask]):
    task = tasks["T2"]
    policy = task.sample_policy(np.random.default_rng(4))
    result = task.reaching_task.rollout(policy)
    metrics = task.evaluate(policy)
    expected = [np.linalg.norm(result.hand[round(v.time / 0.01)] - v.point) for v in T2_VIAS]
    assert metrics["via_1_error"] == pytest.approx(expected[0])
    assert metrics["via_2_error"] == pytest.approx(expected[1])
    assert metrics["cost"] == pytest.approx(sum(expected) + result.f2)
    assert metrics["end_error"] == metrics["f2"] == result.f2


def test_measure_sees_spread_and_no_plateau(tasks: dict[str, SuiteTask]):
    # a small version of docs/simulator.md's measurement (200 random policies there)
    m = measure(tasks["T1"], n_random=12, budget=0, n_sensitivity=0)
    assert m.random.shape == (12,) and np.std(m.random) > 0.03
    assert m.flat_fraction == 0.0 and m.centre < np.median(m.random)
    assert m.summary()["best_random"] == m.random.min()


def test_draw_task_writes_a_small_png(tasks: dict[str, SuiteTask], tmp_path: Path):
    task = tasks["T5"]
    policy = task.centre_policy()
    result = task.reaching_task.rollout(policy)
    path = tmp_path / "t5.png"
    draw_task(task, result, policy, path, others=[result])
    assert path.stat().st_size < 150_000
    with Image.open(path) as image:
        assert image.width > 500 and image.height > 300
        colours = image.convert("RGB").getcolors(maxcolors=1_000_000)
        assert colours is not None and len(colours) > 20


def test_time_bounds_are_checked():
    from gmmbo.simulator.task import TaskConfig

    box = ((0.4, 0.5), (-0.4, -0.3))
    with pytest.raises(InvalidConfigError, match="time bounds"):
        TaskConfig(boxes=(box, box), time_bounds=((0.1, 1.9),))
    with pytest.raises(InvalidConfigError, match="horizon"):
        TaskConfig(boxes=(box,), time_bounds=((0.1, 2.5),))
    free = ReachingTask(TaskConfig(boxes=(box,), time_bounds=((0.2, 0.8),)))
    assert free.space().mean_bounds_per_component() == [[[0.2, 0.8], [0.4, 0.5], [-0.4, -0.3]]]


def test_the_failing_task_aborts_at_the_elbow_limit_and_is_t0_f2_otherwise():
    f1, t0 = suite_task("F1"), suite_task("T0-f2")
    assert "F1" in FAILING_TASKS and "F1" not in SUITE
    assert f1.space() == t0.space() and (f1.metric, f1.goal) == ("f2", "minimize")
    outcomes = []
    for seed in range(8):
        policy = f1.sample_policy(np.random.default_rng(seed))
        (result,) = t0.rollouts(policy)
        straightened = bool((np.abs(result.q[:, 1]) < F1_MIN_ELBOW).any())
        if straightened:
            with pytest.raises(RolloutAbortedError, match="joint limit"):
                f1.evaluate(policy)
        else:
            assert f1.evaluate(policy) == t0.evaluate(policy)
        outcomes.append(straightened)
    assert any(outcomes) and not all(outcomes)

"""``Study`` and its ``optimize`` loop against the real service."""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import pytest

from gmmbo.client import Client, GMMPolicy, NotFoundError, Progress, Study
from tests.client.conftest import cost_of, tiny_policy, tiny_space


def test_optimize_with_four_workers_loses_and_duplicates_no_trial(client: Client) -> None:
    study = Study.create(client, "parallel", tiny_space(), n_initial=3, seed=2)
    reports: list[Progress] = []
    running, most_running = 0, 0
    lock = threading.Lock()

    def evaluate(policy: GMMPolicy) -> float:
        nonlocal running, most_running
        with lock:
            running += 1
            most_running = max(most_running, running)
        try:
            return cost_of(policy)
        finally:
            with lock:
                running -= 1

    best = study.optimize(
        evaluate, n_trials=12, n_workers=4, worker_prefix="t", progress=reports.append
    )

    trials = study.trials()
    assert [t.number for t in trials] == list(range(12))
    assert len({t.id for t in trials}) == 12
    assert all(t.status == "completed" for t in trials)
    assert {t.worker_id for t in trials} <= {"t-0", "t-1", "t-2", "t-3"}
    for trial in trials:
        assert trial.values == {"cost": pytest.approx(cost_of(trial.policy))}
    assert study.refresh().n_completed == 12
    assert most_running <= 4

    assert best is not None
    assert best == study.best_trial == study.best()
    assert best.values is not None
    assert best.values["cost"] == min(t.values["cost"] for t in trials if t.values)

    assert sorted(r.n_done for r in reports) == list(range(1, 13))
    assert sorted(r.trial.id for r in reports) == sorted(t.id for t in trials)
    ordered = sorted(reports, key=lambda r: r.n_done)
    bests = [r.best.values["cost"] for r in ordered if r.best and r.best.values]
    assert bests == sorted(bests, reverse=True)  # the best so far never gets worse
    assert ordered[-1].best == best


def test_failed_evaluations_become_failed_trials_and_the_loop_goes_on(client: Client) -> None:
    study = Study.create(client, "failing", tiny_space(), n_initial=10, seed=3)
    outcomes: list[Any] = [
        RuntimeError("the robot fell over"),
        0.5,
        math.nan,  # not a cost
        {"cost": 0.25, "f1": 1.0},
        {"other": 1.0},  # lacks the objective's metric
        0.75,
    ]
    lock = threading.Lock()

    def evaluate(policy: GMMPolicy) -> Any:
        with lock:
            outcome = outcomes.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    reports: list[Progress] = []
    best = study.optimize(evaluate, n_trials=6, n_workers=2, progress=reports.append)

    trials = study.trials()
    assert [t.number for t in trials] == list(range(6))
    assert sorted(t.status for t in trials) == ["completed"] * 3 + ["failed"] * 3
    completed = sorted(t.values["cost"] for t in trials if t.values)
    assert completed == [0.25, 0.5, 0.75]
    assert {"cost": 0.25, "f1": 1.0} in [t.values for t in trials]
    assert best is not None
    assert best.values == {"cost": 0.25, "f1": 1.0}
    errors = [r.error for r in reports if r.error is not None]
    assert len(errors) == 3
    assert any(isinstance(e, RuntimeError) for e in errors)
    assert max(r.n_failed for r in reports) == 3


def test_an_error_of_the_service_stops_the_loop_and_is_raised(client: Client) -> None:
    study = Study.create(client, "doomed", tiny_space(), n_initial=10)
    calls = 0

    def evaluate(policy: GMMPolicy) -> float:
        nonlocal calls
        calls += 1
        study.delete()  # the tell that follows finds no study
        return 1.0

    with pytest.raises(NotFoundError):
        study.optimize(evaluate, n_trials=8, n_workers=1)
    assert calls == 1


def test_the_study_handle(client: Client) -> None:
    study = Study.create(client, "handle", tiny_space(), metric="f2", goal="maximize")
    assert (study.metric, study.goal, study.space) == ("f2", "maximize", tiny_space())
    assert Study.load(client, study.id).info == study.info
    assert study.best() is None
    (trial,) = study.ask(worker_id="w")
    told = study.tell(trial, 0.5)  # a number is the objective
    assert told.values == {"f2": 0.5}
    study.attach(tiny_policy(), {"f2": 0.75, "f1": 0.1})
    best = study.best()
    assert best is not None
    assert best.values == {"f2": 0.75, "f1": 0.1}  # maximised
    assert study.refresh().n_completed == 2
    with pytest.raises(ValueError, match="lack the objective's metric"):
        study.tell(trial, {"f1": 1.0})
    with pytest.raises(TypeError):
        study.tell(trial, "0.5")  # type: ignore[arg-type]
    assert "handle" in repr(study)


def test_optimize_refuses_bad_arguments(client: Client, study: Any) -> None:
    handle = Study.load(client, study.id)
    with pytest.raises(ValueError, match="n_workers"):
        handle.optimize(cost_of, n_trials=1, n_workers=0)
    with pytest.raises(ValueError, match="n_trials"):
        handle.optimize(cost_of, n_trials=-1)
    assert handle.optimize(cost_of, n_trials=0) is None
    assert handle.trials() == []


def test_a_kind_of_failure_logs_its_traceback_once_then_a_line_per_trial(
    client: Client, caplog: pytest.LogCaptureFixture
) -> None:
    study = Study.create(client, "often-failing", tiny_space(), n_initial=10, seed=5)
    raised = iter([RuntimeError("joint limit"), RuntimeError("joint limit"), KeyError("x")])

    def evaluate(policy: GMMPolicy) -> float:
        raise next(raised)

    with caplog.at_level(logging.WARNING, logger="gmmbo.client.study"):
        study.optimize(evaluate, n_trials=3, n_workers=1)
    failures = [r for r in caplog.records if "failed:" in r.getMessage()]
    assert [r.exc_info is not None for r in failures] == [True, False, True]
    assert "RuntimeError: joint limit (traceback logged" in failures[1].getMessage()
    assert [t.status for t in study.trials()] == ["failed"] * 3


def test_optimize_on_the_failing_task_tells_its_aborted_rollouts_failed(client: Client) -> None:
    from gmmbo.simulator.errors import RolloutAbortedError
    from gmmbo.simulator.suite import suite_task

    task = suite_task("F1")
    study = Study.create(client, "elbow-limit", task.space(), metric="f2", n_initial=6, seed=0)

    study.optimize(lambda policy: task.evaluate(policy), n_trials=6)

    trials = study.trials()
    failed = {t.number for t in trials if t.status == "failed"}
    aborted = set()
    for trial in trials:
        try:
            task.evaluate(trial.policy)
        except RolloutAbortedError:
            aborted.add(trial.number)
    assert failed == aborted and 0 < len(failed) < 6
    assert {t.failure_reason for t in trials if t.status == "failed"} == {"reported"}


def test_a_noisy_tell_carries_sems_or_episodes_and_best_ranks_by_the_model(
    client: Client,
) -> None:
    study = Study.create(client, "noisy", tiny_space(), n_initial=10, seed=4)
    trials = study.ask(4, worker_id="robot")
    study.tell(trials[0], 1.0, sems=0.01)
    study.tell(trials[1], {"cost": 0.2, "f1": 3.0}, sems={"cost": 0.6})  # lucky, noisy
    study.tell(trials[2], episodes=[0.8, 0.9, 1.0])
    study.tell(trials[3], episodes={"cost": [1.0, 1.1], "f1": [2.0, 2.5]})
    told = {t.number: t for t in study.trials()}
    assert told[trials[1].number].sems == {"cost": 0.6}
    third = told[trials[2].number]
    assert third.values == {"cost": pytest.approx(0.9)} and third.episodes == {
        "cost": [0.8, 0.9, 1.0]
    }
    assert third.sems is not None and third.sems["cost"] == pytest.approx(0.1 / 3**0.5)
    observed = study.best(by="observed")
    assert observed is not None and observed.number == trials[1].number
    by_model = study.best(by="model")
    assert by_model is not None and by_model.number == trials[2].number
    assert study.best() == by_model  # noise was told: by the model
    with pytest.raises(ValueError):
        study.tell(trials[0], failed=True, sems=0.1)

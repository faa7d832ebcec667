"""The SDK's multi-objective and constrained studies against the real service:
``objectives``, ``constraints``, ``Study.pareto_front`` (and ``AsyncClient.pareto_front``),
``best`` and ``optimize`` on such studies."""

from __future__ import annotations

import asyncio

import pytest

from gmmbo.client import AsyncClient, Client, ConflictError, ConstraintSpec, GMMPolicy, Study
from gmmbo.client.schema import ObjectiveSpec
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY, FAST_RETRIES, tiny_space


def two_costs(policy: GMMPolicy) -> dict[str, float]:
    """f1 (maximised) grows with component 0's x, f2 (minimised) too: they conflict."""
    x, y = policy.means[0]
    return {"f1": x, "f2": x**2 + 0.5 * (y - 0.5) ** 2, "g": y}


def test_a_multi_objective_study_gives_its_pareto_front(
    client: Client, service: LocalService
) -> None:
    study = Study.create(
        client,
        "two-costs",
        tiny_space(),
        objectives=[ObjectiveSpec(metric="f1", goal="maximize"), {"metric": "f2"}],
        n_initial=3,
        seed=1,
    )
    assert study.multi_objective and study.metrics == ["f1", "f2"]
    assert study.pareto_front() == []
    with pytest.raises(TypeError, match="dict of the metrics"):
        study._values(0.5)
    assert study.optimize(two_costs, n_trials=5) is None  # a front has no single best
    front = study.pareto_front()
    trials = [t for t in study.trials() if t.values is not None]
    assert len(trials) == 5
    for t in trials:  # every trial off the front is dominated by one on it
        on_front = t.id in {f.id for f in front}
        assert on_front or any(
            f.values["f1"] >= t.values["f1"] and f.values["f2"] <= t.values["f2"]  # type: ignore[index]
            for f in front
        )
    with pytest.raises(ConflictError) as raised:
        client.best(study.id)
    assert raised.value.code == "multi_objective"

    async def pareto() -> list[str]:
        async with AsyncClient(service.url, api_key=API_KEY, retries=FAST_RETRIES) as c:
            return [t.id for t in await c.pareto_front(study.id)]

    assert asyncio.run(pareto()) == [t.id for t in front]


def test_a_constrained_study_keeps_to_feasible_trials(client: Client) -> None:
    constraint = ConstraintSpec(metric="g", op=">=", bound=0.5)
    study = Study.create(
        client,
        "constrained",
        tiny_space(),
        metric="f2",
        constraints=[constraint],
        n_initial=3,
        seed=0,
    )
    assert study.info.constraints == [constraint] and study.metrics == ["f2", "g"]
    with pytest.raises(ValueError, match="constrained metric 'g'"):
        study._values({"f2": 1.0})
    (trial,) = study.ask()
    study.tell(trial, {"f2": -5.0, "g": 0.0})  # best f2, infeasible
    assert study.best() is None and study.pareto_front() == []
    best = study.optimize(two_costs, n_trials=4)
    feasible = [t for t in study.trials() if t.values is not None and t.values["g"] >= 0.5]
    if not feasible:
        pytest.fail("no feasible trial among the 4: the test says nothing")
    expected = min(feasible, key=lambda t: (t.values["f2"], t.number))  # type: ignore[index]
    assert best is not None and best.id == expected.id
    assert [t.id for t in study.pareto_front()] == [expected.id]

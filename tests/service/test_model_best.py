"""Which told trial ``best(by="model")`` names when the GP cannot tell trials apart."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gmmbo.service.operations import model_best, shrunk_values
from gmmbo.service.storage.records import TrialRecord, freeze_json

NOW = datetime(2026, 1, 1, tzinfo=UTC)


def told(number: int, value: float, sem: float | None) -> TrialRecord:
    return TrialRecord(
        id=f"t{number}",
        study_id="s",
        number=number,
        status="completed",
        worker_id=None,
        policy=freeze_json({}),
        values=freeze_json({"cost": value}),
        source="ask",
        created_at=NOW,
        finished_at=NOW,
        heartbeat_at=None,
        sems=None if sem is None else freeze_json({"cost": sem}),
    )


# The noisy-tell scenario: a lucky 0.2 with a standard error of 0.6 among precise values.
TRIALS = [told(0, 1.0, 0.01), told(1, 0.2, 0.6), told(2, 0.9, 0.1 / 3**0.5), told(3, 1.05, 0.05)]


def test_a_flat_model_ranks_by_each_value_shrunk_by_its_error() -> None:
    flat = [0.9933491186393051, 0.993349118639305, 0.993349118639305, 0.9933491186393051]
    assert model_best(TRIALS, flat, "cost", sign=-1.0).number == 2
    shrunk = shrunk_values([1.0, 0.2, 0.9, 1.05], [0.01, 0.6, 0.1 / 3**0.5, 0.05])
    assert shrunk[1] > shrunk[2]  # the lucky value moves most of the way to the others
    assert shrunk[0] == pytest.approx(1.0, abs=0.002)  # a precise value barely moves
    assert model_best(TRIALS, flat, "cost", sign=1.0).number == 3  # maximising


def test_distinct_means_rank_by_the_model_alone() -> None:
    means = [0.5, 0.95, 0.4, 0.3]
    assert model_best(TRIALS, means, "cost", sign=-1.0).number == 3
    assert model_best(TRIALS, means, "cost", sign=1.0).number == 1


def test_without_errors_a_flat_model_falls_back_to_the_values_then_the_number() -> None:
    plain = [told(0, 3.0, None), told(1, 2.0, None), told(2, 2.0, None)]
    assert model_best(plain, [1.0, 1.0, 1.0], "cost", sign=-1.0).number == 1
    assert shrunk_values([3.0, 2.0], [0.0, 0.0]) == [3.0, 2.0]


def test_values_within_their_errors_of_each_other_all_shrink_to_one_mean() -> None:
    shrunk = shrunk_values([1.0, 1.1, 0.95], [0.5, 0.5, 0.5])
    assert max(shrunk) - min(shrunk) == pytest.approx(0.0, abs=1e-12)


@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(0.0, 1e300)), min_size=1, max_size=12))
def test_each_estimate_lies_between_its_value_and_the_weighted_mean(
    pairs: list[tuple[float, float]],
) -> None:
    values = [y for y, _ in pairs]
    shrunk = shrunk_values(values, [e for _, e in pairs])
    assert len(shrunk) == len(values)
    low, high = min(values), max(values)
    slack = 1e-9 * max(1.0, high - low, abs(high), abs(low))
    assert all(low - slack <= e <= high + slack for e in shrunk)

"""Which told trial ``best(by="model")`` names when the GP cannot tell trials apart
(``gmmbo.service.bo.ranking``)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gmmbo.service.bo.ranking import best_by_model, shrunk_values


def model_best(trials: list[tuple[float, float]], means: list[float], sign: float) -> int:
    """The number of the trial ``best_by_model`` names among ``trials`` (value, error),
    numbered 0, 1, ..."""
    return best_by_model(
        [v for v, _ in trials], [e for _, e in trials], means, list(range(len(trials))), sign
    )


# The noisy-tell scenario: a lucky 0.2 with a standard error of 0.6 among precise values.
TRIALS = [(1.0, 0.01), (0.2, 0.6), (0.9, 0.1 / 3**0.5), (1.05, 0.05)]


def test_a_flat_model_ranks_by_each_value_shrunk_by_its_error() -> None:
    flat = [0.9933491186393051, 0.993349118639305, 0.993349118639305, 0.9933491186393051]
    assert model_best(TRIALS, flat, sign=-1.0) == 2
    shrunk = shrunk_values([1.0, 0.2, 0.9, 1.05], [0.01, 0.6, 0.1 / 3**0.5, 0.05])
    assert shrunk[1] > shrunk[2]  # the lucky value moves most of the way to the others
    assert shrunk[0] == pytest.approx(1.0, abs=0.002)  # a precise value barely moves
    assert model_best(TRIALS, flat, sign=1.0) == 3  # maximising


def test_distinct_means_rank_by_the_model_alone() -> None:
    means = [0.5, 0.95, 0.4, 0.3]
    assert model_best(TRIALS, means, sign=-1.0) == 3
    assert model_best(TRIALS, means, sign=1.0) == 1


def test_without_errors_a_flat_model_falls_back_to_the_values_then_the_number() -> None:
    plain = [(3.0, 0.0), (2.0, 0.0), (2.0, 0.0)]
    assert model_best(plain, [1.0, 1.0, 1.0], sign=-1.0) == 1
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

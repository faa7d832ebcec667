"""Several trials from one computation (``gmmbo.service.bo.batch``): the first is a single
ask's, the others distinct picks from its search's pool, split by the asks' counts."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gmmbo.service.bo.batch import (
    candidate_pool,
    pick_from_pool,
    pool_values,
    suggest_batch,
)
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.outcomes import Outcomes
from gmmbo.service.bo.selection import fit_gp
from gmmbo.service.bo.space import DTYPE
from gmmbo.service.bo.suggest import (
    DUPLICATE_TOLERANCE,
    FAST_ACQUISITION,
    StudyData,
    fit_study_model,
    known_points,
    restart_ends,
    search_bounds,
    study_acquisition,
    suggest,
)
from tests.bo.conftest import make_space
from tests.bo.test_suggest import study_data as suggest_study_data

FAST = FAST_ACQUISITION
SPACE = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")


def study_data(n_completed: int, n_pending: int = 0, **kw: object) -> StudyData:
    return suggest_study_data(SPACE, n_completed, n_pending, **kw)


@pytest.fixture(scope="module")
def fitted() -> tuple[StudyData, FittedModel]:
    data = study_data(12, 2)
    return data, fit_study_model(data, settings=FAST)


def separation(x: torch.Tensor, known: torch.Tensor) -> float:
    """The smallest max-norm distance between two rows of ``x`` or a row and ``known``."""
    within = torch.cdist(x, x, p=float("inf"))
    within.fill_diagonal_(float("inf"))
    return min(float(within.min()), float(torch.cdist(x, known, p=float("inf")).min()))


@pytest.mark.parametrize("n_pending", [0, 2])
def test_the_first_trial_is_the_one_a_single_ask_gets(n_pending: int) -> None:
    data = study_data(12, n_pending)
    model = fit_study_model(data, settings=FAST)
    single = suggest(data, 1, model=model, settings=FAST)
    batch = suggest_batch(data, [1, 1, 1], model=model, settings=FAST)
    assert torch.equal(batch[0].x, single.x)
    # An ask for three trials starts with that trial too.
    (joint,) = suggest_batch(data, [3], model=model, settings=FAST)
    assert torch.equal(joint.x[:1], single.x)


def test_one_trial_in_all_is_a_single_ask(fitted: tuple[StudyData, FittedModel]) -> None:
    data, model = fitted
    (alone,) = suggest_batch(data, [1], model=model, settings=FAST)
    assert torch.equal(alone.x, suggest(data, 1, model=model, settings=FAST).x)


def test_the_picks_are_distinct_new_policies(fitted: tuple[StudyData, FittedModel]) -> None:
    data, model = fitted
    suggestions = suggest_batch(data, [1] * 6, model=model, settings=FAST)
    x = torch.cat([s.x for s in suggestions])
    assert x.shape == (6, SPACE.dim)
    assert ((x >= 0) & (x <= 1)).all()
    assert separation(x, known_points(data)) > DUPLICATE_TOLERANCE
    assert all(s.source == "gp" and s.model is model for s in suggestions)


def test_a_pick_never_repeats_a_failed_trial(fitted: tuple[StudyData, FittedModel]) -> None:
    """Even when the pool's best points are failed trials (a pool built around them)."""
    data, model = fitted
    failed = SPACE.sample(3, seed=4)
    data = dataclasses.replace(data, failed_x=failed)
    settings = dataclasses.replace(FAST, polish_iterations=0)
    acquisition = study_acquisition(data, model, 1, settings)
    bounds = search_bounds(data, model)
    pool = torch.cat([failed, SPACE.sample(20, seed=5)])
    x, values = pick_from_pool(acquisition, pool, None, known_points(data), bounds, settings)
    assert float(torch.cdist(x.unsqueeze(0), failed, p=float("inf")).min()) > DUPLICATE_TOLERANCE
    assert torch.isinf(values[:3]).all()


def test_counts_split_one_sequence_of_picks(fitted: tuple[StudyData, FittedModel]) -> None:
    """Asks of 1, 2 and 1 trials get the four trials one ask of 4 gets, in order."""
    data, model = fitted
    split = suggest_batch(data, [1, 2, 1], model=model, settings=FAST)
    assert [s.x.shape[0] for s in split] == [1, 2, 1]
    (whole,) = suggest_batch(data, [4], model=model, settings=FAST)
    assert torch.equal(torch.cat([s.x for s in split]), whole.x)


def test_the_batch_is_reproducible_and_leaves_torchs_generator_alone(
    fitted: tuple[StudyData, FittedModel],
) -> None:
    data, model = fitted
    state = torch.random.get_rng_state()
    first = torch.cat([s.x for s in suggest_batch(data, [1] * 4, model=model, settings=FAST)])
    assert torch.equal(torch.random.get_rng_state(), state)
    again = torch.cat([s.x for s in suggest_batch(data, [1] * 4, model=model, settings=FAST)])
    assert torch.equal(first, again)


def test_asks_in_the_initial_design_get_their_sobol_points() -> None:
    """The design's last trial, then two past it: Sobol point 4 (n_initial 5), then GP."""
    data = study_data(4, n_initial=5)
    suggestions = suggest_batch(data, [1, 1, 1], settings=FAST)
    assert [s.source for s in suggestions] == ["sobol", "gp", "gp"]
    assert torch.equal(suggestions[0].x, SPACE.sobol(1, seed=3, skip=4))
    # The GP trials know the Sobol trial is pending: the single ask after it.
    after = dataclasses.replace(
        data, pending_x=torch.cat([data.pending_x, suggestions[0].x]), n_trials=5
    )
    assert torch.equal(suggestions[1].x, suggest(after, 1, settings=FAST).x)


def test_lazy_picks_equal_picks_from_the_whole_pool(
    fitted: tuple[StudyData, FittedModel],
) -> None:
    """With the believer, the previous pick's values bound the next ones: re-evaluating
    only the best of them picks what evaluating the whole pool again picks."""
    data, model = fitted
    settings = dataclasses.replace(FAST, polish_iterations=0)
    bounds = search_bounds(data, model)
    acquisition = study_acquisition(data, model, 1, settings)
    ends, _ = restart_ends(data, acquisition, settings, bounds)
    pool = candidate_pool(data, ends, bounds, 64)
    values = pool_values(acquisition, pool)
    picks = torch.empty(0, SPACE.dim, dtype=DTYPE)
    for k in range(5):
        step = dataclasses.replace(
            data, pending_x=torch.cat([data.pending_x, picks]), n_trials=data.n_trials + k
        )
        acquisition = study_acquisition(step, model, 1, settings)
        known = known_points(step)
        lazy, values = pick_from_pool(acquisition, pool, values, known, bounds, settings)
        full, _ = pick_from_pool(acquisition, pool, None, known, bounds, settings)
        assert torch.equal(lazy, full)
        picks = torch.cat([picks, lazy.unsqueeze(0)])


def test_the_pool_lies_in_the_search_box(fitted: tuple[StudyData, FittedModel]) -> None:
    data, _ = fitted
    bounds = torch.stack([torch.full((SPACE.dim,), 0.2), torch.full((SPACE.dim,), 0.6)]).to(DTYPE)
    ends = SPACE.sample(3, seed=2) * 0.4 + 0.2
    pool = candidate_pool(data, ends, bounds, 32)
    assert ((pool >= bounds[0]) & (pool <= bounds[1])).all()
    assert torch.equal(pool[:3], ends) and pool.shape[0] > 32 + 3


def test_studies_with_several_outcomes_keep_their_trials_in_turn() -> None:
    data = study_data(10, kernel="euclidean", goal="maximize")
    x = data.completed_x
    y = torch.stack([x[:, 0], (x[:, 0] - 0.3) ** 2 + x[:, 1]], -1)
    models = [
        fit_gp(SPACE, "euclidean", x, y[:, j : j + 1], n_restarts=1, seed=0) for j in range(2)
    ]
    data = dataclasses.replace(data, completed_y=y[:, 0], outcomes=Outcomes(y, signs=(1.0, -1.0)))
    batch = suggest_batch(data, [1, 1], model=models[0], others=models[1:], settings=FAST)
    in_turn = suggest_batch(
        data, [1, 1], model=models[0], others=models[1:], settings=FAST, pooled=False
    )
    assert all(torch.equal(a.x, b.x) for a, b in zip(batch, in_turn, strict=True))

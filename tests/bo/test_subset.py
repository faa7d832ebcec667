"""The local subset past an exact GP's useful size (``gmmbo.service.bo.subset``)."""

from __future__ import annotations

import torch

from gmmbo.service.bo.subset import training_set
from gmmbo.service.bo.suggest import FAST_ACQUISITION as FAST
from gmmbo.service.bo.suggest import StudyData, fit_study_model, suggest
from tests.bo.conftest import make_space


def _data(n: int, max_exact: int | None, *, goal: str = "minimize") -> StudyData:
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    x = space.sample(n, seed=5)
    y = ((x - 0.3) ** 2).sum(-1)
    return StudyData(
        space=space,
        kernel="euclidean",
        goal=goal,  # type: ignore[arg-type]
        n_initial=4,
        seed=1,
        completed_x=x,
        completed_y=y,
        pending_x=torch.empty(0, space.dim, dtype=x.dtype),
        n_trials=n,
        max_exact=max_exact,
    )


def test_up_to_max_exact_every_trial_is_used() -> None:
    data = _data(30, 30)
    assert not data.training.local
    assert data.training.x is data.completed_x


def test_past_max_exact_the_nearest_trials_to_the_best_in_trial_order() -> None:
    for goal in ("minimize", "maximize"):
        data = _data(60, 20, goal=goal)
        training = data.training
        assert training.local and training.indices is not None
        indices = training.indices.tolist()
        assert len(indices) == 20 and indices == sorted(indices)
        best = int(torch.argmax(data.sign * data.completed_y))
        assert best in indices
        distance = ((data.completed_x - data.completed_x[best]) ** 2).sum(-1)
        outside = [i for i in range(60) if i not in indices]
        assert float(distance[indices].max()) <= float(distance[outside].min())
        assert torch.equal(training.x, data.completed_x[training.indices])
        assert torch.equal(training.y, data.completed_y[training.indices])


def test_the_subset_is_a_function_of_the_data() -> None:
    x = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5], [0.0, 1.0], [1.0, 0.0]]).double()
    # Minimised: the best is trial 1 at (1, 1); trials 3 and 4 are equally far from it.
    y = torch.tensor([3.0, 0.0, 2.0, 1.0, 1.0]).double()
    yvar = torch.arange(5).double()
    first = training_set(x, y, yvar, sign=-1.0, max_exact=3)
    assert first.indices is not None and first.yvar is not None
    assert first.indices.tolist() == [1, 2, 3]  # the tie goes to the earlier trial
    assert first.yvar.tolist() == [1.0, 2.0, 3.0]
    again = training_set(x.clone(), y.clone(), yvar, sign=-1.0, max_exact=3)
    assert again.indices is not None and torch.equal(first.indices, again.indices)


def test_a_large_study_fits_and_asks_on_the_subset_within_its_box() -> None:
    data = _data(80, 25)
    model = fit_study_model(data, settings=FAST)
    assert model.n_observations == 25 and model.n_completed == 80
    suggestion = suggest(data, model=model, settings=FAST)
    assert suggestion.source == "gp"
    box = data.training.box()
    assert bool((suggestion.x >= box[0] - 1e-12).all() and (suggestion.x <= box[1] + 1e-12).all())


def test_without_a_limit_a_large_study_is_exact() -> None:
    data = _data(80, None)
    assert fit_study_model(data, settings=FAST).n_observations == 80

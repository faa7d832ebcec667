"""Failed rollouts teach the model: the failure model and the failure-weighted acquisition."""

from __future__ import annotations

import torch

from gmmbo.service.bo.failures import FailureModel, fit_failure_model, weigh_by_success
from gmmbo.service.bo.space import PolicySpace
from gmmbo.service.bo.suggest import FAST_ACQUISITION as FAST
from gmmbo.service.bo.suggest import StudyData, _replace_duplicates, suggest
from tests.bo.conftest import make_space

#: Rollouts of policies whose first unit-cube coordinate is above this fail.
LIMIT = 0.6


def cost(x: torch.Tensor) -> float:
    """Best at ``x_0 = 0.8``, inside the failing region: the model is drawn towards it."""
    return float((x[0] - 0.8) ** 2 + 0.1 * ((x[1:] - 0.5) ** 2).sum())


def euclidean_study(
    space: PolicySpace, done: torch.Tensor, costs: torch.Tensor, failed: torch.Tensor | None, n: int
) -> StudyData:
    """A minimised study of ``n`` trials past its 6 Sobol ones: completed, failed, none pending."""
    # StudyData's fields in order: space, kernel, goal, n_initial, seed, then the trials.
    y = costs.to(torch.float64)
    return StudyData(space, "euclidean", "minimize", 6, 1, done, y, done[:0], n, failed)


def run(*, learn_failures: bool, n_asks: int) -> tuple[int, float]:
    """A study of ``n_asks`` GP asks after 6 Sobol trials: (failed rollouts, best cost).

    Without ``learn_failures`` the engine is told nothing of the failures (the service
    before the failure model: failed trials were left out)."""
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    done: list[torch.Tensor] = []
    costs: list[float] = []
    failed: list[torch.Tensor] = []
    for x in space.sobol(6, seed=1, skip=0):
        (failed if x[0] > LIMIT else done).append(x)
    costs = [cost(x) for x in done]
    n_failed = 0
    for i in range(n_asks):
        known = torch.stack(failed) if failed and learn_failures else None
        data = euclidean_study(space, torch.stack(done), torch.tensor(costs), known, 6 + i)
        (x,) = suggest(data, settings=FAST).x
        if x[0] > LIMIT:
            failed.append(x)
            n_failed += 1
        else:
            done.append(x)
            costs.append(cost(x))
    return n_failed, min(costs)


def test_suggestions_learn_to_avoid_the_region_where_rollouts_fail() -> None:
    with_model, best = run(learn_failures=True, n_asks=10)
    without, _ = run(learn_failures=False, n_asks=10)
    assert without >= 9  # the GP alone keeps asking next to the optimum it cannot see
    assert with_model <= without // 2, (with_model, without)
    assert best < 0.1  # it still optimises: up against the limit, not away from it


def fitted_on_sobol(n: int) -> tuple[PolicySpace, torch.Tensor, FailureModel]:
    """The failure model of ``n`` Sobol trials, failed where ``x_0 > LIMIT``; and their ``ok``."""
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    x = space.sobol(n, seed=2, skip=0)
    ok = x[:, 0] <= LIMIT
    model = fit_failure_model(space, x[ok], x[~ok], seed=0)
    assert model is not None
    return space, ok, model


def test_success_probability_separates_the_failing_region() -> None:
    space, ok, model = fitted_on_sobol(30)
    assert (model.n_failures, model.n_successes) == (int((~ok).sum()), int(ok.sum()))
    probe = torch.full((2, space.dim), 0.5, dtype=torch.float64)
    probe[:, 0] = torch.tensor([0.3, 0.9])
    p_safe, p_failing = model.log_success(probe).exp().tolist()
    assert p_safe > 0.9 and p_failing < 0.1
    lengthscales = model.lengthscales()
    assert len(lengthscales) == space.dim
    assert lengthscales[0] == min(lengthscales)  # the coordinate that decides failure


def test_no_failure_model_without_a_failure_and_a_success() -> None:
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    x = space.sobol(4, seed=2, skip=0)
    empty = x[:0]
    assert fit_failure_model(space, x, empty) is None
    assert fit_failure_model(space, empty, x) is None


def test_the_weight_adds_log_success_to_the_acquisition() -> None:
    space, _, model = fitted_on_sobol(20)

    class Flat(torch.nn.Module):
        model = None
        X_pending = None

        def forward(self, X: torch.Tensor) -> torch.Tensor:
            return torch.zeros(X.shape[:-2], dtype=X.dtype)

    weighted = weigh_by_success(Flat(), model)  # type: ignore[arg-type]
    candidates = torch.rand(5, 2, space.dim, dtype=torch.float64)
    expected = model.log_success(candidates).sum(-1)
    assert torch.allclose(weighted(candidates), expected)


def test_a_failed_policy_is_never_suggested_again() -> None:
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    x = space.sobol(5, seed=2, skip=0)
    data = euclidean_study(space, x[:3], torch.arange(3.0), x[3:], 5)
    out = _replace_duplicates(data, x[3:].clone())
    assert ((out[:, None, :] - x[None]).abs().amax(-1) > 1e-6).all()

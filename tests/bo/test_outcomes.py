"""Several modelled metrics (``gmmbo.service.bo.outcomes``): the reference point, the
feasibility weighting, and suggestions of multi-objective and constrained studies."""

from __future__ import annotations

from typing import Any

import gpytorch
import torch
from botorch.acquisition.analytic import LogConstrainedExpectedImprovement
from botorch.models import ModelListGP

from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.outcomes import OutcomeConstraint, Outcomes, outcome_acquisition
from gmmbo.service.bo.selection import fit_gp
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import FAST_ACQUISITION, StudyData, suggest
from tests.bo.conftest import make_space


def fitted(space: PolicySpace, x: torch.Tensor, y: torch.Tensor) -> list[FittedModel]:
    """One ``euclidean`` GP per column of ``y`` (``n x m``)."""
    return [
        fit_gp(space, "euclidean", x, y[:, j : j + 1], n_restarts=1, seed=0)
        for j in range(y.shape[1])
    ]


def test_the_reference_point_is_the_users_or_inferred_from_the_feasible_front() -> None:
    y = torch.tensor([[1.0, 1.0, 0.0], [2.0, 3.0, 1.0], [3.0, 4.0, 1.0]], dtype=DTYPE)
    # Maximise column 0, minimise column 1; row 0 is infeasible (column 2 >= 0.5).
    outcomes = Outcomes(y, signs=(1.0, -1.0), constraints=(OutcomeConstraint(2, ">=", 0.5),))
    assert outcomes.feasible().tolist() == [False, True, True]
    # The feasible front is rows 1 and 2 (signed (2, -3) and (3, -4)): the nadir (2, -4)
    # moved out by a tenth of the range (1, 1). Row 0 would be on it, and move the nadir.
    torch.testing.assert_close(outcomes.ref_point(), torch.tensor([1.9, -4.1], dtype=DTYPE))
    given = Outcomes(y, signs=(1.0, -1.0), reference_point=(0.0, 10.0))
    torch.testing.assert_close(given.ref_point(), torch.tensor([0.0, -10.0], dtype=DTYPE))


def test_the_constrained_acquisition_prefers_where_the_constraint_holds() -> None:
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    x = space.sample(16, seed=3)
    objective = torch.zeros(16, dtype=DTYPE) + 0.01 * x[:, 1]  # flat: only feasibility counts
    g = x[:, 0]  # feasible where coordinate 0 >= 0.5
    y = torch.stack([objective, g], -1)
    outcomes = Outcomes(y, signs=(-1.0,), constraints=(OutcomeConstraint(1, ">=", 0.5),))
    models = fitted(space, x, y)
    empty = torch.empty(0, space.dim, dtype=DTYPE)
    high = torch.full((1, 1, space.dim), 0.5, dtype=DTYPE)
    low = high.clone()
    high[..., 0], low[..., 0] = 0.95, 0.05
    for count, pending in ((1, empty), (1, x[:1])):  # analytic LogCEI, then qLogNEI
        acquisition = outcome_acquisition(
            outcomes, models, x, pending, count, mc_samples=64, seed=0
        )
        with torch.no_grad():
            assert float(acquisition(high)) > float(acquisition(low)) + 1.0


def test_a_two_objective_study_suggests_new_points_with_pending_ones() -> None:
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    x = space.sample(10, seed=5)
    y = torch.stack([x[:, 0], (x[:, 0] - 0.3) ** 2 + x[:, 1]], -1)
    outcomes = Outcomes(y, signs=(1.0, -1.0))
    models = fitted(space, x, y)
    data = StudyData(
        space=space,
        kernel="euclidean",
        goal="maximize",
        n_initial=4,
        seed=1,
        completed_x=x,
        completed_y=y[:, 0],
        pending_x=x[:0],
        n_trials=10,
        outcomes=outcomes,
    )
    first = suggest(data, 2, model=models[0], others=models[1:], settings=FAST_ACQUISITION)
    assert first.source == "gp" and first.x.shape == (2, space.dim)
    again = suggest(data, 2, model=models[0], others=models[1:], settings=FAST_ACQUISITION)
    torch.testing.assert_close(first.x, again.x)  # seeded: the same suggestion
    known = torch.cat([x, first.x])
    assert torch.cdist(first.x, x).min() > 1e-6 and known.unique(dim=0).shape[0] == 12


def test_the_constrained_log_ei_is_botorchs_and_independent_of_gpytorchs_settings() -> None:
    """The single-ask constrained LogEI reads its moments off prepared GPs: its values and
    gradients are BoTorch's ``LogConstrainedExpectedImprovement`` on GPyTorch's posterior
    (up to round-off), and bitwise the same whichever of GPyTorch's process-wide settings
    another thread happens to be inside (GPyTorch's own posterior changes in the last bits
    under ``lazily_evaluate_kernels(False)`` or ``fast_pred_var(False)``)."""
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    x = space.sample(12, seed=4)
    y = torch.stack([(x[:, 1] - 0.3) ** 2, x[:, 0]], -1)
    outcomes = Outcomes(y, signs=(-1.0,), constraints=(OutcomeConstraint(1, "<=", 0.5),))
    models = fitted(space, x, y)
    acquisition = outcome_acquisition(outcomes, models, x, x[:0], 1, mc_samples=32, seed=0)
    best = y[y[:, 1] <= 0.5, 0].min()
    reference = LogConstrainedExpectedImprovement(
        ModelListGP(*[m.model for m in models]), best, 0, {1: (None, 0.5)}, maximize=False
    )
    candidates = space.sample(8, seed=9).unsqueeze(-2)  # 8 x 1 x d

    def value_and_gradient(function: object) -> tuple[torch.Tensor, torch.Tensor]:
        X = candidates.clone().requires_grad_(True)
        value = function(X)  # type: ignore[operator]
        (gradient,) = torch.autograd.grad(value.sum(), X)
        return value.detach(), gradient

    value, gradient = value_and_gradient(acquisition)
    expected, expected_gradient = value_and_gradient(reference)
    torch.testing.assert_close(value, expected, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(gradient, expected_gradient, rtol=1e-7, atol=1e-9)
    for setting in (
        gpytorch.settings.lazily_evaluate_kernels(False),
        gpytorch.settings.fast_pred_var(False),
        gpytorch.settings.fast_pred_var(True),
    ):
        with setting:
            again, again_gradient = value_and_gradient(acquisition)
        assert torch.equal(again, value) and torch.equal(again_gradient, gradient)
    # What sample_around_best reads: the posterior at the training inputs, per metric.
    baseline: Any = acquisition.X_baseline
    with torch.no_grad():
        posterior: Any = acquisition.model.posterior(baseline)
        reference_posterior: Any = reference.model.posterior(x)
    torch.testing.assert_close(posterior.mean, reference_posterior.mean)

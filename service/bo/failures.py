"""Failed rollouts teach the model: the probability that a policy's rollout succeeds.

A trial told ``failed`` (failure reason ``reported``: an e-stop, a joint limit, a
collision) is an observation of failure at its policy; a trial that failed as
``lease_expired`` (its worker went silent) says nothing about the policy and is left out.
Once a study has at least one reported failure and one success, :func:`fit_failure_model`
fits a *feasibility GP*: a GP regression on the success indicator ``s ∈ {0, 1}`` of every
completed (``s = 1``) and reported-failed (``s = 0``) trial over the unit cube, with the
Euclidean ARD kernel and its priors (``gmmbo.service.bo.kernels.euclidean``)::

    P(success | x) = Φ((μ(x) − ½) / σ(x))

with ``μ, σ`` the GP's posterior mean and standard deviation of the latent indicator: the
probability that the latent success score is above one half, as BoTorch's constrained EI
computes the probability of feasibility of a GP-modelled constraint (Gardner et al. 2014,
"Bayesian optimization with inequality constraints"). Far from any trial the posterior
falls back to the prior (the constant mean, about the study's success rate, and the output
scale), so unexplored regions keep a moderate probability; next to a failure it goes to 0.

Why not a GP classifier with a Bernoulli likelihood (GPyTorch's variational GP): its fit
is an ELBO optimisation with hundreds of Adam steps, and its predictive probability needs
quadrature at every acquisition step. The regression on the indicator is an exact GP, fitted
by L-BFGS-B in a few tens of milliseconds at the sizes of a study, its posterior is closed
form and differentiable, and it orders policies by risk the same way (Rasmussen & Williams
2006, §6.5, least-squares classification; a probit squash of the regression's latent).

The acquisition is weighted by it as a separate log-additive factor,
``log a(X) + Σ_j log P(success | x_j)``, around whatever acquisition function the study's
path builds (LogEI, qLogNEI, ...): :func:`weigh_by_success` uses BoTorch's
``PenalizedAcquisitionFunction`` with the penalty ``−log P(success)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.acquisition.penalized import PenalizedAcquisitionFunction
from torch import Tensor

from gmmbo.service.bo.acquisition import PreparedGP
from gmmbo.service.bo.model import FittedModel, fit_model
from gmmbo.service.bo.space import DTYPE, PolicySpace

#: The latent indicator's threshold: above it, a rollout succeeds.
SUCCESS_THRESHOLD = 0.5
#: L-BFGS-B iterations of the failure model's fit: it runs on the ask's path, and the
#: indicator's likelihood is flat near its optimum (50 cost 0.5 s against 0.9-1.5 s for
#: 200 at n = 20-80, D = 4, with the same lengthscales to two digits).
FIT_ITERATIONS = 50


@dataclass
class FailureModel:
    """A fitted feasibility GP (see the module docstring).

    Attributes:
        gp: the Euclidean GP on the success indicator (1 completed, 0 reported failed).
        n_failures: reported failures it was fitted on.
        n_successes: completed trials it was fitted on.
        prepared: ``gp`` with its training solve done once (what the acquisition steps
            evaluate: ``k(x, X)`` and two triangular solves, no GPyTorch predictive call).
    """

    gp: FittedModel
    n_failures: int
    n_successes: int
    prepared: PreparedGP = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.prepared = PreparedGP(self.gp.model)
        transform = self.prepared.transform
        self._shift = transform.means.reshape(())  # type: ignore[union-attr]
        self._scale = transform.stdvs.reshape(())  # type: ignore[union-attr]

    def log_success(self, x: Tensor) -> Tensor:
        """``log P(success | x)`` at ``... x d`` unit-cube points -> ``...``; differentiable."""
        mean, std = self.prepared.moments(x.reshape(-1, x.shape[-1]).to(DTYPE))
        assert std is not None  # compute_sigma
        threshold = (SUCCESS_THRESHOLD - self._shift) / self._scale  # standardised units
        return torch.special.log_ndtr((mean - threshold) / std).reshape(x.shape[:-1])

    def lengthscales(self) -> list[float]:
        """The fitted ARD lengthscales, one per unit-cube coordinate."""
        return [float(v) for v in self.gp.hyperparameters()["lengthscales"]]


class _FailurePenalty(torch.nn.Module):
    """``−Σ_j log P(success | x_j)`` of ``batch x q x d`` candidates -> ``batch``."""

    def __init__(self, failures: FailureModel) -> None:
        super().__init__()
        self.failures = failures

    def forward(self, X: Tensor) -> Tensor:
        return -self.failures.log_success(X).sum(-1)


def weigh_by_success(
    acquisition: AcquisitionFunction, failures: FailureModel
) -> AcquisitionFunction:
    """``acquisition`` (a log acquisition value) plus ``log P(success)`` of the candidates."""
    weighted = PenalizedAcquisitionFunction(acquisition, _FailurePenalty(failures), 1.0)
    baseline = getattr(acquisition, "X_baseline", None)
    if baseline is not None:
        # What BoTorch's ``sample_around_best`` perturbs, as for the unweighted function.
        weighted.X_baseline = baseline
    return weighted


def has_failure_data(n_failed: int, n_completed: int) -> bool:
    """Whether a failure model is fitted: at least one reported failure and one success."""
    return n_failed >= 1 and n_completed >= 1


def fit_failure_model(
    space: PolicySpace,
    completed_x: Tensor,
    failed_x: Tensor,
    *,
    seed: int = 0,
    n_restarts: int = 1,
) -> FailureModel | None:
    """The feasibility GP of completed (``n x d``) and reported-failed (``m x d``) trials;
    ``None`` without at least one of each.

    Deterministic given its inputs (fitted from the priors' screened starts, no warm
    start), so a seeded study's suggestions stay a function of its data.
    """
    n, m = int(completed_x.shape[0]), int(failed_x.shape[0])
    if not has_failure_data(m, n):
        return None
    x = torch.cat([completed_x, failed_x]).to(DTYPE)
    s = torch.cat([torch.ones(n, dtype=DTYPE), torch.zeros(m, dtype=DTYPE)]).unsqueeze(-1)
    gp = fit_model(
        space, "euclidean", x, s, n_restarts=n_restarts, seed=seed, max_iterations=FIT_ITERATIONS
    )
    return FailureModel(gp, n_failures=m, n_successes=n)


__all__ = [
    "SUCCESS_THRESHOLD",
    "FailureModel",
    "fit_failure_model",
    "has_failure_data",
    "weigh_by_success",
]

"""Several modelled metrics: multi-objective studies and outcome constraints. Pure.

A study with two or more objectives, or with outcome constraints, models every metric it
reads with its own GP (the study's kernel; ``auto`` chooses per metric, since f1 and f2
of the arm depend on different features of a policy) and combines them in one BoTorch
``ModelListGP``:

* **Several objectives**: qLogNEHVI (``qLogNoisyExpectedHypervolumeImprovement``) with the
  objectives' signs (``WeightedMCMultiOutputObjective``: BoTorch maximises) and every
  pending trial as ``X_pending``. The reference point is the study's ``reference_point``,
  else BoTorch's ``infer_reference_point`` on the observed front of the feasible trials (of
  all of them while none is feasible): the front's nadir moved 10 % of its range outwards.
* **Constraints** (``metric <= bound`` or ``>= bound``) weigh the acquisition by the
  probability of feasibility: BoTorch's ``constraints=`` callables (feasible where
  ``c(Z) <= 0``) on qLogNEHVI and qLogNEI; a single ask with nothing pending on a
  single-objective study uses the analytic ``LogConstrainedExpectedImprovement``, its
  moments read off each metric's ``PreparedGP`` (``gmmbo.service.bo.acquisition``) rather
  than GPyTorch's posterior: the same values up to round-off, but not the round-off of
  GPyTorch's process-wide settings (``fast_pred_var``, ``lazily_evaluate_kernels``: every
  posterior call in any thread enters and leaves them), which made a seeded study's
  suggestions depend on what other threads did meanwhile.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from botorch.acquisition import AcquisitionFunction, qLogNoisyExpectedImprovement
from botorch.acquisition.analytic import LogConstrainedExpectedImprovement
from botorch.acquisition.multi_objective.logei import (
    qLogNoisyExpectedHypervolumeImprovement,
)
from botorch.acquisition.multi_objective.objective import WeightedMCMultiOutputObjective
from botorch.acquisition.objective import LinearMCObjective
from botorch.models import ModelList, ModelListGP
from botorch.sampling import SobolQMCNormalSampler
from botorch.utils.multi_objective.hypervolume import infer_reference_point
from botorch.utils.multi_objective.pareto import is_non_dominated
from torch import Tensor

from gmmbo.client.schema import ConstraintOp
from gmmbo.service.bo.acquisition import PreparedGP
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.space import DTYPE


@dataclass(frozen=True)
class OutcomeConstraint:
    """``outcomes_y[:, column] op bound`` for a feasible trial."""

    column: int
    op: ConstraintOp
    bound: float

    def violation(self, z: Tensor) -> Tensor:
        """BoTorch's convention: ``<= 0`` where feasible; ``... x m`` -> ``...``."""
        value = z[..., self.column]
        return value - self.bound if self.op == "<=" else self.bound - value


@dataclass(frozen=True)
class Outcomes:
    """A study's modelled metrics beyond a single objective.

    Attributes:
        y: ``n x m`` values of the completed trials, in their units: the objectives'
            columns first, then the constrained metrics'.
        signs: one per objective, +1 to maximise, −1 to minimise.
        constraints: on columns of ``y``.
        reference_point: the user's, one per objective in its units, or ``None``.
    """

    y: Tensor
    signs: tuple[float, ...]
    constraints: tuple[OutcomeConstraint, ...] = ()
    reference_point: tuple[float, ...] | None = None

    @property
    def n_objectives(self) -> int:
        return len(self.signs)

    def feasible(self, y: Tensor | None = None) -> Tensor:
        """``n`` booleans: which rows of ``y`` (default: the observations) are feasible."""
        y = self.y if y is None else y
        ok = torch.ones(y.shape[0], dtype=torch.bool)
        for constraint in self.constraints:
            ok &= constraint.violation(y) <= 0
        return ok

    def signed_objectives(self) -> Tensor:
        """``n x k`` objective values, larger is better."""
        return self.y[:, : self.n_objectives] * torch.tensor(self.signs, dtype=DTYPE)

    def ref_point(self) -> Tensor:
        """``k`` reference point, larger is better (see the module's docstring)."""
        signs = torch.tensor(self.signs, dtype=DTYPE)
        if self.reference_point is not None:
            return torch.tensor(self.reference_point, dtype=DTYPE) * signs
        y = self.signed_objectives()
        ok = self.feasible()
        if bool(ok.any()):
            y = y[ok]
        return infer_reference_point(y[is_non_dominated(y)])


def outcome_acquisition(
    outcomes: Outcomes,
    models: Sequence[FittedModel],
    completed_x: Tensor,
    pending_x: Tensor,
    count: int,
    *,
    mc_samples: int,
    seed: int,
) -> AcquisitionFunction:
    """The (log-valued) acquisition of a study with several objectives or constraints.

    Args:
        outcomes: the observations of every modelled metric.
        models: one fitted GP per column of ``outcomes.y``, in order.
        completed_x: ``n x d`` unit-cube vectors of the completed trials.
        pending_x: ``p x d`` vectors of the pending trials (``X_pending``).
        count: trials to suggest together.
        mc_samples, seed: the quasi-MC sampler's.
    """
    if len(models) != outcomes.y.shape[-1]:
        raise ValueError(f"expected one GP per outcome ({outcomes.y.shape[-1]}), got {len(models)}")
    pending = pending_x if pending_x.shape[0] else None
    if outcomes.n_objectives == 1 and count == 1 and pending is None:
        return _constrained_log_ei(outcomes, models)
    model = ModelListGP(*[m.model for m in models])
    constraints: list[Callable[[Tensor], Tensor]] = [c.violation for c in outcomes.constraints]
    sampler = SobolQMCNormalSampler(sample_shape=torch.Size([mc_samples]), seed=seed)
    if outcomes.n_objectives > 1:
        return qLogNoisyExpectedHypervolumeImprovement(
            model,
            ref_point=outcomes.ref_point(),
            X_baseline=completed_x,
            sampler=sampler,
            objective=WeightedMCMultiOutputObjective(
                torch.tensor(outcomes.signs, dtype=DTYPE),
                outcomes=list(range(outcomes.n_objectives)),
                num_outcomes=len(models),
            ),
            constraints=constraints or None,
            X_pending=pending,
            prune_baseline=True,
        )
    weights = torch.zeros(len(models), dtype=DTYPE)
    weights[0] = outcomes.signs[0]
    return qLogNoisyExpectedImprovement(
        model,
        X_baseline=completed_x,
        sampler=sampler,
        objective=LinearMCObjective(weights),
        constraints=constraints,
        X_pending=pending,
        prune_baseline=True,
    )


def _constrained_log_ei(outcomes: Outcomes, models: Sequence[FittedModel]) -> AcquisitionFunction:
    """Analytic LogEI times the probability of feasibility (outputs independent)."""
    sign = outcomes.signs[0]
    signed = outcomes.y[:, 0] * sign
    ok = outcomes.feasible()
    # The best feasible value; while none is feasible, the worst observed one, so that the
    # probability of feasibility leads the search.
    best = signed[ok].max() if bool(ok.any()) else signed.min()
    bounds: dict[int, tuple[float | None, float | None]] = {
        c.column: (None, c.bound) if c.op == "<=" else (c.bound, None) for c in outcomes.constraints
    }
    return _ConstrainedLogEI(
        [PreparedGP(m.model) for m in models],
        best_f=float(best * sign),
        objective_index=0,
        constraints=bounds,
        maximize=sign > 0,
        violations=[c.violation for c in outcomes.constraints],
    )


class _ConstrainedLogEI(LogConstrainedExpectedImprovement):
    """BoTorch's analytic constrained LogEI on prepared GPs, readable by
    ``sample_around_best``.

    The formula is BoTorch's ``forward``; the moments come from one :class:`PreparedGP`
    per metric (``m(x) + k(x, X) α``, ``s² − |L⁻¹ k(X, x)|²``, the training solve done
    once per ask), not from GPyTorch's posterior, whose code path and round-off follow
    GPyTorch's process-wide settings (see the module's docstring). ``sample_around_best``
    reads the posterior at the training inputs (``X_baseline``), which ``PreparedGP`` has
    ready.

    That initialiser reads an acquisition's ``constraints`` as the MC callables of
    qLogNEHVI's (``c(mean) <= 0`` where feasible) and its ``objective`` to rank the
    training points; the analytic form keeps a dict of bounds there (used only to build
    its buffers) and has no objective, so the start points would be ranked on every
    output. Both are given here, of the same bounds and the objective's output.
    """

    def __init__(
        self,
        models: Sequence[PreparedGP],
        *,
        best_f: float,
        objective_index: int,
        constraints: dict[int, tuple[float | None, float | None]],
        maximize: bool,
        violations: list[Callable[[Tensor], Tensor]],
    ) -> None:
        super().__init__(
            ModelList(*models), best_f, objective_index, constraints, maximize=maximize
        )
        self.prepared = tuple(models)
        self.constraints = violations  # type: ignore[assignment]
        self.X_baseline = models[0].train_x

    def objective(self, mean: Tensor) -> Tensor:
        """``... x m`` posterior means -> ``...`` of the objective."""
        return mean[..., self.objective_index]

    def _mean_and_sigma(
        self, X: Tensor, compute_sigma: bool = True, min_var: float = 1e-12
    ) -> tuple[Tensor, Tensor | None]:
        """Moments of every metric at ``(b1 x ... bk) x 1 x d`` candidates, in their
        units: two ``(b1 x ... bk) x m`` tensors (BoTorch's, the variance clamped at
        ``min_var`` in the metric's units)."""
        flat = X.reshape(-1, X.shape[-1])
        means, sigmas = [], []
        for prepared in self.prepared:
            shift = prepared.transform.means.reshape(())  # type: ignore[union-attr]
            scale = prepared.transform.stdvs.reshape(())  # type: ignore[union-attr]
            mean, sigma = prepared.moments(
                flat, compute_sigma=compute_sigma, min_var=min_var / float(scale) ** 2
            )
            means.append(mean * scale + shift)
            if sigma is not None:
                sigmas.append(sigma * scale)
        shape = (*X.shape[:-2], len(self.prepared))
        mean = torch.stack(means, -1).reshape(shape)
        if not compute_sigma:
            return mean, None
        return mean, torch.stack(sigmas, -1).reshape(shape)


__all__ = ["OutcomeConstraint", "Outcomes", "outcome_acquisition"]

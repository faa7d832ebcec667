"""A divergence bound: every suggestion within a PPK distance of the space's centre.

A study on a space built around a policy (``SpaceSpec.around``: a demonstration) may set
``divergence_bound``: its suggestions stay within that normalised PPK distance (eq. 2, the
closed form of ``gmmbo.service.bo.kernels.ppk_math.squared_ppk_distance``) of the centre,
the product's own geometry used as a trust region around the demonstration (BOpt-GMM keeps
its search near the demonstration with a KL/JSD regulariser instead).

Two parts make it a constraint of the acquisition's optimisation, not a preference:

* the acquisition is penalised outside the bound, ``a(X) − ρ Σ_j max(0, d_j − bound)²`` with
  ``ρ = PENALTY`` (BoTorch's ``PenalizedAcquisitionFunction``, around any acquisition, the
  failure model's weight included), so that L-BFGS-B is pushed back inside;
* every candidate that still lies outside (an optimiser's step, or an initial-design point:
  the bound applies to every suggestion) is pulled along the straight line of the unit cube
  towards the centre, by bisection, to the farthest point found within the bound: the
  centre itself is at distance 0, so there always is one.

The PPK distance saturates once components no longer overlap: in A1's space
(``gmmbo.simulator.adaptation``) random policies lie at 2.3–5.0 from the demonstration, so a
bound is a real restriction only below the distances of the space's own corners.
"""

from __future__ import annotations

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.acquisition.penalized import PenalizedAcquisitionFunction
from torch import Tensor

from gmmbo.service.bo.kernels.ppk_math import squared_ppk_distance
from gmmbo.service.bo.space import PolicySpace

#: Weight of the squared excess distance in the penalty (per candidate).
PENALTY = 100.0
#: Bisection steps of the pull towards the centre: the excess left is below 2⁻²⁴ of the line.
BISECTION_STEPS = 24


def distance_to_centre(space: PolicySpace, x: Tensor, centre: Tensor) -> Tensor:
    """The normalised PPK distance of ``... x d`` unit-cube points from ``centre`` (``d``)
    -> ``...``; differentiable in ``x``."""
    flat = x.reshape(1, -1, x.shape[-1])
    squared = squared_ppk_distance(space, flat, centre.reshape(1, 1, -1).to(flat))
    return squared.clamp_min(0.0).sqrt().reshape(x.shape[:-1])


class _ExcessPenalty(torch.nn.Module):
    """``Σ_j max(0, d(x_j) − bound)²`` of ``batch x q x d`` candidates -> ``batch``."""

    def __init__(self, space: PolicySpace, centre: Tensor, bound: float) -> None:
        super().__init__()
        self.space, self.centre, self.bound = space, centre, bound

    def forward(self, X: Tensor) -> Tensor:
        excess = (distance_to_centre(self.space, X, self.centre) - self.bound).clamp_min(0.0)
        return (excess**2).sum(-1)


def penalise_divergence(
    acquisition: AcquisitionFunction, space: PolicySpace, centre: Tensor, bound: float
) -> AcquisitionFunction:
    """``acquisition`` minus ``PENALTY`` times the squared excess distance of the candidates."""
    penalised = PenalizedAcquisitionFunction(
        acquisition, _ExcessPenalty(space, centre, bound), PENALTY
    )
    baseline = getattr(acquisition, "X_baseline", None)
    if baseline is not None:  # what BoTorch's ``sample_around_best`` perturbs
        penalised.X_baseline = baseline
    return penalised


def within_bound(space: PolicySpace, x: Tensor, centre: Tensor, bound: float) -> Tensor:
    """``n x d`` points, each outside the bound moved along the line to ``centre`` to the
    farthest point of it found by bisection within the bound (the others unchanged)."""
    with torch.no_grad():
        out = x.clone()
        outside = distance_to_centre(space, x, centre) > bound
        for i in torch.nonzero(outside).flatten().tolist():
            low, high = 0.0, 1.0  # fractions of the way from the centre: inside, outside
            for _ in range(BISECTION_STEPS):
                middle = (low + high) / 2
                point = centre + middle * (x[i] - centre)
                if float(distance_to_centre(space, point, centre)) <= bound:
                    low = middle
                else:
                    high = middle
            out[i] = centre + low * (x[i] - centre)
        return out

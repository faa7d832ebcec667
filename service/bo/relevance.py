"""Which mixture component the objective depends on, read off a fitted GP.

Eq. 4's lengthscales are not a relevance ranking (see ``ProbabilityProductKernel``): a
component stops mattering both as ℓ_k → 0 and as ℓ_k → ∞. So we ask the fitted model
directly: how much of the posterior mean's variance over the space goes away when one
component's parameters are held fixed? That is the component's **total-effect sensitivity
index** (Homma & Saltelli 1996), estimated with Jansen's pick-freeze estimator
(:mod:`gmmbo.simulator.pick_freeze`, the one the simulator's rollout sensitivity uses) on a
scrambled Sobol design::

    S_k = E[(m(A) − m(A_B^k))²] / (2 Var m)

where ``A`` and ``B`` are independent designs over the unit cube and ``A_B^k`` is ``A`` with
component k's coordinates (its mean, standard deviations, correlations and weight logit)
taken from ``B``. Total effects count a component's interactions with others, are never
negative, and work the same for every kernel, the Euclidean one included. We normalise them
to sum to 1. Component 0's weight has no coordinate of its own (its logit is held at 0), so
weights enter through components 1..K−1.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.simulator.pick_freeze import frozen_designs, jansen_indices


def total_effect_indices(
    function: Callable[[Tensor], Tensor],
    space: PolicySpace,
    *,
    n_samples: int = 256,
    seed: int = 0,
) -> Tensor:
    """Unnormalised total-effect indices of each mixture component.

    Args:
        function: maps ``n x d`` unit-cube vectors to ``n`` values.
        space: the policy space.
        n_samples: size N of each design; the cost is ``(K + 1) N`` evaluations.
        seed: seeds the Sobol scrambling.

    Returns:
        ``K`` indices ``S_k`` (0 for a component without free parameters, and all 0 for a
        function without variance).
    """
    d, K = space.dim, space.n_components
    sobol = torch.quasirandom.SobolEngine(2 * d, scramble=True, seed=seed)
    design = sobol.draw(n_samples, dtype=DTYPE).numpy()
    a, b = design[:, :d], design[:, d:]
    mixed = frozen_designs(a, b, space.coordinate_components().numpy(), K)  # K x N x d
    points = torch.from_numpy(np.concatenate([a, b, mixed.reshape(-1, d)]))
    values = function(points).detach().to(DTYPE).numpy()  # no gradients: m is only read
    f_a, f_b = values[:n_samples], values[n_samples : 2 * n_samples]
    total, _first = jansen_indices(f_a, f_b, values[2 * n_samples :].reshape(K, n_samples))
    return torch.from_numpy(np.nan_to_num(total, nan=0.0))


def normalise_relevance(indices: Tensor) -> Tensor:
    """Indices scaled to sum to 1; uniform when they are all 0 (a flat model)."""
    total = indices.clamp_min(0.0).sum()
    if not total > 0:
        return torch.full_like(indices, 1.0 / indices.numel())
    return indices.clamp_min(0.0) / total


def component_relevance(
    predict_mean: Callable[[Tensor], Tensor],
    space: PolicySpace,
    *,
    n_samples: int = 256,
    seed: int = 0,
) -> Tensor:
    """``K`` shares, summing to 1, of the posterior mean's variance owed to each component.

    Args:
        predict_mean: the fitted model's posterior mean, ``n x d`` -> ``n``.
        space: the policy space.
    """
    with torch.no_grad():
        indices = total_effect_indices(predict_mean, space, n_samples=n_samples, seed=seed)
    return normalise_relevance(indices)

"""A trust region for the acquisition (TuRBO, Eriksson et al. 2019), as a function of the data.

A study created with ``trust_region`` optimises its acquisition function only inside a box
around the incumbent (the best completed trial) instead of over the whole unit cube: in
spaces of many dimensions (K = 12 components, or a space around a demonstration) a global
GP spends rollouts on the corners, where it knows least. The box's side ``length`` (in
units of the cube) follows TuRBO-1's rule: it starts at ``initial_length``; after
``success_tolerance`` GP trials in a row that improved the incumbent it doubles (at most
``max_length``), after ``failure_tolerance`` in a row that did not it halves, and when it
falls below ``min_length`` the region *restarts* at ``initial_length`` (TuRBO-1 restarts
with a fresh design somewhere else; here the data are kept and the restart costs no rollout,
the box grows back around the incumbent and the GP's uncertainty elsewhere pulls the
search out of it if that is worth more).

The state is **replayed from the completed trials in trial order** at every ask, never
stored: a study's box is a function of its data (a restart of the service, another
replica, or a seeded study's reproducibility need nothing more). Only the trials after the
initial design count as successes or failures; an improvement must beat the incumbent by
``1e-3 · |incumbent|`` (TuRBO's threshold). With a kernel that has one lengthscale per
cube coordinate (``euclidean``) the box is stretched along the long lengthscales as in
TuRBO (``length · ℓ_i / (∏ ℓ)^(1/d)``); other kernels get a cube.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from gmmbo.client.schema import TrustRegionSpec
from gmmbo.service.bo.space import DTYPE

#: The relative improvement of the incumbent that counts as a success (TuRBO's 1e-3).
IMPROVEMENT = 1e-3


@dataclass(frozen=True)
class TrustRegion:
    """The box the next acquisition is optimised in.

    Attributes:
        length: its side in units of the unit cube (before the lengthscale stretch).
        centre: the incumbent's unit-cube point (``d``).
        centre_index: the incumbent's index among the completed trials.
        bounds: ``2 x d``: lower and upper corners, clipped to the cube.
        successes: GP trials in a row that improved the incumbent (since the last change).
        failures: GP trials in a row that did not.
        restarts: how often the region collapsed below ``min_length`` and restarted.
    """

    length: float
    centre: Tensor
    centre_index: int
    bounds: Tensor
    successes: int
    failures: int
    restarts: int


def failure_tolerance(spec: TrustRegionSpec, dim: int) -> int:
    """Failures in a row before the box halves: the spec's, else TuRBO-1's ``max(4, d)``."""
    return spec.failure_tolerance if spec.failure_tolerance is not None else max(4, dim)


def trust_region(
    spec: TrustRegionSpec,
    completed_x: Tensor,
    completed_y: Tensor,
    *,
    sign: float,
    n_initial: int,
    lengthscales: Tensor | None = None,
) -> TrustRegion:
    """The trust region after the study's completed trials, replayed in trial order.

    Args:
        spec: the study's ``trust_region`` settings.
        completed_x: ``n x d`` unit-cube points of the completed trials, by trial number.
        completed_y: ``n`` objective values, in the same order.
        sign: +1 to maximise, −1 to minimise.
        n_initial: the first ``n_initial`` completed trials are the design: they set the
            first incumbent and count neither as successes nor as failures.
        lengthscales: ``d`` per-coordinate lengthscales of the GP, or ``None`` (a cube).
    """
    n, dim = completed_x.shape
    if n == 0:
        raise ValueError("a trust region needs a completed trial")
    scores = (sign * completed_y).tolist()
    tolerance = failure_tolerance(spec, dim)
    length = spec.initial_length
    successes = failures = restarts = 0
    start = min(max(n_initial, 1), n)
    best = max(scores[:start])
    for score in scores[start:]:
        if score > best + IMPROVEMENT * abs(best):
            successes, failures = successes + 1, 0
        else:
            successes, failures = 0, failures + 1
        if successes >= spec.success_tolerance:
            length, successes = min(2.0 * length, spec.max_length), 0
        elif failures >= tolerance:
            length, failures = length / 2.0, 0
        if length < spec.min_length:
            length, restarts = spec.initial_length, restarts + 1
        best = max(best, score)
    index = max(range(n), key=lambda i: (scores[i], -i))  # the earliest of equal bests
    centre = completed_x[index]
    half = torch.full((dim,), length / 2.0, dtype=DTYPE)
    if lengthscales is not None and lengthscales.numel() == dim:
        weights = lengthscales.to(DTYPE).clamp_min(1e-12)
        half = half * weights / weights.log().mean().exp()  # geometric mean 1, as in TuRBO
    bounds = torch.stack([(centre - half).clamp(0.0, 1.0), (centre + half).clamp(0.0, 1.0)])
    return TrustRegion(length, centre.clone(), index, bounds, successes, failures, restarts)

"""Past an exact GP's useful size: a local subset of the trials (issue 13 part 3).

An exact GP on ``n`` trials costs ``O(n³)`` to fit and ``O(n)`` kernel evaluations (each of
``K²`` Gaussian products for the PPK kernels) per candidate of the acquisition search. On
the latency benchmark's space (K = 4, D = 3, d = 39) a cold ask costs about 1 s of CPU at
n = 200 and grows linearly from there, and an ``auto`` comparison of every candidate
kernel costs about a minute at n = 200 (docs/RESULTS.md §4). So above ``MAX_EXACT``
completed trials the study's GP is fitted and asked on a subset:

* the ``MAX_EXACT`` completed trials nearest to the best one (Euclidean distance in the unit
  cube; ties by trial order), kept in trial order, always including the best;
* the acquisition is optimised in the bounding box of that subset (intersected with the
  study's trust region where it has one): the model is trusted only where its data are, as
  in the local models of TuRBO (Eriksson et al. 2019, "Scalable global optimization via
  local Bayesian optimization"), here with the region's size set by the data instead of a
  success/failure schedule.

Why this and not inducing points (SGPR, SVGP in GPyTorch): it needs no new model, kernel
code path, fit or acquisition (every kernel, ``auto``'s LOO choice, the prepared posterior
and the Kriging believer work on the subset as they do on a small study), its cost is that
of an exact GP on ``MAX_EXACT`` points whatever ``n`` is, and it keeps the model exact where
the search is: late in a search the trials near the incumbent are the ones that decide the
next suggestion. What it gives up: trials far from the incumbent no longer inform the model,
which the box keeps the search from exploiting (outside the box the subset model would
revert to its prior). Its quality against the exact GP is measured in docs/RESULTS.md §4.

The subset is a function of the completed trials only, so a seeded study stays
reproducible. Multi-objective and constrained studies (``StudyData.outcomes``) always use
every trial.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

#: Completed trials above which a study's GP is fitted on the local subset.
MAX_EXACT = 200


@dataclass(frozen=True)
class TrainingSet:
    """The trials a study's GP is fitted on.

    Attributes:
        x: ``m x d`` unit-cube vectors; y: ``m`` values; yvar: ``m`` known noise variances
            or ``None``.
        indices: ``m`` positions of the subset in the completed trials (ascending), or
            ``None`` when every completed trial is used (``m = n``).
    """

    x: Tensor
    y: Tensor
    yvar: Tensor | None
    indices: Tensor | None = None

    @property
    def local(self) -> bool:
        """Whether this is a subset (the approximation is on)."""
        return self.indices is not None

    def box(self) -> Tensor:
        """``2 x d``: the subset's bounding box (lower row, upper row)."""
        return torch.stack([self.x.amin(0), self.x.amax(0)])


def training_set(
    x: Tensor, y: Tensor, yvar: Tensor | None, *, sign: float, max_exact: int | None
) -> TrainingSet:
    """Every completed trial, or above ``max_exact`` of them the local subset.

    Args:
        x: ``n x d`` unit-cube vectors of the completed trials, in trial order.
        y: ``n`` objective values; sign: +1 to maximise, −1 to minimise.
        yvar: ``n`` known noise variances, or ``None``.
        max_exact: the subset's size; ``None``: always every trial.
    """
    n = int(y.numel())
    if max_exact is None or n <= max_exact:
        return TrainingSet(x, y, yvar)
    best = int(torch.argmax(sign * y))  # the first of equal bests
    distance = ((x - x[best]) ** 2).sum(-1)
    nearest = torch.argsort(distance, stable=True)[:max_exact]
    indices = nearest.sort().values
    return TrainingSet(x[indices], y[indices], None if yvar is None else yvar[indices], indices)


__all__ = ["MAX_EXACT", "TrainingSet", "training_set"]

"""The ``trajectory`` kernel's feature map: each policy's GMR reference, and its scale.

``φ(θ) ∈ R^{P x C}``: the conditional mean of each output dimension at the ``P`` query
points (``gmmbo.service.bo.gmr``), and for sampled references their conditional standard
deviations (``C`` channels). The scale of each (window, channel) is a property of the space
alone (its spread over a fixed Sobol sample), so it is computed once per space and kept
(:func:`reference_statistics`); the kernel is in ``trajectory``.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import torch
from torch import Tensor

from gmmbo.service.bo.errors import InvalidSpaceError
from gmmbo.service.bo.gmr import GMRExecution, conditional_moments
from gmmbo.service.bo.space import DTYPE, PolicySpace

#: Size of the Sobol sample that fixes the feature scales (a property of the space, not of
#: the data, so the kernel means the same thing at every refit).
SCALE_SAMPLE = 256
#: Spaces whose statistics are kept (a service process sees a study's space at every ask).
STATISTICS_CACHE_SIZE = 64

_statistics: OrderedDict[str, tuple[Tensor, Tensor]] = OrderedDict()
_statistics_lock = threading.Lock()


def execution_of(space: PolicySpace) -> GMRExecution:
    """The space's declared GMR execution (``InvalidSpaceError`` naming ``space.gmr`` if none)."""
    if space.gmr is None:
        raise InvalidSpaceError(
            "the trajectory kernel needs the space's GMR execution", field="space.gmr"
        )
    return GMRExecution.from_spec(space.gmr, space.n_dims)


def reference_channels(space: PolicySpace, execution: GMRExecution, x: Tensor) -> Tensor:
    """``... x n x d`` unit-cube vectors -> ``... x n x P x C``: each policy's conditional
    mean at the query points, and for sampled references its standard deviation."""
    mean, std = conditional_moments(space.decode(x), execution, with_std=execution.sampled)
    return mean if std is None else torch.cat([mean, std], dim=-1)


def reference_statistics(space: PolicySpace, execution: GMRExecution) -> tuple[Tensor, Tensor]:
    """The features' mean (``P x C``) and spread (``W x C``) over a Sobol sample of ``space``.

    The spread is √12 × the RMS standard deviation over the window's points. A (window,
    output) the space cannot move (a fixed start, say) gets the largest spread of its output
    instead of 0, so its features stay finite and simply carry no information.

    Computed once per space (256 GMR evaluations) and kept, keyed by the space's content, so
    that every model built for a study, in the service or in its fit worker, reuses it. The
    returned tensors are shared: do not modify them.
    """
    key = space_key(space)
    with _statistics_lock:
        known = _statistics.get(key)
        if known is not None:
            _statistics.move_to_end(key)
            return known
    with torch.no_grad():
        u = space.sobol(SCALE_SAMPLE, seed=0)
        phi = reference_channels(space, execution, u)  # S x P x C
        var = phi.var(dim=0)  # P x C
        W = execution.n_windows
        sums = torch.zeros(W, var.shape[-1], dtype=DTYPE).index_add_(0, execution.windows, var)
        counts = torch.bincount(execution.windows, minlength=W).to(DTYPE).unsqueeze(-1)
        spread = (sums / counts).sqrt() * math.sqrt(12.0)
        ceiling = spread.max(dim=0, keepdim=True).values.clamp_min(1e-12)
        result = (phi.mean(dim=0), torch.where(spread > 1e-9 * ceiling, spread, ceiling))
    with _statistics_lock:
        _statistics[key] = result
        while len(_statistics) > STATISTICS_CACHE_SIZE:
            _statistics.popitem(last=False)
    return result


def space_key(space: PolicySpace) -> str:
    """Everything the feature statistics depend on: the space's layout, bounds and GMR."""
    tensors = (
        space.mean_low,
        space.mean_high,
        space.std_low,
        space.std_high,
        space.logit_low,
        space.logit_high,
        space.partial_low,
        space.partial_high,
    )
    return repr(
        (
            space.n_components,
            space.n_dims,
            space.covariance,
            space.weights,
            tuple(tuple(t.reshape(-1).tolist()) for t in tensors),
            None if space.gmr is None else space.gmr.model_dump_json(),
        )
    )

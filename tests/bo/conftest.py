"""Spaces the BO tests share."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from gmmbo.client.schema import GMRSpec, SpaceSpec
from gmmbo.service.bo.space import PolicySpace

# As in the server: one intra-op thread. The GP's tensors are small, and two threads on a
# 2-core machine cost more in synchronisation than they save (measured: 3 ms vs 43 ms for one
# marginal-likelihood step at n = 40).
torch.set_num_threads(1)


def make_space(
    *,
    n_components: int = 3,
    n_dims: int = 3,
    covariance: str = "full",
    weights: str = "learned",
    std_bounds: list[float] | None = None,
    time_indexed: bool = False,
    gmr: bool = True,
) -> PolicySpace:
    """A test space; with ``time_indexed`` dimension 0 is fixed at each component's time.

    With ``gmr`` (the default) the space declares GMR on dimension 0 over its range, so
    every kernel (``trajectory`` included) can be fitted on it.
    """
    if time_indexed:
        times = [k / max(1, n_components - 1) for k in range(n_components)]
        mean_bounds: list = [[[t, t]] + [[-1.0, 1.0]] * (n_dims - 1) for t in times]
    else:
        mean_bounds = [[-1.0, 1.0]] * n_dims
    spec = SpaceSpec(
        n_components=n_components,
        n_dims=n_dims,
        mean_bounds=mean_bounds,
        std_bounds=std_bounds or [0.1, 1.0],
        covariance=covariance,  # type: ignore[arg-type]
        weights=weights,  # type: ignore[arg-type]
        gmr=(
            GMRSpec.model_validate(
                {
                    "inputs": [0],
                    "grid": {"low": 0.0 if time_indexed else -1.0, "high": 1.0, "n": 21},
                }
            )
            if gmr and n_dims > 1
            else None
        ),
    )
    return PolicySpace.from_spec(spec)


SPACE_VARIANTS: list[dict[str, Any]] = [
    {"covariance": "full", "weights": "learned"},
    {"covariance": "diagonal", "weights": "equal"},
    {"covariance": "full", "weights": "equal", "time_indexed": True},
    {"covariance": "diagonal", "weights": "learned", "time_indexed": True, "n_dims": 2},
]


@pytest.fixture(params=SPACE_VARIANTS, ids=lambda v: "-".join(f"{k}={v[k]}" for k in v))
def space(request: pytest.FixtureRequest) -> PolicySpace:
    return make_space(**request.param)

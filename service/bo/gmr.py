"""Gaussian mixture regression in torch: the reference trajectory a GMM policy executes.

A robot runs a GMM policy by conditioning it on its input dimensions (time, say) and
following the conditional mean of the others. For a mixture ``Σ_k π_k N(z | μ_k, Σ_k)``
split into inputs ``i`` and outputs ``o``, the conditional mean at an input value ``t`` is::

    φ(t) = Σ_k h_k(t) (μ_k,o + Σ_k,oi Σ_k,ii⁻¹ (t − μ_k,i)),   h_k(t) ∝ π_k N(t | μ_k,i, Σ_k,ii)

with the responsibilities ``h_k`` a softmax of log densities (a time far from every
component does not underflow to 0/0). Everything here is differentiable in the unit-cube
vector, so the ``trajectory`` kernel's features can be optimised through by the
acquisition. ``gmmbo.simulator.gmr`` is the numpy twin that the simulator rolls out with; a test
checks that the two agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from gmmbo.client.schema import GMRSpec
from gmmbo.service.bo.space import DTYPE, GMMTensors

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class GMRExecution:
    """How a space's policies are executed (the wire ``SpaceSpec.gmr``, as tensors).

    Attributes:
        inputs: the ``I`` conditioning dimensions.
        outputs: the ``O`` output dimensions (every other dimension, in order).
        points: ``P x I`` query points, in execution order.
        windows: ``P`` window indices in ``0..W−1`` (consecutive runs of points).
        n_windows: ``W``.
        sampled: rollouts sample their reference from the conditional (not its mean).
    """

    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    points: Tensor
    windows: Tensor
    n_windows: int
    sampled: bool = False

    @classmethod
    def from_spec(cls, gmr: GMRSpec, n_dims: int) -> GMRExecution:
        points = torch.tensor(gmr.query_points(), dtype=DTYPE)
        P, W = points.shape[0], gmr.n_windows
        return cls(
            inputs=tuple(gmr.inputs),
            outputs=tuple(d for d in range(n_dims) if d not in gmr.inputs),
            points=points,
            windows=torch.arange(P) * W // P,
            n_windows=W,
            sampled=gmr.reference == "sampled",
        )

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])


def conditional_mean(gmm: GMMTensors, execution: GMRExecution) -> Tensor:
    """The GMR reference of a batch of GMMs at the execution's query points.

    Args:
        gmm: GMMs with batch shape ``batch`` (K components in D dimensions).
        execution: inputs, outputs and the ``P`` query points.

    Returns:
        ``batch x P x O``: the conditional mean of the outputs at every query point.
    """
    return conditional_moments(gmm, execution, with_std=False)[0]


def conditional_moments(
    gmm: GMMTensors, execution: GMRExecution, *, with_std: bool = True
) -> tuple[Tensor, Tensor | None]:
    """The conditional mean and (``with_std``) standard deviation of the outputs.

    The standard deviation is that of the whole conditional mixture, per output:
    ``√(Σ_k h_k (S_k,oo|i + m_k,o²) − φ_o²)`` with ``S_k,oo|i = Σ_k,oo − Σ_k,oi Σ_k,ii⁻¹ Σ_k,io``.

    Returns:
        Two ``batch x P x O`` tensors (the second ``None`` without ``with_std``).
    """
    inputs, outputs = list(execution.inputs), list(execution.outputs)
    t = execution.points.to(gmm.means)  # P x I
    mu_i = gmm.means[..., inputs]  # batch x K x I
    mu_o = gmm.means[..., outputs]  # batch x K x O
    diff = t[:, None, :] - mu_i.unsqueeze(-3)  # batch x P x K x I
    I = len(inputs)
    if gmm.corr_cholesky is None:
        var_i = gmm.stds[..., inputs] ** 2  # batch x K x I
        maha = (diff**2 / var_i.unsqueeze(-3)).sum(-1)  # batch x P x K
        log_det = var_i.log().sum(-1).unsqueeze(-2)  # batch x 1 x K
        means = mu_o.unsqueeze(-3).expand(*diff.shape[:-1], len(outputs))
        within = (gmm.stds[..., outputs] ** 2).unsqueeze(-3)  # batch x 1 x K x O
    else:
        cov = gmm.covariances  # batch x K x D x D
        cov_ii = cov[..., inputs, :][..., inputs]  # batch x K x I x I
        cov_oi = cov[..., outputs, :][..., inputs]  # batch x K x O x I
        chol = torch.linalg.cholesky(cov_ii)  # batch x K x I x I
        # Solve L z = diff for every query point: move P next to the matrix dimensions.
        rhs = diff.movedim(-3, -1)  # batch x K x I x P
        z = torch.linalg.solve_triangular(chol, rhs, upper=False)  # batch x K x I x P
        maha = (z**2).sum(-2).transpose(-1, -2)  # batch x P x K
        log_det = 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1).unsqueeze(-2)
        # Σ_oi Σ_ii⁻¹ diff = Σ_oi L⁻ᵀ z.
        w = torch.linalg.solve_triangular(chol.transpose(-1, -2), z, upper=True)  # ... I x P
        slope = (cov_oi @ w).movedim(-1, -3)  # batch x P x K x O
        means = mu_o.unsqueeze(-3) + slope
        within = None
        if with_std:
            # diag(Σ_oi Σ_ii⁻¹ Σ_io) = |L⁻¹ Σ_io|² per output.
            proj = torch.linalg.solve_triangular(chol, cov_oi.transpose(-1, -2), upper=False)
            explained = (proj**2).sum(-2)  # batch x K x O
            within = (cov[..., outputs, outputs] - explained).clamp_min(0.0).unsqueeze(-3)
    log_density = -0.5 * (maha + log_det + I * LOG_2PI)  # batch x P x K
    h = torch.softmax(gmm.log_weights.unsqueeze(-2) + log_density, dim=-1).unsqueeze(-1)
    mean = (h * means).sum(-2)  # batch x P x O
    if not with_std:
        return mean, None
    assert within is not None
    second = (h * (within + means**2)).sum(-2)
    # A floor keeps the square root differentiable where the conditional is a point.
    return mean, (second - mean**2).clamp_min(1e-18).sqrt()

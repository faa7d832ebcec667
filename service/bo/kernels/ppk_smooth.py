"""The ``ppk-smooth`` kernel: the probability product kernel seen through a Gaussian bandwidth.

Eq. 2's distance compares GMM densities pointwise, so it counts every parameter that moves a
density, including the standard deviations a GMR reference ignores, and it saturates once two
components are a few σ apart. Convolving both densities with a Gaussian ``N(0, Λ)`` (a
maximum mean discrepancy with a Gaussian kernel of bandwidth Λ) smooths both effects::

    ⟨θ, θ'⟩_Λ = Σ_k Σ_k' π_k π'_k' N(μ_k | μ'_k', Σ_k + Σ'_k' + Λ)
    d²_Λ(θ, θ') = (⟨θ,θ⟩_Λ + ⟨θ',θ'⟩_Λ − 2 ⟨θ,θ'⟩_Λ) / N(0 | 0, 2 Σ_ref + Λ)
    k(θ, θ') = exp(−d²_Λ / (2 λ²))

``Λ = diag(b_1², …, b_D²)`` is learned, one bandwidth per dimension. Λ → 0 is eq. 2 (with the
same normalisation as ``gmm``: a single component of reference width has ``⟨θ,θ⟩ = 1``); the
normalising constant plays the part of the ``|2πΛ|^½`` factor of an MMD and keeps ``λ``
meaningful for every Λ. Each ``⟨·,·⟩_Λ`` is an L2 inner product of the smoothed densities,
so ``d_Λ`` is a Hilbert-space distance and the kernel is positive definite for every Λ and λ.

Stateless: ``forward`` is a pure function of its inputs and hyperparameters (the pair terms
depend on Λ, so there is nothing to reuse between marginal-likelihood steps anyway).
"""

from __future__ import annotations

from typing import Any

import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior
from torch import Tensor

from gmmbo.service.bo.kernels.ppk import (
    LOG_2PI,
    expand_pairs,
    solve_pair_covariances,
    take_points,
    upper_pairs,
)
from gmmbo.service.bo.space import DTYPE, GMMTensors, PolicySpace


class SmoothedProbabilityProductKernel(Kernel):
    """RBF on the smoothed probability-product distance between GMM policies.

    Inputs are unit-cube vectors of ``space`` (``... x n x d``). Wrap it in a ``ScaleKernel``.

    Hyperparameters:
        ``lengthscale`` (λ, ``1 x 1``): the distance lengthscale; prior LogNormal(0, 1).
        ``bandwidth`` (b, ``D``): the smoothing standard deviation of each dimension, in that
        dimension's units; prior LogNormal(log b_ref,d, 1) with ``b_ref,d`` a quarter of the
        dimension's widest mean range (its reference std where the means are fixed),
        constrained to ``[b_ref,d / 100, 100 b_ref,d]``.
    """

    has_lengthscale = True

    def __init__(self, space: PolicySpace, **kwargs: Any) -> None:
        super().__init__(
            lengthscale_prior=LogNormalPrior(loc=0.0, scale=1.0),
            lengthscale_constraint=GreaterThan(1e-4, transform=None, initial_value=1.0),
            **kwargs,
        )
        self.space = space
        reference = bandwidth_reference(space)  # D
        self.register_buffer("reference_var", reference_std(space) ** 2)  # D
        self.register_parameter(
            "raw_bandwidth", torch.nn.Parameter(torch.zeros(space.n_dims, dtype=DTYPE))
        )
        self.register_constraint(
            "raw_bandwidth", Interval(reference / 100.0, reference * 100.0, initial_value=reference)
        )
        self.register_prior(
            "bandwidth_prior",
            LogNormalPrior(loc=reference.log(), scale=torch.ones_like(reference)),
            lambda m: m.bandwidth,
            lambda m, v: m._set_bandwidth(v),
        )
        self._set_bandwidth(reference)

    @property
    def bandwidth(self) -> Tensor:
        """``D``: the smoothing standard deviation of each dimension."""
        return self.raw_bandwidth_constraint.transform(self.raw_bandwidth)

    def _set_bandwidth(self, value: Tensor | float) -> None:
        value = torch.as_tensor(value).to(self.raw_bandwidth).expand_as(self.raw_bandwidth)
        self.initialize(raw_bandwidth=self.raw_bandwidth_constraint.inverse_transform(value))

    def squared_distance(self, x1: Tensor, x2: Tensor, diag: bool = False) -> Tensor:
        """Normalised ``d²_Λ``: ``... x n x m`` (or ``... x n`` with ``diag``)."""
        smoothing = self.bandwidth**2  # D
        a, b = self.space.decode(x1), self.space.decode(x2)
        log_aa = smoothed_log_inner(a, a, smoothing)  # ... x n
        log_bb = log_aa if x1 is x2 else smoothed_log_inner(b, b, smoothing)
        log_norm = -0.5 * (
            LOG_2PI * self.space.n_dims + (2 * self.reference_var + smoothing).log().sum()
        )
        if diag:
            log_ab = smoothed_log_inner(a, b, smoothing)
            d2 = log_aa.exp() + log_bb.exp() - 2.0 * log_ab.exp()
        elif x1 is x2 and x1.dim() == 2:
            # A Gram matrix (every marginal-likelihood step): d² is symmetric with a zero
            # diagonal, so only the pairs i < j are computed, then mirrored.
            n = x1.shape[0]
            i, j = upper_pairs(n, device=x1.device)
            log_ij = smoothed_log_inner(take_points(a, i), take_points(a, j), smoothing)
            upper = log_aa.exp()[i] + log_aa.exp()[j] - 2.0 * log_ij.exp()
            d2 = torch.zeros(n, n, dtype=upper.dtype, device=upper.device)
            d2 = d2.index_put((i, j), upper).index_put((j, i), upper)
        else:
            a_rows, b_cols = expand_pairs(a, -1), expand_pairs(b, -2)
            log_ab = smoothed_log_inner(a_rows, b_cols, smoothing)  # ... x n x m
            d2 = log_aa.exp().unsqueeze(-1) + log_bb.exp().unsqueeze(-2) - 2.0 * log_ab.exp()
        return (d2 / log_norm.exp()).clamp_min(0.0)

    def forward(
        self,
        x1: Tensor,
        x2: Tensor,
        diag: bool = False,
        last_dim_is_batch: bool = False,
        **params: Any,
    ) -> Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("SmoothedProbabilityProductKernel has no batch mode")
        d2 = self.squared_distance(x1, x2, diag=diag)
        if not diag and x1.shape == x2.shape and torch.equal(x1, x2):
            # Exactly 0 on the diagonal (round-off would leave ~1e-16 there).
            eye = torch.eye(d2.shape[-1], dtype=torch.bool, device=d2.device)
            d2 = d2.masked_fill(eye, 0.0)
        lengthscale = self.lengthscale  # 1 x 1
        if diag:
            lengthscale = lengthscale.squeeze(-1)
        return torch.exp(-0.5 * d2 / lengthscale**2)


def smoothed_log_inner(a: GMMTensors, b: GMMTensors, smoothing: Tensor) -> Tensor:
    """``log ⟨a, b⟩_Λ`` for GMMs whose batch shapes broadcast; ``smoothing`` is diag(Λ), ``D``.

    Returns:
        The broadcast batch shape.
    """
    mu_a = a.means.unsqueeze(-2)  # ... x K x 1 x D
    mu_b = b.means.unsqueeze(-3)  # ... x 1 x K' x D
    D = a.means.shape[-1]
    if a.corr_cholesky is None and b.corr_cholesky is None:
        var = (a.stds**2).unsqueeze(-2) + (b.stds**2).unsqueeze(-3) + smoothing
        log_det = var.log().sum(-1)
        maha = ((mu_a - mu_b) ** 2 / var).sum(-1)
    else:
        cov_a = a.covariances.unsqueeze(-3)  # ... x K x 1 x D x D
        cov_b = (b.covariances + torch.diag_embed(smoothing.expand(D))).unsqueeze(-4)
        log_det, aa, bb, ab = solve_pair_covariances(cov_a, cov_b, mu_a, mu_b)
        maha = (aa + bb - 2.0 * ab).clamp_min(0.0)
    log_w = a.log_weights.unsqueeze(-1) + b.log_weights.unsqueeze(-2)
    log_n = log_w - 0.5 * (D * LOG_2PI + log_det + maha)
    return torch.logsumexp(log_n.flatten(-2), dim=-1)


def reference_std(space: PolicySpace) -> Tensor:
    """``D``: the geometric mean of each dimension's std bounds (σ_ref)."""
    return torch.exp(0.5 * (space.std_low.log() + space.std_high.log()))


def bandwidth_reference(space: PolicySpace) -> Tensor:
    """``D``: a quarter of each dimension's widest mean range, or σ_ref where means are fixed."""
    span = (space.mean_high - space.mean_low).max(dim=0).values  # D
    return torch.where(span > 0, span / 4.0, reference_std(space)).to(DTYPE)

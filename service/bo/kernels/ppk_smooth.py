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

Stateless: ``forward`` is a pure function of its inputs and hyperparameters. The pair terms
depend on Λ, so between marginal-likelihood steps only the decoded training policies and
their pairs can be reused: they are handed in (``terms``, a
:class:`~gmmbo.service.bo.kernels.terms.DecodedTerms`). An acquisition search, during which Λ
does not change, also reuses the training side's smoothed covariances and self products
(:meth:`SmoothedProbabilityProductKernel.prepared_cross`), and for full covariances
evaluates ``k(x, X)`` as one autograd function with its gradient in closed form
(:class:`~gmmbo.service.bo.kernels.ppk_math.SmoothedCrossKernel`: the same values, a third
of the operations of autograd over the unrolled products).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior
from torch import Tensor

from gmmbo.service.bo.kernels.ppk_math import (
    LOG_2PI,
    ONE_PASS_MAX_POINTS,
    SmoothedSide,
    concat_sides,
    expand_pairs,
    log_inner_from_sums,
    side_points,
    smoothed_cross_kernel,
    smoothed_cross_side,
    smoothed_log_inner,
    smoothed_log_inner_side,
    smoothed_side,
    take_points,
    upper_pairs,
)
from gmmbo.service.bo.kernels.terms import DecodedTerms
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

    Args:
        terms: the training policies decoded (``DecodedTerms``), used wherever the kernel is
            evaluated on exactly those points; the result is the same without them.
    """

    has_lengthscale = True

    def __init__(
        self, space: PolicySpace, *, terms: DecodedTerms | None = None, **kwargs: Any
    ) -> None:
        super().__init__(
            lengthscale_prior=LogNormalPrior(loc=0.0, scale=1.0),
            lengthscale_constraint=GreaterThan(1e-4, transform=None, initial_value=1.0),
            **kwargs,
        )
        self.space = space
        self.terms = terms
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

    def _log_norm(self, smoothing: Tensor) -> Tensor:
        return -0.5 * (
            LOG_2PI * self.space.n_dims + (2 * self.reference_var + smoothing).log().sum()
        )

    def squared_distance(self, x1: Tensor, x2: Tensor, diag: bool = False) -> Tensor:
        """Normalised ``d²_Λ``: ``... x n x m`` (or ``... x n`` with ``diag``)."""
        smoothing = self.bandwidth**2  # D
        terms = self.terms
        if terms is not None and not diag and terms.covers(x2):
            if x1 is x2 or terms.covers(x1):
                # The training Gram matrix (every marginal-likelihood step).
                log_aa = log_inner_from_sums(terms.selves, smoothing)
                log_ij = log_inner_from_sums(terms.pairs, smoothing)
                d2 = _mirror(log_aa.exp(), log_ij.exp(), terms.rows, terms.cols, x1.shape[:-2])
                return (d2 / self._log_norm(smoothing).exp()).clamp_min(0.0)
            b = smoothed_side(terms.decoded, smoothing)
            log_bb = smoothed_log_inner_side(terms.decoded, b)
            d2 = _cross_d2(self.space.decode(x1), b, log_bb.exp(), smoothing)
            return (d2 / self._log_norm(smoothing).exp()).clamp_min(0.0)
        a = self.space.decode(x1)
        same = x1 is x2
        b_gmm = a if same else self.space.decode(x2)
        log_aa = smoothed_log_inner(a, a, smoothing)  # ... x n
        log_bb = log_aa if same else smoothed_log_inner(b_gmm, b_gmm, smoothing)
        if diag:
            log_ab = smoothed_log_inner(a, b_gmm, smoothing)
            d2 = log_aa.exp() + log_bb.exp() - 2.0 * log_ab.exp()
        elif same and x1.dim() == 2:
            # A Gram matrix: d² is symmetric with a zero diagonal, so only the pairs i < j are
            # computed, then mirrored.
            i, j = upper_pairs(x1.shape[0], device=x1.device)
            log_ij = smoothed_log_inner(take_points(a, i), take_points(a, j), smoothing)
            d2 = _mirror(log_aa.exp(), log_ij.exp(), i, j, x1.shape[:-2])
        else:
            a_rows, b_cols = expand_pairs(a, -1), expand_pairs(b_gmm, -2)
            log_ab = smoothed_log_inner(a_rows, b_cols, smoothing)  # ... x n x m
            d2 = log_aa.exp().unsqueeze(-1) + log_bb.exp().unsqueeze(-2) - 2.0 * log_ab.exp()
        return (d2 / self._log_norm(smoothing).exp()).clamp_min(0.0)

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
        return self._rbf(d2, diag)

    def _rbf(self, d2: Tensor, diag: bool) -> Tensor:
        lengthscale = self.lengthscale  # 1 x 1
        if diag:
            lengthscale = lengthscale.squeeze(-1)
        return torch.exp(-0.5 * d2 / lengthscale**2)

    def prepared_cross(
        self, train_x: Tensor, *, outputscale: Tensor | None = None
    ) -> Callable[[Tensor], Tensor]:
        """``x -> k(x, train_x)`` (``m x d`` -> ``m x n``, ``m`` new points) with the training
        side (decoded, its covariances smoothed by Λ, its self products) computed once, for an
        acquisition search (during which the hyperparameters do not change). Differentiable
        in ``x``, not in the hyperparameters. With ``outputscale`` (``()``), ``k`` times it
        (a ``ScaleKernel``'s ``k``: inside the closed-form cross kernel, one autograd node
        fewer).
        """
        terms = self.terms
        decoded = terms.decoded if terms is not None and terms.covers(train_x) else None
        with torch.no_grad():
            if decoded is None:
                decoded = self.space.decode(train_x.detach())
            smoothing = (self.bandwidth**2).detach().clone()
            b = smoothed_side(decoded, smoothing)
            self_b = smoothed_log_inner_side(decoded, b).exp()
            norm = self._log_norm(smoothing).exp()
            lengthscale = self.lengthscale.detach().clone()

        if b.diagonal:

            def cross(x: Tensor) -> Tensor:
                d2 = (_cross_d2(self.space.decode(x), b, self_b, smoothing) / norm).clamp_min(0.0)
                k = torch.exp(-0.5 * d2 / lengthscale**2)
                return k if outputscale is None else outputscale * k

            return cross
        side = smoothed_cross_side(
            b, self_b, smoothing, float(norm), float(lengthscale), outputscale
        )
        return lambda x: smoothed_cross_kernel(self.space.decode(x), side)


def _cross_d2(a: GMMTensors, b: SmoothedSide, self_b: Tensor, smoothing: Tensor) -> Tensor:
    """Unnormalised ``d²_Λ`` of new points ``a`` (``... x m``) against a known side ``b``
    (``n``, bandwidth added, self products ``self_b``): ``... x m x n``.

    Up to ``ONE_PASS_MAX_POINTS`` new points, their self products come out of the same pass
    as the cross products (``a`` against ``[b; a]``): per-operation overhead, not arithmetic,
    dominates at acquisition sizes.
    """
    n = b.means.shape[-3]
    if a.means.shape[-3] <= ONE_PASS_MAX_POINTS:
        both = concat_sides(b, smoothed_side(a, smoothing))
        log_all = smoothed_log_inner_side(expand_pairs(a, -1), side_points(both, -2))
        log_ab = log_all[..., :n]  # ... x m x n
        log_aa = torch.diagonal(log_all[..., n:], dim1=-2, dim2=-1)  # ... x m
    else:
        log_ab = smoothed_log_inner_side(expand_pairs(a, -1), side_points(b, -2))
        log_aa = smoothed_log_inner_side(a, smoothed_side(a, smoothing))
    return log_aa.exp().unsqueeze(-1) + self_b.unsqueeze(-2) - 2.0 * log_ab.exp()


def _mirror(
    self_products: Tensor, pairs: Tensor, rows: Tensor, cols: Tensor, batch: torch.Size
) -> Tensor:
    """The symmetric ``batch x n x n`` d² (zero diagonal) from each point's self product
    (``n``) and the products of the pairs ``(rows, cols)`` (``P``)."""
    n = self_products.shape[-1]
    upper = self_products[rows] + self_products[cols] - 2.0 * pairs
    d2 = torch.zeros(n, n, dtype=upper.dtype, device=upper.device)
    d2 = d2.index_put((rows, cols), upper).index_put((cols, rows), upper)
    return d2.expand(*batch, n, n) if len(batch) else d2


def reference_std(space: PolicySpace) -> Tensor:
    """``D``: the geometric mean of each dimension's std bounds (σ_ref), over components."""
    return space.reference_log_std.exp()


def bandwidth_reference(space: PolicySpace) -> Tensor:
    """``D``: a quarter of each dimension's widest mean range, or σ_ref where means are fixed."""
    span = (space.mean_high - space.mean_low).max(dim=0).values  # D
    return torch.where(span > 0, span / 4.0, reference_std(space)).to(DTYPE)

"""The probability product kernel between GMM policies (the paper's eqs. 2–4).

``k = exp(−d² / (2λ²))`` on eq. 2's distance between the policies' densities, optionally
with eq. 4's per-component lengthscales: positive definite for every λ, since d is a
Hilbert-space distance (Schoenberg), unlike RBFs on KL-based divergences; the ARD variant is
the plain kernel applied to transformed GMMs, so it stays positive definite for every ℓ. The
closed forms are in ``ppk_math``; what can be computed once per training set is in ``terms``.

Stateless: ``forward`` is a pure function of its inputs and hyperparameters. The training
set's pair terms are an explicit, immutable object the caller builds and hands in
(``terms``); the kernel uses them where its inputs are those points, and computes everything
itself elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior, Prior
from torch import Tensor

from gmmbo.service.bo.kernels.ppk_math import (
    DistanceTerms,
    distance_from_terms,
    distance_terms,
    log_inner_from_terms,
    pair_terms,
    reference_log_norm,
    squared_ppk_distance,
)
from gmmbo.service.bo.kernels.terms import PPKTerms
from gmmbo.service.bo.space import PolicySpace

__all__ = ["ProbabilityProductKernel", "component_lengthscale_reference", "squared_ppk_distance"]


class ProbabilityProductKernel(Kernel):
    r"""RBF on the probability-product distance between GMM policies (eqs. 2–4).

    ``k(θ, θ') = exp(−d²(θ, θ') / (2λ²))`` with d² normalised as the module docstring says.
    Wrap it in a ``ScaleKernel`` for an output scale. Inputs are the unit-cube vectors of a
    :class:`~gmmbo.service.bo.space.PolicySpace`, so it drops into BoTorch's ``SingleTaskGP``::

        space = PolicySpace.from_spec(spec)
        covar = ScaleKernel(ProbabilityProductKernel(space, ard=True))
        gp = SingleTaskGP(train_X, train_Y, covar_module=covar)

    Hyperparameters:
        ``lengthscale`` (λ, shape ``batch_shape x 1 x 1``): the distance lengthscale; prior
        LogNormal(0, 1).
        ``component_lengthscale`` (ℓ_k, shape ``batch_shape x K``, ``ard=True`` only): eq. 4's
        per-component lengthscales. ℓ_k = 1 is the plain kernel. They do **not** read like
        ordinary ARD lengthscales: a component's mean stops mattering both as ℓ_k → ∞ (its
        means collapse together) and as ℓ_k → 0 (its overlaps vanish and its share of d²
        becomes a constant, like a nugget). Report which component matters with
        :func:`gmmbo.service.bo.relevance.component_relevance`, not with these. The prior is
        LogNormal(log ℓ_ref, 1) with ``ℓ_ref = median(mean range) / (2√2 σ_ref)``: the
        lengthscale at which a component's own overlap spans about half its mean box, where
        the kernel is neither saturated nor flat in that component. A constraint keeps ℓ_k
        within ``[ℓ_ref / 100, 100 ℓ_ref]``, away from the two degenerate extremes.

    Args:
        terms: the training policies' pair terms (:class:`~gmmbo.service.bo.kernels.terms.
            PPKTerms`), used wherever the kernel is evaluated on exactly those points (the
            Gram matrix of a fit, the cross covariance of an acquisition search); the result
            is the same without them, only slower.

    Reference: the paper in ``shared/paper`` (eqs. 1–4); Jebara, Kondor & Howard, "Probability
    product kernels", JMLR 2004.
    """

    has_lengthscale = True

    def __init__(
        self,
        space: PolicySpace,
        *,
        ard: bool = False,
        lengthscale_prior: Prior | None = None,
        component_lengthscale_prior: Prior | None = None,
        terms: PPKTerms | None = None,
        **kwargs: Any,
    ) -> None:
        if lengthscale_prior is None:
            lengthscale_prior = LogNormalPrior(loc=0.0, scale=1.0)
        super().__init__(
            lengthscale_prior=lengthscale_prior,
            lengthscale_constraint=GreaterThan(1e-4, transform=None, initial_value=1.0),
            **kwargs,
        )
        self.space = space
        self.ard = ard
        self._log_norm = reference_log_norm(space)
        self.terms = terms
        if ard:
            reference = component_lengthscale_reference(space)
            if component_lengthscale_prior is None:
                component_lengthscale_prior = LogNormalPrior(loc=math.log(reference), scale=1.0)
            self.register_parameter(
                "raw_component_lengthscale",
                torch.nn.Parameter(torch.zeros(*self.batch_shape, space.n_components)),
            )
            self.register_constraint(
                "raw_component_lengthscale",
                Interval(reference / 100.0, reference * 100.0, initial_value=reference),
            )
            self.register_prior(
                "component_lengthscale_prior",
                component_lengthscale_prior,
                lambda m: m.component_lengthscale,
                lambda m, v: m._set_component_lengthscale(v),
            )
            self._set_component_lengthscale(reference)

    @property
    def component_lengthscale(self) -> Tensor:
        """``batch_shape x K``: eq. 4's ℓ_k."""
        return self.raw_component_lengthscale_constraint.transform(self.raw_component_lengthscale)

    @component_lengthscale.setter
    def component_lengthscale(self, value: Tensor | float) -> None:
        self._set_component_lengthscale(value)

    def _set_component_lengthscale(self, value: Tensor | float) -> None:
        value = (
            torch.as_tensor(value)
            .to(self.raw_component_lengthscale)
            .expand_as(self.raw_component_lengthscale)
        )
        self.initialize(
            raw_component_lengthscale=self.raw_component_lengthscale_constraint.inverse_transform(
                value
            )
        )

    def _distance_terms(self, x1: Tensor, x2: Tensor, diag: bool) -> DistanceTerms:
        terms = self.terms
        if terms is not None and not diag and terms.covers(x2):
            if x1 is x2 or terms.covers(x1):
                return terms.gram  # the training Gram matrix (every marginal-likelihood step)
            # New points against the training set (an acquisition search, a posterior).
            known = (terms.decoded, terms.self_terms)
            return distance_terms(self.space, x1, x2, known_b=known)
        return distance_terms(self.space, x1, x2, diag=diag)

    def forward(
        self,
        x1: Tensor,
        x2: Tensor,
        diag: bool = False,
        last_dim_is_batch: bool = False,
        **params: Any,
    ) -> Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("ProbabilityProductKernel has no last_dim_is_batch mode")
        if x1.shape[-2] == 1 and x1.shape == x2.shape and torch.equal(x1, x2):
            # One policy with itself (a posterior variance at a candidate): d² is 0 by
            # definition, so k = 1; skipping the terms saves a third of each acquisition
            # step. The zero term keeps the result in the graph (its gradient is 0).
            ones = 1.0 + 0.0 * x1[..., :1].sum(-1, keepdim=True)  # batch x 1 x 1
            return ones.squeeze(-1) if diag else ones
        terms = self._distance_terms(x1, x2, diag)
        # Without ℓ_k the training Gram's d² depends on the inputs only: the terms hold it.
        plain = None if self.ard else self._plain_gram(terms)
        if plain is not None:
            d2 = plain
        else:
            mean_scale = 1.0 / self.component_lengthscale if self.ard else None
            d2 = distance_from_terms(terms, log_norm=self._log_norm, mean_scale=mean_scale)
        return self._rbf(d2, diag)

    def _plain_gram(self, terms: DistanceTerms) -> Tensor | None:
        """The training Gram's d² at ℓ = 1 (``gmm``), if ``terms`` are the training Gram's."""
        own = self.terms
        return own.plain_d2 if own is not None and terms is own.gram else None

    def _rbf(self, d2: Tensor, diag: bool) -> Tensor:
        lengthscale = self.lengthscale  # batch_shape x 1 x 1
        if diag:
            lengthscale = lengthscale.squeeze(-1)
        return torch.exp(-0.5 * d2 / lengthscale**2)

    def prepared_cross(self, train_x: Tensor) -> Callable[[Tensor], Tensor]:
        """``x -> k(x, train_x)`` (``m x d`` -> ``m x n``, ``m`` new points) with the training
        side's self products at the current lengthscales computed once, for an acquisition
        search (during which the hyperparameters do not change). Differentiable in ``x``,
        not in the hyperparameters.
        """
        terms = self.terms
        with torch.no_grad():
            if terms is not None and terms.covers(train_x):
                known, train = (terms.decoded, terms.self_terms), terms.x
            else:  # no terms of these points: decode them and their self terms only
                train = train_x.detach()
                decoded = self.space.decode(train)
                known = (decoded, pair_terms(decoded, decoded))
            scale = (1.0 / self.component_lengthscale).detach().clone() if self.ard else None
            point_scale = None if scale is None else scale.unsqueeze(-2)
            self_b = (
                log_inner_from_terms(known[1], point_scale, point_scale) - self._log_norm
            ).exp()
            lengthscale = self.lengthscale.detach().clone()

        def cross(x: Tensor) -> Tensor:
            pairs = distance_terms(self.space, x, train, known_b=known)
            d2 = distance_from_terms(
                pairs, log_norm=self._log_norm, mean_scale=scale, self_b=self_b
            )
            return torch.exp(-0.5 * d2 / lengthscale**2)

        return cross


def component_lengthscale_reference(space: PolicySpace) -> float:
    """``ℓ_ref = median(free mean range) / (2√2 σ_ref)``, at least 1e-2 (see the kernel doc)."""
    span = space.mean_high - space.mean_low
    free = span[span > 0]
    if free.numel() == 0:
        return 1.0
    sigma_ref = space.reference_log_std.exp().mean()
    return max(float(free.median() / (2.0 * math.sqrt(2.0) * sigma_ref)), 1e-2)

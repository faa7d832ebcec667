"""The ``trajectory`` kernel: policies compared by the reference trajectory they execute.

With a fixed controller and deterministic rollouts, a cost depends on a GMM policy θ only
through the reference that Gaussian mixture regression makes of it: the conditional mean of
the output dimensions at the query points, ``φ(θ) ∈ R^{P x O}`` (``gmmbo.service.bo.gmr``). The
kernel is a Matérn-5/2 on those features::

    r²(θ, θ') = Σ_w Σ_o  (1 / (n_w ℓ_{w,o}²)) Σ_{p ∈ w} (φ_{p,o}(θ) − φ_{p,o}(θ'))² / s_{w,o}²
    k(θ, θ') = (1 + √5 r + 5/3 r²) exp(−√5 r)

with one lengthscale ``ℓ_{w,o}`` per window of consecutive query points ``w`` (``n_w``
points) and output dimension ``o``: ARD over time, so a fitted model can ignore the parts of
the motion the cost does not see. A single lengthscale over the whole trajectory fails
(FACTS: held-out R² 0.16 against 0.94 with four windows on the default task).

Scale: ``s_{w,o}`` is the root-mean-square spread of ``φ_{p,o}`` over a fixed Sobol sample of
the space, times √12, so that random policies differ in each (window, output) about as much
as random points of a unit interval do; the lengthscales then get BoTorch's dimension-scaled
LogNormal prior (Hvarfner et al. 2024) with ``W × O`` dimensions, as the ``euclidean`` kernel
does on the unit cube.

It is positive semi-definite (a Matérn on a feature map), not definite: two policies with
the same reference correlate fully, which is the point; the GP's noise term keeps the Gram
matrix invertible. Stateless: ``forward`` is a pure function of its inputs and the
hyperparameters. The feature map and its per-space scale are in ``trajectory_features``; the
training policies' features can be handed in precomputed (``terms``, see ``terms``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior
from torch import Tensor

from gmmbo.service.bo.kernels.terms import FeatureTerms
from gmmbo.service.bo.kernels.trajectory_features import (
    execution_of,
    reference_channels,
    reference_statistics,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace

SQRT5 = math.sqrt(5.0)


class TrajectoryKernel(Kernel):
    """Matérn-5/2 with ARD over (window, output) on the GMR reference of each policy.

    Inputs are unit-cube vectors of ``space`` (``... x n x d``); the space must declare its
    GMR execution (``SpaceSpec.gmr``). Wrap it in a ``ScaleKernel`` for an output scale.

    Hyperparameters:
        ``lengthscale``: ``1 x (W·C)``, ordered window-major (``w * C + c``); the channels
        are the ``O`` outputs' conditional means, then (``reference: "sampled"``) their
        conditional standard deviations.

    Args:
        terms: the training policies' reference channels (``FeatureTerms``), used wherever
            the kernel is evaluated on exactly those points; the result is the same without.
    """

    def __init__(
        self, space: PolicySpace, *, terms: FeatureTerms | None = None, **kwargs: Any
    ) -> None:
        execution = execution_of(space)
        # Channels: the conditional mean of each output, and for sampled references its
        # standard deviation too (how far a rollout's reference strays from the mean).
        n_channels = len(execution.outputs) * (2 if execution.sampled else 1)
        n_features = execution.n_windows * n_channels
        super().__init__(**kwargs)
        # Our own lengthscale parameter: GPyTorch's (``ard_num_dims``) would insist that the
        # inputs have one column per lengthscale, and ours act on the features instead.
        median = math.exp(math.sqrt(2.0) + 0.5 * math.log(n_features))
        self.register_parameter(
            "raw_window_lengthscale", torch.nn.Parameter(torch.zeros(1, n_features, dtype=DTYPE))
        )
        self.register_constraint(
            "raw_window_lengthscale", GreaterThan(2.5e-2, transform=None, initial_value=median)
        )
        self.register_prior(
            "window_lengthscale_prior",
            LogNormalPrior(loc=math.log(median), scale=math.sqrt(3.0)),
            lambda m: m.lengthscale,
            lambda m, v: m._set_lengthscale(v),
        )
        self._set_lengthscale(median)
        self.space = space
        self.execution = execution
        self.terms = terms
        # Each feature (p, c) carries 1 / (√n_w s_{w,c}); its lengthscale index is w * C + c.
        W, C = execution.n_windows, n_channels
        counts = torch.bincount(execution.windows, minlength=W).to(DTYPE)  # W
        centre, spread = reference_statistics(space, execution)  # P x C, W x C
        weight = 1.0 / (counts.sqrt().unsqueeze(-1) * spread)  # W x C
        # Centred features: the squared distance's expansion loses no digits to the offset.
        self.register_buffer("feature_centre", centre.clone())  # P x C (the shared one stays)
        self.register_buffer("feature_weight", weight[execution.windows])  # P x C
        index = execution.windows.unsqueeze(-1) * C + torch.arange(C)  # P x C
        self.register_buffer("feature_index", index)

    @property
    def lengthscale(self) -> Tensor:
        """``1 x (W·C)``: one lengthscale per (window, channel), window-major."""
        return self.raw_window_lengthscale_constraint.transform(self.raw_window_lengthscale)

    @lengthscale.setter
    def lengthscale(self, value: Tensor | float) -> None:
        self._set_lengthscale(value)

    def _set_lengthscale(self, value: Tensor | float) -> None:
        raw = self.raw_window_lengthscale
        value = torch.as_tensor(value).to(raw).expand_as(raw)
        self.initialize(
            raw_window_lengthscale=self.raw_window_lengthscale_constraint.inverse_transform(value)
        )

    def features(self, x: Tensor) -> Tensor:
        """``... x n x d`` unit-cube vectors -> ``... x n x (P·C)`` scaled GMR references."""
        terms = self.terms
        if terms is not None and terms.covers(x):
            phi = terms.channels.expand(*x.shape[:-2], *terms.channels.shape)
        else:
            phi = reference_channels(self.space, self.execution, x)  # ... x n x P x C
        return ((phi - self.feature_centre.to(phi)) * self.feature_weight.to(phi)).flatten(-2)

    def _per_feature(self) -> Tensor:
        return self.lengthscale[..., self.feature_index.reshape(-1)]  # 1 x (P·C)

    def forward(
        self,
        x1: Tensor,
        x2: Tensor,
        diag: bool = False,
        last_dim_is_batch: bool = False,
        **params: Any,
    ) -> Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("TrajectoryKernel has no last_dim_is_batch mode")
        per_feature = self._per_feature()
        z1 = self.features(x1) / per_feature
        z2 = z1 if x1 is x2 else self.features(x2) / per_feature
        return _matern52(self.covar_dist(z1, z2, diag=diag, **params))

    def prepared_cross(self, train_x: Tensor) -> Callable[[Tensor], Tensor]:
        """``x -> k(x, train_x)`` (``... x m x d`` -> ``... x m x n``) with the training side
        scaled by the current lengthscales once, for an acquisition search (during which the
        hyperparameters do not change). Differentiable in ``x``, not in the hyperparameters.
        """
        with torch.no_grad():
            per_feature = self._per_feature().detach().clone()
            z2 = self.features(train_x) / per_feature

        def cross(x: Tensor) -> Tensor:
            return _matern52(self.covar_dist(self.features(x) / per_feature, z2))

        return cross


def _matern52(distance: Tensor) -> Tensor:
    return (1.0 + SQRT5 * distance + (5.0 / 3.0) * distance**2) * torch.exp(-SQRT5 * distance)

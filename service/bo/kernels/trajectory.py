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
hyperparameters.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior
from torch import Tensor

from gmmbo.service.bo.errors import InvalidSpaceError
from gmmbo.service.bo.gmr import GMRExecution, conditional_moments
from gmmbo.service.bo.space import DTYPE, PolicySpace

#: Size of the Sobol sample that fixes the feature scales (a property of the space, not of
#: the data, so the kernel means the same thing at every refit).
SCALE_SAMPLE = 256
SQRT5 = math.sqrt(5.0)


class TrajectoryKernel(Kernel):
    """Matérn-5/2 with ARD over (window, output) on the GMR reference of each policy.

    Inputs are unit-cube vectors of ``space`` (``... x n x d``); the space must declare its
    GMR execution (``SpaceSpec.gmr``). Wrap it in a ``ScaleKernel`` for an output scale.

    Hyperparameters:
        ``lengthscale``: ``1 x (W·C)``, ordered window-major (``w * C + c``); the channels
        are the ``O`` outputs' conditional means, then (``reference: "sampled"``) their
        conditional standard deviations.
    """

    def __init__(self, space: PolicySpace, **kwargs: Any) -> None:
        if space.gmr is None:
            raise InvalidSpaceError(
                "the trajectory kernel needs the space's GMR execution", field="space.gmr"
            )
        execution = GMRExecution.from_spec(space.gmr, space.n_dims)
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
        # Each feature (p, c) carries 1 / (√n_w s_{w,c}); its lengthscale index is w * C + c.
        W, C = execution.n_windows, n_channels
        counts = torch.bincount(execution.windows, minlength=W).to(DTYPE)  # W
        centre, spread = _reference_statistics(space, execution)  # P x C, W x C
        weight = 1.0 / (counts.sqrt().unsqueeze(-1) * spread)  # W x C
        # Centred features: the squared distance's expansion loses no digits to the offset.
        self.register_buffer("feature_centre", centre)  # P x C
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
        phi = reference_channels(self.space, self.execution, x)  # ... x n x P x C
        return ((phi - self.feature_centre.to(phi)) * self.feature_weight.to(phi)).flatten(-2)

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
        per_feature = self.lengthscale[..., self.feature_index.reshape(-1)]  # 1 x (P·C)
        z1 = self.features(x1) / per_feature
        z2 = z1 if x1 is x2 else self.features(x2) / per_feature
        distance = self.covar_dist(z1, z2, diag=diag, **params)
        return (1.0 + SQRT5 * distance + (5.0 / 3.0) * distance**2) * torch.exp(-SQRT5 * distance)


def reference_channels(space: PolicySpace, execution: GMRExecution, x: Tensor) -> Tensor:
    """``... x n x d`` unit-cube vectors -> ``... x n x P x C``: each policy's conditional
    mean at the query points, and for sampled references its standard deviation."""
    mean, std = conditional_moments(space.decode(x), execution, with_std=execution.sampled)
    return mean if std is None else torch.cat([mean, std], dim=-1)


def _reference_statistics(space: PolicySpace, execution: GMRExecution) -> tuple[Tensor, Tensor]:
    """The features' mean (``P x C``) and spread (``W x C``) over a Sobol sample.

    The spread is √12 × the RMS standard deviation over the window's points.
    A (window, output) the space cannot move (a fixed start, say) gets the largest spread of
    its output instead of 0, so its features stay finite and simply carry no information.
    """
    with torch.no_grad():
        u = space.sobol(SCALE_SAMPLE, seed=0)
        phi = reference_channels(space, execution, u)  # S x P x C
        var = phi.var(dim=0)  # P x C
        W = execution.n_windows
        sums = torch.zeros(W, var.shape[-1], dtype=DTYPE).index_add_(0, execution.windows, var)
        counts = torch.bincount(execution.windows, minlength=W).to(DTYPE).unsqueeze(-1)
        spread = (sums / counts).sqrt() * math.sqrt(12.0)
        ceiling = spread.max(dim=0, keepdim=True).values.clamp_min(1e-12)
        return phi.mean(dim=0), torch.where(spread > 1e-9 * ceiling, spread, ceiling)

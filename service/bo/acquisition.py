"""Acquisition functions with a leaner posterior for the single-trial ask.

BoTorch's ``LogExpectedImprovement`` asks GPyTorch for the posterior at each candidate;
GPyTorch forms the joint train/test kernel matrix and a predictive strategy on every call.
For one candidate at a time against a fixed training set, the moments need only the cross
kernel ``k(x, X)`` and the training solve, which :class:`PreparedGP` computes once per ask::

    mean(x) = m + k(x, X) α,        α = (K + σ²I)⁻¹ (y − m)
    var(x)  = s² − |L⁻¹ k(X, x)|²,   L Lᵀ = K + σ²I,  s² = k(x, x) (the output scale)

Measured on a study with 50 trials (K = 4, D = 3, full covariances): about half the time
per acquisition step. The LogEI formula itself is BoTorch's.

The hyperparameters do not change during an acquisition search either, so where the base
kernel offers ``prepared_cross(train_x)`` (every kernel of ``gmmbo.service.bo.kernels``
but the Euclidean one), ``k(x, X)`` comes from it: the training side's share of the kernel
(decoded policies, their self products, their features at the current lengthscales) is then
computed once per acquisition instead of at every step. And the training Gram ``K`` itself
is computed once per ask: BoTorch's ``sample_around_best`` asks for the posterior at the
training points, which :meth:`PreparedGP.posterior` answers from ``K`` and the solve
(GPyTorch would compute the joint train/test matrix's three ``n x n`` blocks again: for
``ppk-smooth``, whose Gram depends on its bandwidth, about 50 ms each at n = 200).

LogEI's value is BoTorch's formula; its gradient is taken in closed form
(:class:`_LogEIOfMoments`) rather than by autograd through the formula's two branches: an
L-BFGS-B step is per-operation overhead at these sizes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import torch
from botorch.acquisition import LogExpectedImprovement
from botorch.acquisition.analytic import (
    _ei_helper,
    _log_abs_u_Phi_div_phi,
    _log_ei_helper,
    _scaled_improvement,
)
from botorch.models import SingleTaskGP
from botorch.models.model import Model
from botorch.models.transforms.outcome import Standardize
from botorch.posteriors import GPyTorchPosterior, TransformedPosterior
from botorch.utils.probability.utils import log_phi
from botorch.utils.transforms import t_batch_mode_transform
from gpytorch.distributions import MultivariateNormal
from gpytorch.kernels import ScaleKernel
from linear_operator import to_dense, to_linear_operator
from torch import Tensor

from gmmbo.service.bo.model import noise_variances


class PreparedGP(Model):
    """A fitted single-output ``SingleTaskGP`` at fixed hyperparameters (an ask's), with
    its training solve computed once.

    Only for a ``SingleTaskGP`` with a ``Standardize`` outcome transform and a covariance
    that is a ``ScaleKernel`` around a stationary kernel (``k(x, x)`` equals the output
    scale): every kernel of ``gmmbo.service.bo`` is one. Nothing here follows later changes
    to the GP's hyperparameters: build a new one for each ask.

    Attributes (standardised units, all at the ask's hyperparameters):
        gp: the wrapped model (in eval mode); transform: its ``Standardize``.
        train_x: ``n x d`` training inputs.
        gram: ``n x n`` ``K = k(X, X)``, the output scale included, without noise.
        chol: ``n x n`` lower Cholesky factor of ``K + σ²I`` (``K + diag(σ²_i)`` for a
            model with known noise).
        alpha: ``n``, ``(K + σ²I)⁻¹ (y − m)``.
        cross: ``x -> k(x, X)``, ``b x d`` -> ``b x n``.
    """

    gp: SingleTaskGP
    transform: Standardize

    def __init__(self, gp: SingleTaskGP) -> None:
        super().__init__()
        covar = gp.covar_module
        if not isinstance(covar, ScaleKernel):
            raise TypeError("PreparedGP needs a ScaleKernel covariance")
        gp.eval()
        self.gp = gp
        self.transform = cast(Standardize, gp.outcome_transform)
        with torch.no_grad():
            train_x = gp.train_inputs[0]
            train_y = gp.train_targets  # standardised
            # The kernel's forward, not its __call__: that one reads and (lazily evaluated)
            # enters GPyTorch's process-wide settings, which other threads' posteriors read.
            gram = to_dense(covar.forward(train_x, train_x))
            # Per point: a fixed-noise model's known noise differs between trials.
            chol = torch.linalg.cholesky(gram + torch.diag(noise_variances(gp)))
            constant = gp.mean_module.constant.reshape(())
            alpha = torch.cholesky_solve((train_y - constant).unsqueeze(-1), chol).squeeze(-1)
            outputscale = covar.outputscale.detach().clone().reshape(())
        self.train_x = train_x
        self.gram = gram
        self.chol = chol
        self.alpha = alpha
        self.constant = constant
        self.outputscale = outputscale
        self.cross = _prepared_cross(covar, train_x)

    @property
    def num_outputs(self) -> int:
        return 1

    @property
    def batch_shape(self) -> torch.Size:
        return torch.Size()

    def posterior(
        self,
        X: Tensor,
        output_indices: list[int] | None = None,
        observation_noise: bool | Tensor = False,
        posterior_transform: Any = None,
        **kwargs: Any,
    ) -> GPyTorchPosterior | TransformedPosterior:
        """The GP's posterior at ``X`` (``n x d``); at exactly the training inputs (what
        ``sample_around_best`` asks for) from the Gram and the solve computed once."""
        plain = output_indices is None and observation_noise is False and not kwargs
        if not (plain and posterior_transform is None and self._is_training_set(X)):
            return self.gp.posterior(
                X,
                output_indices=output_indices,
                observation_noise=observation_noise,
                posterior_transform=posterior_transform,
                **kwargs,
            )
        with torch.no_grad():
            gram = self.gram
            mean = self.constant + gram @ self.alpha
            solved = torch.linalg.solve_triangular(self.chol, gram, upper=False)  # L⁻¹ K
            covariance = gram - solved.T @ solved
            covariance = 0.5 * (covariance + covariance.T)
        # A linear operator, as GPyTorch's own posterior has: no Cholesky of the covariance
        # (only the mean is read, and K − K (K + σ²I)⁻¹ K is singular up to round-off).
        posterior = GPyTorchPosterior(MultivariateNormal(mean, to_linear_operator(covariance)))
        return self.transform.untransform_posterior(posterior, X=X)

    def _is_training_set(self, X: Tensor) -> bool:
        x = self.train_x
        return X is x or (X.shape == x.shape and bool(torch.equal(X, x)))

    def moments(
        self, x: Tensor, compute_sigma: bool = True, min_var: float = 1e-12
    ) -> tuple[Tensor, Tensor | None]:
        """Standardised posterior mean and std at ``b x d`` new points: two ``b`` tensors
        (no std unless ``compute_sigma``); differentiable in ``x``."""
        cross = self.cross(x)  # b x n
        mean = self.constant + cross @ self.alpha
        if not compute_sigma:
            return mean, None
        solved = torch.linalg.solve_triangular(self.chol, cross.T, upper=False)  # n x b
        variance = (self.outputscale - (solved**2).sum(0)).clamp_min(min_var)
        return mean, variance.sqrt()


class CachedPosteriorLogEI(LogExpectedImprovement):
    """``LogExpectedImprovement`` with moments from a :class:`PreparedGP`.

    Args:
        model: a fitted single-output ``SingleTaskGP`` with a ``Standardize`` transform (see
            :class:`PreparedGP`), or one already prepared.
        best_f: the best observed value, in the objective's units.
        maximize: whether larger is better.
    """

    prepared: PreparedGP

    def __init__(
        self, model: SingleTaskGP | PreparedGP, best_f: float | Tensor, maximize: bool = True
    ):
        prepared = model if isinstance(model, PreparedGP) else PreparedGP(model)
        super().__init__(model=prepared, best_f=best_f, maximize=maximize)
        self.prepared = prepared
        #: What BoTorch's ``sample_around_best`` perturbs: the training inputs, whose
        #: posterior ``PreparedGP.posterior`` has ready.
        self.X_baseline = prepared.train_x
        self._y_mean = prepared.transform.means.reshape(())  # type: ignore[union-attr, operator]
        self._y_std = prepared.transform.stdvs.reshape(())  # type: ignore[union-attr, operator]

    @t_batch_mode_transform(expected_q=1)  # type: ignore[arg-type]
    def forward(self, X: Tensor) -> Tensor:
        """``LogExpectedImprovement.forward`` (``(b1 x ... bk) x 1 x d`` -> ``b1 x ... bk``),
        its formula's gradient in closed form (:class:`_LogEIOfMoments`)."""
        mean, sigma = self._mean_and_sigma(X)
        assert sigma is not None
        log_ei = _LogEIOfMoments.apply(mean, sigma, self.best_f, self.maximize)
        return log_ei.squeeze(-1)  # type: ignore[no-any-return]

    def _mean_and_sigma(
        self, X: Tensor, compute_sigma: bool = True, min_var: float = 1e-12
    ) -> tuple[Tensor, Tensor | None]:
        """Moments at ``(b1 x ... bk) x 1 x d`` candidates: two ``(b1 x ... bk) x 1`` tensors."""
        batch = X.shape[:-2]
        mean, sigma = self.prepared.moments(
            X.reshape(-1, X.shape[-1]), compute_sigma=compute_sigma, min_var=min_var
        )
        mean = (mean * self._y_std + self._y_mean).reshape(*batch, 1)
        if sigma is None:
            return mean, None
        return mean, (sigma * self._y_std).reshape(*batch, 1)


class _LogEIOfMoments(torch.autograd.Function):
    """BoTorch's ``log EI = log h(u) + log σ``, ``u = ±(μ − f*) / σ``, ``h(u) = φ(u) + u Φ(u)``
    (the value is BoTorch's ``_log_ei_helper``'s), with the gradient in closed form instead
    of through the ~40 operations of the helper's two branches: ``h'(u) = Φ(u)``, so
    ``∂/∂μ = ±Φ(u) / (h(u) σ)`` and ``∂/∂σ = φ(u) / (h(u) σ)`` (``1 − u Φ/h = φ/h``).

    The ratios: for ``u ≥ −1`` from logs, ``exp(log Φ(u) − log h(u))`` (``log h`` is of order
    one there); below, from ``w = log(|u| Φ(u) / φ(u))`` (BoTorch's erfcx form, no large
    logs to subtract): ``φ/h = −1 / expm1(w)`` and ``Φ/h = (e^w / |u|) φ/h``.

    Inputs: ``mean`` and ``sigma`` of one shape, ``best_f`` (broadcastable), ``maximize``.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, mean: Tensor, sigma: Tensor, best_f: Tensor, maximize: bool
    ) -> Tensor:
        u = _scaled_improvement(mean, sigma, best_f, maximize)
        # Where every u is above BoTorch's branch point (−1), its helper's value is its
        # upper branch, log h(u) on u itself: computed alone, bitwise the same, without
        # the ~25 operations of the lower branch (an L-BFGS-B step's few candidates).
        log_h = _ei_helper(u).log() if bool((u > -1.0).all()) else _log_ei_helper(u)
        ctx.save_for_backward(u, log_h, sigma)
        ctx.maximize = maximize
        return log_h + sigma.log()

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        u, log_h, sigma = ctx.saved_tensors
        scaled = grad / sigma
        upper = u >= -1.0
        if bool(upper.all()):
            # The upper branch alone (most L-BFGS-B steps): what the ``where``s below pick
            # everywhere then, bitwise, without the lower branch's operations.
            phi_ratio = (log_phi(u) - log_h).exp()
            d_mean = scaled * (torch.special.log_ndtr(u) - log_h).exp()
            return (d_mean if ctx.maximize else -d_mean), scaled * phi_ratio, None, None
        u_up, u_low = u.clamp_min(-1.0), u.clamp_max(-1.0)  # each branch finite everywhere
        w = _log_abs_u_Phi_div_phi(u_low)
        phi_low = -1.0 / torch.expm1(w)  # φ/h below −1
        phi_ratio = torch.where(upper, (log_phi(u_up) - log_h).exp(), phi_low)
        cdf_ratio = torch.where(
            upper, (torch.special.log_ndtr(u_up) - log_h).exp(), w.exp() * phi_low / -u_low
        )
        d_mean = scaled * cdf_ratio
        return (d_mean if ctx.maximize else -d_mean), scaled * phi_ratio, None, None


def _prepared_cross(covar: ScaleKernel, train_x: Tensor) -> Callable[[Tensor], Tensor]:
    """``x -> k(x, X)`` (``b x d`` -> ``b x n``), the output scale included."""
    prepare = getattr(covar.base_kernel, "prepared_cross", None)
    if prepare is None:
        return lambda x: to_dense(covar.forward(x, train_x))  # forward: see PreparedGP
    base = prepare(train_x)
    outputscale = covar.outputscale.detach().clone().reshape(())
    return lambda x: outputscale * base(x)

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
L-BFGS-B step is per-operation overhead at these sizes. For the same reason the moments and
LogEI of :class:`CachedPosteriorLogEI` are one autograd node (:class:`_LogEIOfCross`), from
the cross kernel to the value, with the moments' gradient in closed form too.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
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
        """``LogExpectedImprovement.forward`` (``(b1 x ... bk) x 1 x d`` -> ``b1 x ... bk``):
        the cross kernel, then the moments and log EI as one node with its gradient in
        closed form (:class:`_LogEIOfCross`)."""
        prepared = self.prepared
        cross = prepared.cross(X.reshape(-1, X.shape[-1]))  # b x n
        log_ei = _LogEIOfCross.apply(
            cross, prepared, self._y_mean, self._y_std, self.best_f, self.maximize
        )
        return log_ei.reshape(X.shape[:-2])  # type: ignore[no-any-return]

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
        value, state = _log_ei(mean, sigma, best_f, maximize)
        ctx.state, ctx.maximize = state, maximize
        return value

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        d_mean, d_sigma = _log_ei_gradients(ctx.state, grad, ctx.maximize)
        return d_mean, d_sigma, None, None


#: Below this ``u``, BoTorch's helper switches to its asymptotic form (float64).
_ASYMPTOTIC_U = -1e6
#: Where :func:`_log_ei` may use the ratio form ``log h = log φ(u) + log1p(u Φ(u)/φ(u))``:
#: ``Φ/φ = √(π/2) erfcx(−u/√2)`` overflows near u = 37, and below −1 the form and BoTorch's
#: ``log1mexp`` one both lose about ``ε u²`` of ``h`` to cancellation (differently): down
#: to ``u = −100`` the two agree to about 1e-12 relative, in the value and the gradient
#: (measured: 6e-10 at ``u = −1000``).
_RATIO_FORM_LOW = -100.0
_RATIO_FORM_HIGH = 25.0
_NEG_INV_SQRT2 = -1.0 / math.sqrt(2.0)
_SQRT_PI_DIV_2 = math.sqrt(math.pi / 2.0)


@dataclass(frozen=True)
class _LogEIState:
    """What :func:`_log_ei_gradients` needs of :func:`_log_ei`'s evaluation: ``u``,
    ``log h(u)``, ``σ``, the smallest ``u`` and, where some ``u < −1``, BoTorch's
    ``w = log(|u| Φ(u) / φ(u))`` at ``min(u, −1)`` (``None`` otherwise)."""

    u: Tensor
    log_h: Tensor
    sigma: Tensor
    lowest: float
    w: Tensor | None
    ratio: Tensor | None = None


def _log_ei(
    mean: Tensor, sigma: Tensor, best_f: Tensor, maximize: bool
) -> tuple[Tensor, _LogEIState]:
    """BoTorch's ``log EI`` (its ``_log_ei_helper`` plus ``log σ``) in fewer operations,
    with what its gradient needs.

    Where every ``u`` is above BoTorch's branch point (−1), its helper's value is its upper
    branch on ``u`` itself, bitwise (most L-BFGS-B steps). Where some are below it, and every
    ``u`` lies in ``[_RATIO_FORM_LOW, _RATIO_FORM_HIGH]``: the ratio form
    ``log h = log φ(u) + log1p(u Φ/φ)``, ``Φ/φ = √(π/2) erfcx(−u/√2)``, one formula for both
    branches (the same value to about 1e-12 relative; its gradient is as cheap). Otherwise
    BoTorch's two branches, bitwise: down to its asymptotic point (−1e6) the lower one is
    ``log φ(u) + log1mexp(w)`` with ``w ∈ [log(Φ(−1)/φ(−1)), 0) ≈ [−0.42, 0)``, where
    ``log1mexp`` is its ``expm1`` form (``w > −log 2``), so the helper's masks and
    selections that cannot change a value are left out; below it, the helper itself.
    """
    u = _scaled_improvement(mean, sigma, best_f, maximize)
    low, high = torch.aminmax(u)
    lowest, highest = float(low), float(high)  # NaN if any u is: BoTorch's helper below
    w = None
    if lowest > -1.0:
        log_h = _ei_helper(u).log()
    elif _RATIO_FORM_LOW <= lowest < -1.0 and highest <= _RATIO_FORM_HIGH:
        # Some u below −1 (an L-BFGS-B step with a poor restart among its candidates): the
        # ratio form for every u, ~15 operations instead of both branches' ~30.
        ratio = torch.special.erfcx(u * _NEG_INV_SQRT2) * _SQRT_PI_DIV_2  # Φ(u) / φ(u)
        log_h = log_phi(u) + torch.log1p(u * ratio)
        return log_h + sigma.log(), _LogEIState(u, log_h, sigma, lowest, None, ratio)
    elif lowest > _ASYMPTOTIC_U:
        u_low = u.clamp_max(-1.0)
        w = _log_abs_u_Phi_div_phi(u_low)
        log_lower = log_phi(u) + (-w.expm1()).log()
        log_h = torch.where(u > -1.0, _ei_helper(u.clamp_min(-1.0)).log(), log_lower)
    else:
        log_h = _log_ei_helper(u)
    return log_h + sigma.log(), _LogEIState(u, log_h, sigma, lowest, w)


def _log_ei_gradients(state: _LogEIState, grad: Tensor, maximize: bool) -> tuple[Tensor, Tensor]:
    """``grad`` times ``∂ log EI / ∂μ`` and ``∂ log EI / ∂σ`` (:class:`_LogEIOfMoments`)."""
    u, log_h = state.u, state.log_h
    scaled = grad / state.sigma
    if state.ratio is not None:
        # h = φ (1 + u Φ/φ): φ/h = 1 / (1 + u Φ/φ), Φ/h = (Φ/φ) φ/h.
        phi_ratio = torch.reciprocal(1.0 + u * state.ratio)
        d_mean = scaled * state.ratio * phi_ratio
        return (d_mean if maximize else -d_mean), scaled * phi_ratio
    if state.lowest >= -1.0:
        # The upper branch alone (most L-BFGS-B steps): what the ``where``s below pick
        # everywhere then, bitwise, without the lower branch's operations.
        phi_ratio = (log_phi(u) - log_h).exp()
        d_mean = scaled * (torch.special.log_ndtr(u) - log_h).exp()
        return (d_mean if maximize else -d_mean), scaled * phi_ratio
    upper = u >= -1.0
    u_up, u_low = u.clamp_min(-1.0), u.clamp_max(-1.0)  # each branch finite everywhere
    # The forward's w where it has one (the same operations on the same u_low).
    w = _log_abs_u_Phi_div_phi(u_low) if state.w is None else state.w
    phi_low = -1.0 / torch.expm1(w)  # φ/h below −1
    phi_ratio = torch.where(upper, (log_phi(u_up) - log_h).exp(), phi_low)
    cdf_ratio = torch.where(
        upper, (torch.special.log_ndtr(u_up) - log_h).exp(), w.exp() * phi_low / -u_low
    )
    d_mean = scaled * cdf_ratio
    return (d_mean if maximize else -d_mean), scaled * phi_ratio


class _LogEIOfCross(torch.autograd.Function):
    """Log EI at new points from their cross kernel ``k(x, X)`` (``b x n`` -> ``b``):
    :meth:`PreparedGP.moments`, the outcome transform's scaling and
    :class:`_LogEIOfMoments` in one autograd node (per-operation overhead dominates an
    L-BFGS-B step's few candidates). The same operations forward (the same values); the
    gradient in closed form: with ``v = L⁻¹ k`` and ``s² = s₀² − |v|²`` (clamped below at
    ``min_var``, where its gradient is 0), ``∂k = ∂μ_s α − L⁻ᵀ v ∂s_s / s_s``.

    Inputs: ``cross`` ``b x n``, the :class:`PreparedGP`, the outcome transform's mean and
    std (``()``), ``best_f`` and ``maximize``.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        cross: Tensor,
        prepared: PreparedGP,
        y_mean: Tensor,
        y_std: Tensor,
        best_f: Tensor,
        maximize: bool,
        min_var: float = 1e-12,
    ) -> Tensor:
        # PreparedGP.moments, operation by operation.
        mean = prepared.constant + cross @ prepared.alpha
        solved = torch.linalg.solve_triangular(prepared.chol, cross.T, upper=False)  # n x b
        raw_variance = prepared.outputscale - (solved**2).sum(0)
        sigma_s = raw_variance.clamp_min(min_var).sqrt()
        # CachedPosteriorLogEI._mean_and_sigma's scaling (the reshapes change no value).
        sigma = sigma_s * y_std
        value, state = _log_ei(mean * y_std + y_mean, sigma, best_f, maximize)
        ctx.save_for_backward(sigma_s, solved, raw_variance >= min_var)
        ctx.state, ctx.prepared, ctx.y_std, ctx.maximize = state, prepared, y_std, maximize
        return value

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        sigma_s, solved, unclamped = ctx.saved_tensors
        prepared: PreparedGP = ctx.prepared
        d_mean, d_sigma = _log_ei_gradients(ctx.state, grad, ctx.maximize)
        y_std = ctx.y_std
        # ∂s²: through s = s_s y_std and s_s = √(clamped s²); ∂v = −2 v ∂s².
        d_variance = (d_sigma * y_std / (2.0 * sigma_s)).masked_fill(~unclamped, 0.0)
        d_solved = solved * (-2.0 * d_variance)  # n x b
        d_cross_t = torch.linalg.solve_triangular(prepared.chol.T, d_solved, upper=True)
        d_cross = (d_mean * y_std).unsqueeze(-1) * prepared.alpha + d_cross_t.T
        return d_cross, None, None, None, None, None, None


def _prepared_cross(covar: ScaleKernel, train_x: Tensor) -> Callable[[Tensor], Tensor]:
    """``x -> k(x, X)`` (``b x d`` -> ``b x n``), the output scale included."""
    prepare = getattr(covar.base_kernel, "prepared_cross", None)
    if prepare is None:
        return lambda x: to_dense(covar.forward(x, train_x))  # forward: see PreparedGP
    outputscale = covar.outputscale.detach().clone().reshape(())
    if "outputscale" in inspect.signature(prepare).parameters:
        # The kernel applies the scale itself (ppk-smooth: inside its cross kernel's node).
        return cast(Callable[[Tensor], Tensor], prepare(train_x, outputscale=outputscale))
    base = prepare(train_x)
    return lambda x: outputscale * base(x)

"""Gaussian-process models over a policy space: construction, fitting, prediction.

``fit_model`` fits a BoTorch ``SingleTaskGP`` with the study's kernel and a standardised
outcome by maximum marginal likelihood (plus the kernels' priors). The ARD kernel's
likelihood surface has several modes (FACTS: fits can collapse), so it restarts from a few
starting points: the last fit's hyperparameters (warm start), the priors' defaults and
draws from the priors, and keeps the best.

A model is built with its training set's terms (``gmmbo.service.bo.kernels.terms``): the
work its kernel can do once per training set. A fit computes them for its data; a caller
that keeps them between models (the service's study cache) passes them in.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, get_args

import torch
from botorch.exceptions.warnings import OptimizationWarning
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from botorch.models.utils.gpytorch_modules import get_gaussian_likelihood_with_lognormal_prior
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.likelihoods import FixedNoiseGaussianLikelihood
from gpytorch.mlls import ExactMarginalLogLikelihood
from torch import Tensor

from gmmbo.client.schema import FittedKernelName, KernelName
from gmmbo.service.bo.errors import ModelFittingError
from gmmbo.service.bo.kernels.euclidean import euclidean_kernel
from gmmbo.service.bo.kernels.ppk import ProbabilityProductKernel
from gmmbo.service.bo.kernels.ppk_smooth import SmoothedProbabilityProductKernel
from gmmbo.service.bo.kernels.terms import (
    AnyTerms,
    DecodedTerms,
    FeatureTerms,
    PPKTerms,
    terms_fit,
    training_terms,
)
from gmmbo.service.bo.kernels.trajectory import TrajectoryKernel
from gmmbo.service.bo.space import DTYPE, PolicySpace

if TYPE_CHECKING:
    from gmmbo.service.bo.selection import KernelSelection

#: Every kernel a model can be fitted with (``auto`` chooses among them in ``bo.selection``):
#: the wire schema's names.
KERNEL_NAMES: tuple[FittedKernelName, ...] = get_args(FittedKernelName)
__all__ = ["KERNEL_NAMES", "FittedKernelName", "KernelName"]

#: The smallest known noise variance (standardised) a fixed-noise model takes.
MIN_KNOWN_NOISE = 1e-6

#: Random starts whose marginal likelihood is evaluated before the best are optimised.
SCREENED_STARTS = 32

#: Hyperparameters as plain lists, keyed by parameter name: what the database keeps.
HyperparameterState = dict[str, list[float]]


def make_kernel(
    space: PolicySpace, kernel: FittedKernelName, terms: AnyTerms | None = None
) -> ScaleKernel:
    """The study's covariance module: a ``ScaleKernel`` around the named base kernel.

    Args:
        terms: the training set's terms for this kernel (``training_terms``), or ``None``.
    """
    base: Kernel
    if terms is not None and not terms_fit(terms, kernel):
        raise ValueError(f"{type(terms).__name__} are not terms of the {kernel!r} kernel")
    if kernel == "trajectory":
        base = TrajectoryKernel(space, terms=terms if isinstance(terms, FeatureTerms) else None)
    elif kernel == "ppk-smooth":
        smooth_terms = terms if isinstance(terms, DecodedTerms) else None
        base = SmoothedProbabilityProductKernel(space, terms=smooth_terms)
    elif kernel in ("gmm-ard", "gmm"):
        ppk_terms = terms if isinstance(terms, PPKTerms) else None
        base = ProbabilityProductKernel(space, ard=kernel == "gmm-ard", terms=ppk_terms)
    elif kernel == "euclidean":
        base = euclidean_kernel(space)
    else:
        raise ValueError(f"unknown kernel {kernel!r}; expected one of {KERNEL_NAMES}")
    return ScaleKernel(base).to(DTYPE)


def build_model(
    space: PolicySpace,
    kernel: FittedKernelName,
    train_x: Tensor,
    train_y: Tensor,
    terms: AnyTerms | None = None,
    *,
    train_yvar: Tensor | None = None,
) -> SingleTaskGP:
    """An unfitted ``SingleTaskGP``.

    Args:
        train_x: ``n x d`` unit-cube vectors.
        train_y: ``n x 1`` objective values in their own units.
        terms: ``kernel``'s terms of exactly ``train_x`` (``ValueError`` otherwise), or
            ``None`` (the kernel then computes everything at every call).
        train_yvar: ``n x 1`` known noise variances of ``train_y`` (0 where unknown), or
            ``None`` (no trial's noise is known: a learned homoskedastic noise, as always).
            Given, the likelihood is GPyTorch's ``FixedNoiseGaussianLikelihood`` with
            those variances (standardised with ``train_y``) plus a learned noise on every
            point (``learn_additional_noise``, with the default likelihood's prior): known
            noise where it is given, learned where not (and any noise the standard errors
            miss).
    """
    if terms is not None and not terms.covers(train_x.to(DTYPE)):
        raise ValueError("the terms were computed for other training inputs")
    model = SingleTaskGP(
        train_x.to(DTYPE),
        train_y.to(DTYPE),
        covar_module=make_kernel(space, kernel, terms),
        outcome_transform=Standardize(m=1),
    )
    if train_yvar is not None:
        stdv = _outcome_stats(model)[1]
        # Standardised like the targets; GPyTorch rounds variances below 1e-6 up (with a
        # warning): a trial told with a standard error of 0 is exact up to that.
        known = (train_yvar.reshape(-1).to(DTYPE) / stdv**2).clamp_min(MIN_KNOWN_NOISE)
        default = get_gaussian_likelihood_with_lognormal_prior()
        model.likelihood = FixedNoiseGaussianLikelihood(
            noise=known,
            learn_additional_noise=True,
            noise_prior=default.noise_covar.noise_prior,
            noise_constraint=default.noise_covar.raw_noise_constraint,
        ).to(DTYPE)
    return model


def noise_variances(model: SingleTaskGP) -> Tensor:
    """The noise variance of each training point (``n``), in standardised units: the
    learned noise, plus the known one where the model has it."""
    likelihood: Any = model.likelihood
    n = model.train_targets.shape[-1]
    if isinstance(likelihood, FixedNoiseGaussianLikelihood):
        return likelihood.noise.reshape(-1)  # GPyTorch's: the fixed noise plus the learned
    return likelihood.noise.reshape(-1)[0].expand(n)


def learned_noise(model: SingleTaskGP) -> Tensor:
    """The learned (homoskedastic) noise variance, standardised: a scalar."""
    likelihood: Any = model.likelihood
    if isinstance(likelihood, FixedNoiseGaussianLikelihood):
        second = likelihood.second_noise if likelihood.second_noise_covar is not None else 0.0
        return torch.as_tensor(second, dtype=DTYPE).reshape(-1)[0]
    return likelihood.noise.reshape(-1)[0]


def hyperparameter_state(model: SingleTaskGP) -> HyperparameterState:
    """The model's raw hyperparameters (not its data), as JSON-able lists."""
    return {name: param.detach().reshape(-1).tolist() for name, param in model.named_parameters()}


def load_hyperparameters(model: SingleTaskGP, state: HyperparameterState) -> bool:
    """Set raw hyperparameters from ``state``; ``False`` (model untouched) if they don't fit."""
    params = dict(model.named_parameters())
    if set(state) != set(params):
        return False
    values = {}
    for name, param in params.items():
        value = torch.tensor(state[name], dtype=param.dtype)
        if value.numel() != param.numel() or not torch.isfinite(value).all():
            return False
        values[name] = value.reshape(param.shape)
    with torch.no_grad():
        for name, param in params.items():
            param.copy_(values[name])
    return True


def _sample_from_priors(model: SingleTaskGP, generator: torch.Generator) -> None:
    """Draw each prior-carrying hyperparameter from its prior (a fit restart's start)."""
    for _, module, prior, closure, setting_closure in model.named_priors():  # type: ignore[operator]
        if setting_closure is None:
            continue
        current = closure(module)
        # LogNormal priors: sample in log space with our own generator for reproducibility.
        loc = getattr(prior, "loc", None)
        scale = getattr(prior, "scale", None)
        if loc is None or scale is None:
            continue
        noise = torch.randn(current.shape, dtype=current.dtype, generator=generator)
        value = torch.exp(torch.as_tensor(loc, dtype=current.dtype) + scale * noise)
        try:
            setting_closure(module, value)
        except RuntimeError:  # outside a constraint: keep the default
            continue


@dataclass
class FittedModel:
    """A fitted GP over a policy space, with what the service needs to report about it.

    Attributes:
        model: the BoTorch model (in eval mode).
        log_marginal_likelihood: per-point MLL plus log priors at the optimum.
        state: the raw hyperparameters, for warm starts.
        fitted: whether the hyperparameters were fitted to this model's data.
        selection: ``auto`` studies: the candidates compared when ``kernel`` was chosen.
        terms: the training set's terms the model's kernel was built with (``None`` for a
            kernel without any): what a model on more trials extends.
        n_data: the completed trials the model stands for, when it was fitted on a subset
            of them (``gmmbo.service.bo.subset``); ``None``: its training set.
    """

    space: PolicySpace
    kernel: FittedKernelName
    model: SingleTaskGP
    log_marginal_likelihood: float
    state: HyperparameterState = field(default_factory=dict)
    fitted: bool = True  # False: hyperparameters carried over from an earlier fit
    selection: KernelSelection | None = None
    terms: AnyTerms | None = field(default=None, repr=False)
    n_data: int | None = None

    @property
    def n_observations(self) -> int:
        """The trials in the model's training set."""
        return int(self.model.train_inputs[0].shape[-2])

    @property
    def n_completed(self) -> int:
        """The completed trials the model stands for (more than ``n_observations`` when
        it was fitted on a local subset): which of two models saw newer data."""
        return self.n_observations if self.n_data is None else self.n_data

    def predict(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior mean and standard deviation of the latent objective.

        Args:
            x: ``n x d`` unit-cube vectors.

        Returns:
            Two ``n`` tensors, in the objective's units.
        """
        with torch.no_grad():
            posterior = self.model.posterior(x.to(DTYPE))
            return posterior.mean.squeeze(-1), posterior.variance.clamp_min(0).sqrt().squeeze(-1)

    def predict_mean(self, x: Tensor) -> Tensor:
        """Posterior mean only, ``n x d`` -> ``n``, in the objective's units."""
        return posterior_mean(self.model, x)

    def hyperparameters(self) -> dict[str, Any]:
        """Kernel lengthscales, output scale and noise, in the objective's units."""
        covar: ScaleKernel = self.model.covar_module  # type: ignore[assignment]
        base = covar.base_kernel
        y_std = float(_outcome_stats(self.model)[1])
        out: dict[str, Any] = {
            "lengthscales": base.lengthscale.detach().reshape(-1).tolist(),
            "outputscale": float(covar.outputscale.detach()) * y_std**2,
            "noise": float(learned_noise(self.model).detach()) * y_std**2,
            "component_lengthscales": None,
        }
        if isinstance(base, ProbabilityProductKernel) and base.ard:
            out["component_lengthscales"] = base.component_lengthscale.detach().reshape(-1).tolist()
        if isinstance(base, SmoothedProbabilityProductKernel):
            out["bandwidths"] = base.bandwidth.detach().reshape(-1).tolist()
        return out


def posterior_mean(model: SingleTaskGP, x: Tensor, *, chunk_size: int = 2048) -> Tensor:
    """A fitted model's posterior mean at ``n x d`` points -> ``n``, in the outcome's units.

    ``m(x) + k(x, X) α`` with GPyTorch's cached ``α = (K + σ²I)⁻¹ (y − m)``. GPyTorch's own
    predictive call evaluates the kernel on the joint (train + test) set; this evaluates only
    the ``n x n_train`` block, which is what makes sensitivity analysis over thousands of
    points affordable.
    """
    model.eval()
    train_x = model.train_inputs[0]
    shift, stdv = _outcome_stats(model)
    with torch.no_grad():
        if model.prediction_strategy is None:
            model(x[:1].to(DTYPE))  # builds the prediction caches
        alpha = model.prediction_strategy.mean_cache  # type: ignore[union-attr]
        means = []
        for chunk in x.to(DTYPE).split(chunk_size):
            cross = model.covar_module(chunk, train_x).to_dense()
            latent = model.mean_module(chunk) + cross @ alpha
            means.append(latent * stdv + shift)
    return torch.cat(means)


def _outcome_stats(model: SingleTaskGP) -> tuple[Tensor, Tensor]:
    """The ``Standardize`` transform's mean and standard deviation (scalars)."""
    transform: Any = model.outcome_transform
    return transform.means.squeeze(), transform.stdvs.squeeze()


def _mll_value(mll: ExactMarginalLogLikelihood) -> float:
    model = mll.model
    model.train()
    with torch.no_grad():
        output = model(*model.train_inputs)
        value = mll(output, model.train_targets)
    return float(value.sum())


def model_with_hyperparameters(
    space: PolicySpace,
    kernel: FittedKernelName,
    train_x: Tensor,
    train_y: Tensor,
    state: HyperparameterState,
    *,
    terms: AnyTerms | None = None,
    train_yvar: Tensor | None = None,
) -> FittedModel | None:
    """A GP on new data with given hyperparameters, without a fit; ``None`` if they don't fit.

    The exact posterior given the data; only the hyperparameters may lag one fit behind.
    This is what keeps a fit off the ask path: hyperparameters change slowly from one
    observation to the next, and a background refit catches up.

    Args:
        terms: ``kernel``'s terms of exactly ``train_x`` (the study cache extends the last
            model's by the new trials: ``terms.updated_terms``); computed here if ``None``.
    """
    if terms is None:
        terms = training_terms(space, kernel, train_x.to(DTYPE))
    model = build_model(space, kernel, train_x, train_y, terms, train_yvar=train_yvar)
    if not load_hyperparameters(model, state):
        return None
    model.eval()
    return FittedModel(space, kernel, model, math.nan, state, fitted=False, terms=terms)


def fit_model(
    space: PolicySpace,
    kernel: FittedKernelName,
    train_x: Tensor,
    train_y: Tensor,
    *,
    warm_start: HyperparameterState | None = None,
    n_restarts: int = 2,
    seed: int = 0,
    max_iterations: int = 200,
    train_yvar: Tensor | None = None,
) -> FittedModel:
    """Fit a GP by maximum marginal likelihood, with restarts; keep the best.

    Args:
        space: the policy space.
        kernel: one of ``KERNEL_NAMES`` (``auto`` is ``gmmbo.service.bo.selection.fit_gp``).
        train_x: ``n x d`` unit-cube vectors, ``n >= 1``.
        train_y: ``n x 1`` objective values.
        warm_start: the last fit's hyperparameters; the first start when it fits the model.
        n_restarts: starting points besides the warm start: the best by marginal likelihood
            of the defaults and ``SCREENED_STARTS`` draws from the priors.
        seed: seeds the prior draws.
        max_iterations: L-BFGS-B iterations per start.
        train_yvar: ``n x 1`` known noise variances (0 where unknown), or ``None``; see
            ``build_model``.

    Raises:
        ModelFittingError: if no start gave a finite marginal likelihood.
    """
    if train_x.shape[0] == 0:
        raise ModelFittingError("no observations to fit")
    # Computed once: every marginal-likelihood step then reuses them.
    terms = training_terms(space, kernel, train_x.to(DTYPE))
    model = build_model(space, kernel, train_x, train_y, terms, train_yvar=train_yvar)
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    defaults = hyperparameter_state(model)
    starts: list[HyperparameterState] = []
    if warm_start is not None and load_hyperparameters(model, warm_start):
        starts.append(warm_start)
    # Screen many cheap starts (one marginal likelihood each) and optimise from the best:
    # ARD likelihoods have several modes, and the prior's median is often in a poor basin
    # (measured on the trajectory kernel at n = 20: 2 of 4 fits from the defaults collapsed
    # to R² ≈ 0, none after screening).
    generator = torch.Generator().manual_seed(seed)
    screened: list[tuple[float, HyperparameterState]] = []
    for i in range(SCREENED_STARTS + 1):
        load_hyperparameters(model, defaults)
        if i > 0:
            _sample_from_priors(model, generator)
        state = hyperparameter_state(model)
        try:
            value = _mll_value(mll)
        except Exception:  # a draw whose Gram matrix is not positive definite: skip it
            value = -math.inf
        screened.append((value, state))
    screened.sort(key=lambda pair: pair[0] if math.isfinite(pair[0]) else -math.inf, reverse=True)
    starts += [state for _, state in screened[: max(1, n_restarts)]]

    best_value, best_state = -math.inf, None
    for start in starts:
        load_hyperparameters(model, start)
        with warnings.catch_warnings():
            # A start that stops at the iteration cap is still a candidate; we compare MLLs.
            warnings.simplefilter("ignore", OptimizationWarning)
            try:
                fit_gpytorch_mll(
                    mll,
                    optimizer_kwargs={"options": {"maxiter": max_iterations}},
                    max_attempts=1,
                )
            except Exception:  # any failed start is just a worse start
                continue
        value = _mll_value(mll)
        if math.isfinite(value) and value > best_value:
            best_value, best_state = value, hyperparameter_state(model)
    if best_state is None:
        raise ModelFittingError(f"no marginal-likelihood fit converged ({len(starts)} starts)")
    load_hyperparameters(model, best_state)
    model.eval()
    return FittedModel(space, kernel, model, best_value, best_state, terms=terms)

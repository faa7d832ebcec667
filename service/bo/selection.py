"""``kernel: "auto"``: fit every candidate kernel, keep the one that predicts best.

No single kernel wins on every task (docs/RESULTS.md §3): the flat Euclidean ARD kernel is
hard to beat when the cost depends on a few coordinates, the ``trajectory`` kernel when it
depends on the motion (free component times, hand-overs), and the PPK kernels see the
mixture's geometry. So an ``auto`` study fits the candidates (``candidate_kernels``) and uses
the one with the best score:

* ``loo`` (default): the mean closed-form leave-one-out predictive log density,
  ``log N(y_i | μ_−i, σ²_−i)`` with ``μ_−i = y_i − [K⁻¹y]_i / [K⁻¹]_ii`` and
  ``σ²_−i = 1 / [K⁻¹]_ii`` (Rasmussen & Williams 2006, §5.4.2), on the standardised
  objective. It scores what the acquisition uses (predictions at unseen policies) and does
  not reward a kernel for having more hyperparameters.
* ``evidence``: the log marginal likelihood plus log priors per observation, at the fit.

Rules that keep the choice stable and cheap:

* Below ``min_observations`` completed trials there is too little data to tell kernels
  apart: ``euclidean``, the kernel with the most robust priors.
* Switching needs a clear gain (hysteresis), so the model does not flip between near-ties:
  the challenger must beat the kernel in use by ``margin`` nats per observation and, by LOO,
  by ``significance`` (2) standard errors of the mean of the paired per-observation
  differences of their LOO log densities (how Vehtari, Gelman & Gabry 2017 compare two
  models' LOO scores: both predict the same left-out points, so a gain smaller than its
  standard error is noise). At the first comparison the kernel in use is
  the early default, ``euclidean``. Without the test, ``auto`` on T1 (issue 11) switched to
  ``trajectory`` at n = 10 on a gain of 0.02 ± 0.07 nats and back at n = 12 on 0.08 ± 0.07.
* All candidates are compared again only once the data grew by ``regrowth`` since the last
  comparison (10, 12, 15, 18, 22, … observations); in between only the chosen kernel is
  refitted. Each candidate's hyperparameters are kept for its next warm start.

The choice, every candidate's scores and hyperparameters travel in :class:`ModelState`, the
JSON the service stores after each fit, so the choice survives a restart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, cast

import torch
from botorch.models import SingleTaskGP
from torch import Tensor

from gmmbo.client.schema import FittedKernelName, KernelName, SelectionCriterion
from gmmbo.service.bo.errors import ModelFittingError
from gmmbo.service.bo.kernels.terms import AnyTerms, terms_fit
from gmmbo.service.bo.model import (
    KERNEL_NAMES,
    FittedModel,
    HyperparameterState,
    fit_model,
    model_with_hyperparameters,
    noise_variances,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace

Criterion = SelectionCriterion
#: The version of :meth:`ModelState.to_json`'s layout (a flat dict of lists is version 1).
STATE_FORMAT = 2


@dataclass(frozen=True)
class SelectionSettings:
    """How ``auto`` chooses (see the module docstring)."""

    criterion: Criterion = "loo"
    min_observations: int = 10
    margin: float = 0.05
    significance: float = 2.0
    regrowth: float = 0.2


@dataclass(frozen=True)
class CandidateScore:
    """One candidate's fit and scores (both per observation; higher is better)."""

    kernel: FittedKernelName
    n_observations: int
    loo_log_density: float
    log_evidence: float
    state: HyperparameterState = field(default_factory=dict, repr=False)

    def score(self, criterion: Criterion) -> float:
        value = self.loo_log_density if criterion == "loo" else self.log_evidence
        return value if math.isfinite(value) else -math.inf


@dataclass(frozen=True)
class KernelSelection:
    """The last comparison of candidates and its outcome.

    Attributes:
        chosen: the kernel in use.
        chosen_at: observations at that comparison (below ``min_observations``: a default,
            not a choice).
        candidates: every kernel compared, with the data size it was last fitted on.
    """

    criterion: Criterion
    chosen: FittedKernelName
    chosen_at: int
    candidates: tuple[CandidateScore, ...]

    def candidate(self, kernel: FittedKernelName) -> CandidateScore | None:
        return next((c for c in self.candidates if c.kernel == kernel), None)


@dataclass(frozen=True)
class ModelState:
    """What a fit leaves behind for the next one: the JSON the service stores.

    Attributes:
        kernel: the fitted kernel (for ``auto``, the chosen one).
        params: its raw hyperparameters.
        selection: ``auto`` studies only.
    """

    kernel: FittedKernelName
    params: HyperparameterState
    selection: KernelSelection | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": STATE_FORMAT, "kernel": self.kernel, "params": self.params}
        if self.selection is not None:
            s = self.selection
            out["selection"] = {
                "criterion": s.criterion,
                "chosen": s.chosen,
                "chosen_at": s.chosen_at,
                "candidates": [
                    {
                        "kernel": c.kernel,
                        "n_observations": c.n_observations,
                        "loo_log_density": finite_or_none(c.loo_log_density),
                        "log_evidence": finite_or_none(c.log_evidence),
                        "params": c.state,
                    }
                    for c in s.candidates
                ],
            }
        return out

    @classmethod
    def from_json(cls, data: Any, requested: KernelName) -> ModelState | None:
        """Read a stored state; ``None`` if it is unreadable or for another kernel.

        A flat dict of lists (the format before ``auto``) is the requested kernel's params.
        """
        try:
            if not isinstance(data, dict):
                return None
            if "format" not in data:
                if requested == "auto":
                    return None
                return cls(requested, _params(data))
            kernel = _kernel_name(data["kernel"])
            if requested != "auto" and kernel != requested:
                return None
            selection = None
            raw = data.get("selection")
            if raw is not None:
                candidates = tuple(
                    CandidateScore(
                        kernel=_kernel_name(c["kernel"]),
                        n_observations=int(c["n_observations"]),
                        loo_log_density=_float_or_nan(c.get("loo_log_density")),
                        log_evidence=_float_or_nan(c.get("log_evidence")),
                        state=_params(c.get("params", {})),
                    )
                    for c in raw["candidates"]
                )
                criterion = raw.get("criterion", "loo")
                selection = KernelSelection(
                    criterion="evidence" if criterion == "evidence" else "loo",
                    chosen=_kernel_name(raw["chosen"]),
                    chosen_at=int(raw["chosen_at"]),
                    candidates=candidates,
                )
            return cls(kernel, _params(data["params"]), selection)
        except (KeyError, TypeError, ValueError):
            return None


def model_state(model: FittedModel) -> ModelState:
    """The state to store after ``model`` was fitted (or carried over)."""
    return ModelState(model.kernel, model.state, model.selection)


def candidate_kernels(space: PolicySpace) -> tuple[FittedKernelName, ...]:
    """The kernels ``auto`` compares on ``space``: ``trajectory`` only where GMR is declared."""
    names: list[FittedKernelName] = ["euclidean"]
    if space.gmr is not None:
        names.append("trajectory")
    names += ["ppk-smooth", "gmm-ard"]
    return tuple(names)


def loo_log_density(model: SingleTaskGP) -> float:
    """Mean closed-form leave-one-out log predictive density of the training targets.

    Computed on the model's (standardised) training targets with its fitted noise, so every
    candidate on the same data is scored on the same scale.
    """
    densities = loo_log_densities(model)
    if densities is None:
        return -math.inf
    value = float(densities.mean())
    return value if math.isfinite(value) else -math.inf


def loo_log_densities(model: SingleTaskGP) -> Tensor | None:
    """Each training target's closed-form leave-one-out log predictive density (``n``);
    ``None`` if the Gram matrix cannot be factorised."""
    x = model.train_inputs[0]
    y = model.train_targets.reshape(-1)
    n = y.numel()
    with torch.no_grad():
        covar = model.covar_module(x).to_dense().reshape(n, n)
        residual = (y - model.mean_module(x).reshape(-1)).unsqueeze(-1)
        matrix = covar + torch.diag(noise_variances(model))
        chol, info = torch.linalg.cholesky_ex(matrix)
        if int(info) != 0:
            jitter = 1e-8 * matrix.diagonal().mean()
            chol, info = torch.linalg.cholesky_ex(matrix + jitter * torch.eye(n, dtype=DTYPE))
            if int(info) != 0:
                return None
        eye = torch.eye(n, dtype=covar.dtype)
        inverse = torch.cholesky_solve(eye, chol)
        alpha = torch.cholesky_solve(residual, chol).reshape(-1)
        precision = inverse.diagonal().clamp_min(1e-300)
        return -0.5 * math.log(2 * math.pi) + 0.5 * precision.log() - 0.5 * alpha**2 / precision


def fit_gp(
    space: PolicySpace,
    requested: KernelName,
    train_x: Tensor,
    train_y: Tensor,
    *,
    warm_start: ModelState | None = None,
    n_restarts: int = 2,
    seed: int = 0,
    settings: SelectionSettings | None = None,
    compare: bool = True,
    train_yvar: Tensor | None = None,
) -> FittedModel:
    """Fit the study's GP: the requested kernel, or (``auto``) the best candidate.

    Args:
        train_x: ``n x d`` unit-cube vectors.
        train_y: ``n x 1`` objective values.
        warm_start: the last fit's state; each kernel starts from its own last
            hyperparameters.
        compare: ``auto`` only: whether this fit may compare the candidates when a
            comparison is due. ``False`` (a fit an ask waits for) refits the kernel in use
            only and leaves the comparison to the next background fit.
        train_yvar: ``n x 1`` known noise variances (0 where unknown), or ``None``: every
            candidate is fitted with them (``gmmbo.service.bo.model.build_model``), and
            LOO scores each with its own per-point noise.

    Raises:
        ModelFittingError: if no kernel could be fitted.
    """
    if requested != "auto":
        params = warm_start.params if warm_start and warm_start.kernel == requested else None
        return fit_model(
            space,
            requested,
            train_x,
            train_y,
            warm_start=params,
            n_restarts=n_restarts,
            seed=seed,
            train_yvar=train_yvar,
        )
    settings = settings or SelectionSettings()
    n = int(train_x.shape[0])
    previous = warm_start.selection if warm_start is not None else None

    pointwise: dict[FittedKernelName, Tensor | None] = {}

    def fit_scored(kernel: FittedKernelName) -> tuple[FittedModel, CandidateScore]:
        fitted = fit_model(
            space,
            kernel,
            train_x,
            train_y,
            warm_start=_warm_params(kernel, warm_start),
            n_restarts=n_restarts,
            seed=seed,
            train_yvar=train_yvar,
        )
        densities = pointwise[kernel] = loo_log_densities(fitted.model)
        loo = float(densities.mean()) if densities is not None else -math.inf
        score = CandidateScore(kernel, n, loo, fitted.log_marginal_likelihood, fitted.state)
        return fitted, score

    if n < settings.min_observations:
        fitted, score = fit_scored("euclidean")
        selection = KernelSelection(settings.criterion, "euclidean", n, (score,))
        return replace(fitted, selection=selection)

    usable = previous is not None and previous.chosen in candidate_kernels(space)
    due = comparison_due(previous, n, settings)
    if previous is not None and usable and (not due or not compare):
        # Between comparisons: refit the kernel in use, keep the others' last fits.
        fitted, score = fit_scored(previous.chosen)
        others = tuple(c for c in previous.candidates if c.kernel != previous.chosen)
        selection = replace(previous, candidates=(score, *others))
        return replace(fitted, selection=selection)

    results: dict[FittedKernelName, tuple[FittedModel, CandidateScore]] = {}
    for kernel in candidate_kernels(space):
        try:
            results[kernel] = fit_scored(kernel)
        except ModelFittingError:
            continue  # a candidate that cannot be fitted is simply not chosen
    if not results:
        raise ModelFittingError("no candidate kernel could be fitted")
    criterion = settings.criterion
    best = max(results, key=lambda k: results[k][1].score(criterion))
    # The kernel in use: the last choice, or before any the early default (euclidean).
    held = previous.chosen if previous is not None and usable else "euclidean"
    if held in results and best != held:
        gain = results[best][1].score(criterion) - results[held][1].score(criterion)
        if not clear_gain(gain, pointwise.get(best), pointwise.get(held), criterion, settings):
            best = held  # hysteresis: a near-tie does not switch the model
    selection = KernelSelection(criterion, best, n, tuple(score for _, score in results.values()))
    return replace(results[best][0], selection=selection)


def clear_gain(
    gain: float,
    challenger: Tensor | None,
    held: Tensor | None,
    criterion: Criterion,
    settings: SelectionSettings,
) -> bool:
    """Whether a challenger's score ``gain`` over the kernel in use is worth a switch.

    It must exceed ``settings.margin``; by LOO also ``settings.significance`` standard errors
    of the mean of the paired per-observation differences (the two kernels predict the same
    left-out points, so their differences, not their two means, carry the noise).
    """
    if not gain > settings.margin:
        return False
    if criterion != "loo" or challenger is None or held is None or settings.significance <= 0:
        return True
    differences = challenger - held
    n = differences.numel()
    if n < 2 or not bool(torch.isfinite(differences).all()):
        return True  # the held kernel predicts some point with density 0: nothing to weigh
    standard_error = float(differences.std()) / math.sqrt(n)
    return gain > settings.significance * standard_error


def comparison_due(
    selection: KernelSelection | None, n: int, settings: SelectionSettings | None = None
) -> bool:
    """Whether an ``auto`` fit on ``n`` observations should compare the candidates again.

    ``False`` for a model that is not ``auto`` (``selection`` is ``None``) or while there are
    too few observations to choose.
    """
    settings = settings or SelectionSettings()
    if selection is None or n < settings.min_observations:
        return False
    if selection.chosen_at < settings.min_observations:
        return True  # the kernel in use is the early default, not a choice
    return n >= math.ceil(selection.chosen_at * (1.0 + settings.regrowth))


def model_from_state(
    space: PolicySpace,
    train_x: Tensor,
    train_y: Tensor,
    state: ModelState,
    *,
    terms: AnyTerms | None = None,
    train_yvar: Tensor | None = None,
) -> FittedModel | None:
    """The GP of ``state``'s kernel and hyperparameters on new data, without a fit.

    ``None`` if the state does not fit this space (see ``model_with_hyperparameters``).

    Args:
        terms: ``state.kernel``'s terms of exactly ``train_x``, if the caller keeps them;
            terms of another kernel are ignored (computed afresh).
    """
    if state.kernel not in KERNEL_NAMES or (state.kernel == "trajectory" and space.gmr is None):
        return None
    if terms is not None and not terms_fit(terms, state.kernel):
        terms = None
    model = model_with_hyperparameters(
        space, state.kernel, train_x, train_y, state.params, terms=terms, train_yvar=train_yvar
    )
    if model is None:
        return None
    return replace(model, selection=state.selection)


def _warm_params(kernel: FittedKernelName, state: ModelState | None) -> HyperparameterState | None:
    if state is None:
        return None
    if state.kernel == kernel:
        return state.params
    if state.selection is not None:
        candidate = state.selection.candidate(kernel)
        if candidate is not None and candidate.state:
            return candidate.state
    return None


def _kernel_name(value: Any) -> FittedKernelName:
    if value not in KERNEL_NAMES:
        raise ValueError(f"unknown kernel {value!r}")
    return cast(FittedKernelName, value)


def _params(data: Any) -> HyperparameterState:
    if not isinstance(data, dict):
        raise TypeError("params must be a mapping")
    return {str(k): [float(v) for v in values] for k, values in data.items()}


def finite_or_none(value: float) -> float | None:
    """``value``, or ``None`` where JSON has no number for it (NaN, ±inf)."""
    return value if math.isfinite(value) else None


def _float_or_nan(value: Any) -> float:
    return math.nan if value is None else float(value)

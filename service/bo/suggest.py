"""The suggestion policy: study data in, the next policies out. Pure: no HTTP, no database.

* The first ``n_initial`` trials are points of a scrambled Sobol sequence over the space,
  numbered by trial: trial ``i`` gets point ``i``, so a study's design is reproducible from
  its seed whatever the order of asks.
  Trial 0 is the space's centre instead (``StudyCreate.start_at_centre``, on by default):
  ``SpaceSpec.centre`` if the space was built around a policy, else the cube's middle.
* Then a GP is fitted (``gmmbo.service.bo.selection.fit_gp``: the study's kernel, or
  for ``auto`` the best of the candidates) and an acquisition function is
  optimised over the unit cube: LogEI for a single trial with nothing pending, qLogNEI
  otherwise, with every pending trial as ``X_pending`` so that parallel workers never get
  the same or a near-same policy. Batches are built greedily (sequential optimisation).
  A single ask while other trials are pending uses a Kriging believer by default (see
  ``AcquisitionSettings.pending_strategy``): as safe against duplicates, and 5x cheaper.
  The service's batches (asks served together, asks of several trials, prepared asks)
  come from ``gmmbo.service.bo.batch``: this search for the first trial, the others
  greedy picks from its pool, built from the parts below (``study_acquisition``,
  ``search_bounds``, ``restart_ends``, ``finish_candidates``).
* A study with several objectives or outcome constraints has one GP per metric and its
  own acquisition (qLogNEHVI, constrained LogEI or qLogNEI with every pending trial as
  ``X_pending``; no believer): ``gmmbo.service.bo.outcomes``.
* A candidate that lands on an existing, pending or failed point (within
  ``DUPLICATE_TOLERANCE`` in the unit cube) is replaced by a fresh Sobol point: a duplicate
  rollout teaches nothing, and a policy whose rollout failed is never suggested again.
* A study with reported failures and successes weighs whichever acquisition its path builds
  by the probability of success (``gmmbo.service.bo.failures``): ``log a(X) + log P(s | X)``.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any, Literal

import torch
from botorch.acquisition import AcquisitionFunction, qLogNoisyExpectedImprovement
from botorch.acquisition.objective import LinearMCObjective
from botorch.exceptions.warnings import BadInitialCandidatesWarning, OptimizationWarning
from botorch.generation.gen import gen_candidates_scipy
from botorch.optim import optimize_acqf
from botorch.sampling import SobolQMCNormalSampler
from torch import Tensor

from gmmbo.client.schema import Goal, KernelName, Suggester, TrustRegionSpec
from gmmbo.service.bo.acquisition import CachedPosteriorLogEI
from gmmbo.service.bo.divergence import penalise_divergence, within_bound
from gmmbo.service.bo.failures import FailureModel, fit_failure_model, weigh_by_success
from gmmbo.service.bo.kernels.terms import updated_terms
from gmmbo.service.bo.model import FittedModel, posterior_mean
from gmmbo.service.bo.outcomes import Outcomes, outcome_acquisition
from gmmbo.service.bo.selection import ModelState, fit_gp, model_from_state, model_state
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.subset import MAX_EXACT, TrainingSet, training_set
from gmmbo.service.bo.trust_region import TrustRegion, trust_region

#: Two unit-cube points closer than this (max-norm) are the same policy.
DUPLICATE_TOLERANCE = 1e-6
#: Completed trials needed before a GP is fitted.
MIN_OBSERVATIONS = 2


@dataclass(frozen=True)
class AcquisitionSettings:
    """How hard the acquisition optimiser works: the main lever on ask latency."""

    num_restarts: int = 4
    raw_samples: int = 256
    max_iterations: int = 30
    mc_samples: int = 128
    #: A single ask while other trials are pending: ``"believer"`` (LogEI on the GP
    #: conditioned on the pending trials at their posterior mean) or ``"qlognei"``
    #: (qLogNEI with them as ``X_pending``). ``suggest`` with ``count >= 2`` uses qLogNEI;
    #: the service's batches are ``bo.batch``'s (this single-trial acquisition, greedily).
    pending_strategy: Literal["believer", "qlognei"] = "believer"
    fit_restarts: int = 2
    #: Trials after the first of a batch (``gmmbo.service.bo.batch.suggest_batch``): the
    #: best pool points polished by this many L-BFGS-B iterations (0: the pool point as is)
    #: from this many starts.
    polish_iterations: int = 10
    polish_starts: int = 2


#: ``GMMBO_ACQUISITION_EFFORT=fast``: a few restarts, samples and iterations, for servers
#: whose suggestions' quality is not what is measured (the tests', the ``--quick``
#: benchmarks'); the service's default is ``AcquisitionSettings()``.
FAST_ACQUISITION = AcquisitionSettings(
    num_restarts=2,
    raw_samples=32,
    max_iterations=15,
    mc_samples=32,
    fit_restarts=1,
    polish_iterations=5,
    polish_starts=1,
)


def acquisition_for_effort(effort: Literal["default", "fast"]) -> AcquisitionSettings:
    """The optimiser's settings for ``Settings.acquisition_effort``."""
    return FAST_ACQUISITION if effort == "fast" else AcquisitionSettings()


@dataclass(frozen=True)
class StudyData:
    """What the policy reads about a study.

    Attributes:
        completed_x: ``n x d`` unit-cube vectors of completed trials.
        completed_y: ``n`` objective values, in the objective's units.
        pending_x: ``p x d`` vectors of pending trials.
        n_trials: trials created so far, any status: the next Sobol index.
        failed_x: ``m x d`` vectors of trials told failed (reason ``reported``), or
            ``None`` if there are none.
        trust_region: the study's ``trust_region`` (``gmmbo.service.bo.trust_region``), or
            ``None``: the acquisition is optimised over the whole cube.
        divergence_bound: every suggestion within this PPK distance of ``space.centre``
            (``gmmbo.service.bo.divergence``), or ``None``.
        start_at_centre: trial 0 is the space's centre (``initial_points``).
        completed_yvar: ``n`` known noise variances of ``completed_y`` (squared standard
            errors; 0 where a trial gave none), or ``None`` if no trial gave one.
        max_exact: above this many completed trials the GP is fitted on a local subset
            (``training``, ``gmmbo.service.bo.subset``); ``None``: always on every trial.
    """

    space: PolicySpace
    kernel: KernelName
    goal: Goal
    n_initial: int
    seed: int
    completed_x: Tensor
    completed_y: Tensor
    pending_x: Tensor
    n_trials: int
    failed_x: Tensor | None = None
    trust_region: TrustRegionSpec | None = None
    divergence_bound: float | None = None
    completed_yvar: Tensor | None = None
    start_at_centre: bool = True

    #: Several objectives or outcome constraints: every modelled metric's observations
    #: (``completed_y`` is their first column); ``None`` for a single objective.
    outcomes: Outcomes | None = None
    max_exact: int | None = MAX_EXACT

    @cached_property
    def training(self) -> TrainingSet:
        """The completed trials the study's GP is fitted on: all of them, or past
        ``max_exact`` (single objective only) the local subset."""
        limit = self.max_exact if self.outcomes is None else None
        return training_set(
            self.completed_x,
            self.completed_y,
            self.completed_yvar,
            sign=self.sign,
            max_exact=limit,
        )

    def yvar_column(self, extra: int = 0) -> Tensor | None:
        """The training set's known noise variances as ``(m + extra) x 1``, 0 for the
        ``extra`` rows after them (``None`` if no trial gave one)."""
        yvar = self.training.yvar
        if yvar is None:
            return None
        return torch.cat([yvar, yvar.new_zeros(extra)]).unsqueeze(-1)

    @property
    def sign(self) -> float:
        """+1 to maximise, −1 to minimise: acquisition always maximises ``sign · y``."""
        return 1.0 if self.goal == "maximize" else -1.0


@dataclass
class Suggestion:
    """The next ``count`` policies, as ``count x d`` unit-cube vectors."""

    x: Tensor
    source: Suggester
    model: FittedModel | None = None


def uses_sobol(data: StudyData) -> bool:
    """Whether the next trial comes from the initial design."""
    return data.n_trials < data.n_initial or data.completed_y.numel() < MIN_OBSERVATIONS


def sobol_points(data: StudyData, count: int, *, skip: int | None = None) -> Tensor:
    """Trials ``skip .. skip + count − 1`` of the study's Sobol sequence (``count x d``)."""
    start = data.n_trials if skip is None else skip
    return data.space.sobol(count, seed=data.seed, skip=start)


def initial_points(data: StudyData, count: int) -> Tensor:
    """The next ``count`` trials of the initial design (``count x d``): the study's Sobol
    points, except that trial 0 is the space's centre (unless ``start_at_centre`` is off):
    the policy a space was built around (``SpaceSpec.centre``, e.g. a demonstration), so
    the study measures where it starts before it searches around it, or else the middle of
    the unit cube (every box's middle), which is where a user who drew the boxes around a
    nominal policy put it (Ax's default design starts there too)."""
    points = sobol_points(data, count)
    if data.n_trials == 0 and data.start_at_centre:
        centre = data.space.centre
        points[0] = 0.5 if centre is None else data.space.encode(centre)
    return points


def fit_study_model(
    data: StudyData,
    *,
    warm_start: ModelState | None = None,
    settings: AcquisitionSettings | None = None,
) -> FittedModel:
    """Fit the study's GP on its training set (``StudyData.training``)."""
    settings = settings or AcquisitionSettings()
    model = fit_gp(
        data.space,
        data.kernel,
        data.training.x,
        data.training.y.unsqueeze(-1),
        warm_start=warm_start,
        n_restarts=settings.fit_restarts,
        seed=data.seed,
        train_yvar=data.yvar_column(),
    )
    if not data.training.local:
        return model
    return replace(model, n_data=int(data.completed_y.numel()))


def _acquisition(
    data: StudyData,
    model: FittedModel,
    count: int,
    settings: AcquisitionSettings,
    others: Sequence[FittedModel] = (),
) -> AcquisitionFunction:
    """The (log-valued) acquisition function of the next ``count`` trials.

    Args:
        model: the GP of ``completed_y``; others: with ``data.outcomes``, the GPs of its
            other columns, in order.
    """
    if data.outcomes is not None:
        # Pruning the baseline draws from torch's global generator: seeded, so that a
        # seeded study's suggestion is a function of its data.
        with _GLOBAL_RNG, torch.random.fork_rng():
            torch.manual_seed(data.seed + data.n_trials)
            return outcome_acquisition(
                data.outcomes,
                [model, *others],
                data.completed_x,
                data.pending_x,
                count,
                mc_samples=settings.mc_samples,
                seed=data.seed + data.n_trials,
            )
    best = (data.sign * data.completed_y).max() * data.sign
    maximize = data.goal == "maximize"
    if count == 1 and data.pending_x.shape[0] == 0:
        return CachedPosteriorLogEI(model.model, best_f=best, maximize=maximize)
    if count == 1 and settings.pending_strategy == "believer":
        # Kriging believer (Ginsbourger, Le Riche & Carraro 2010): pretend each pending
        # trial returned the posterior mean there. The posterior variance at pending
        # policies collapses, so their expected improvement vanishes and the next worker
        # is sent elsewhere, at the cost of one LogEI instead of an MC qLogNEI (measured at
        # n = 50, K = 4, D = 3: 0.5 s instead of 2.5-3 s per ask).
        believed = posterior_mean(model.model, data.pending_x)
        x = torch.cat([data.training.x, data.pending_x])
        believer = model_from_state(
            data.space,
            x,
            torch.cat([data.training.y, believed]).unsqueeze(-1),
            model_state(model),
            # The model's terms, extended by the pending trials' pairs only.
            terms=updated_terms(model.terms, data.space, model.kernel, x),
            train_yvar=data.yvar_column(data.pending_x.shape[0]),
        )
        if believer is not None:
            # The fantasies are data (Ginsbourger et al.): their believed values count in
            # the best value too. Against the observed best alone, a pending trial
            # predicted better than every observation kept its neighbours' expected
            # improvement, and parallel workers got near-identical policies (in the 8 x 25
            # stress run 85 of 192 GP trials had another within 0.01 in the unit cube).
            best = (data.sign * torch.cat([data.completed_y, believed])).max() * data.sign
            return CachedPosteriorLogEI(believer.model, best_f=best, maximize=maximize)
    sampler = SobolQMCNormalSampler(
        sample_shape=torch.Size([settings.mc_samples]), seed=data.seed + data.n_trials
    )
    return qLogNoisyExpectedImprovement(
        model.model,
        X_baseline=data.training.x,
        sampler=sampler,
        objective=LinearMCObjective(torch.tensor([data.sign], dtype=DTYPE)),
        X_pending=data.pending_x if data.pending_x.shape[0] else None,
        prune_baseline=True,
    )


def _replace_duplicates(data: StudyData, candidates: Tensor) -> Tensor:
    """Swap candidates that repeat a known or an earlier candidate for fresh Sobol points."""
    known = known_points(data)
    out = candidates.clone()
    spare = 0
    for i in range(out.shape[0]):
        others = torch.cat([known, out[:i]])
        while others.shape[0] and (others - out[i]).abs().amax(-1).min() < DUPLICATE_TOLERANCE:
            # Points past the trial numbers in use: never a point the design already gave.
            out[i] = sobol_points(data, 1, skip=data.n_trials + 1000 + spare)[0]
            spare += 1
    return out


#: Held while torch's global generator is seeded for one study's acquisition optimisation.
_GLOBAL_RNG = threading.Lock()


def _bounded(data: StudyData, x: Tensor) -> Tensor:
    """``x`` (``n x d``) with the points beyond the study's divergence bound pulled back
    towards the space's centre (unchanged without a bound)."""
    if data.divergence_bound is None or data.space.centre is None:
        return x
    centre = data.space.encode(data.space.centre)
    return within_bound(data.space, x, centre, data.divergence_bound)


def region_of(data: StudyData, model: FittedModel) -> TrustRegion | None:
    """The study's trust region after its completed trials (``None`` without one); a
    ``euclidean`` model's lengthscales stretch it."""
    if data.trust_region is None or data.completed_y.numel() == 0:
        return None
    lengthscales = None
    if model.kernel == "euclidean":
        lengthscales = torch.tensor(model.hyperparameters()["lengthscales"], dtype=DTYPE)
    return trust_region(
        data.trust_region,
        data.completed_x,
        data.completed_y,
        sign=data.sign,
        n_initial=data.n_initial,
        lengthscales=lengthscales,
    )


def _within_box(bounds: Tensor, box: Tensor) -> Tensor:
    """``bounds`` (``2 x d``) cut to ``box`` (``2 x d``) where they overlap; a coordinate
    where they do not keeps ``bounds``."""
    low, high = torch.maximum(bounds[0], box[0]), torch.minimum(bounds[1], box[1])
    keep = low > high
    return torch.stack([torch.where(keep, bounds[0], low), torch.where(keep, bounds[1], high)])


def _gen_candidates(
    initial_conditions: Tensor,
    acquisition_function: AcquisitionFunction,
    *args: Any,
    **kwargs: Any,
) -> tuple[Tensor, Tensor]:
    """BoTorch's ``gen_candidates_scipy`` with "no fixed features" passed as ``None``.

    ``optimize_acqf`` hands its candidate generator an empty dict of fixed features, and
    for any dict, empty or not, ``gen_candidates_scipy``'s objective rebuilds each
    evaluation's ``b x q x d`` input column by column (``fix_features``: ``d`` slice copies
    in the forward pass and ``d`` more in autograd's backward, for an identity map). The
    values and gradients are the same; measured at n = 50 (K = 4, D = 3, d = 39), a cold
    ``suggest`` spent about a quarter of its CPU there.

    Returns:
        The candidates (``b x q x d``) and their acquisition values (``b``).
    """
    if not kwargs.get("fixed_features"):
        kwargs["fixed_features"] = None
    return gen_candidates_scipy(initial_conditions, acquisition_function, *args, **kwargs)


def _optimize_seeded(
    data: StudyData,
    acquisition: AcquisitionFunction,
    count: int,
    settings: AcquisitionSettings,
    bounds: Tensor,
    *,
    every_restart: bool = False,
) -> tuple[Tensor, Tensor | None]:
    """``optimize_acqf`` over ``bounds`` (``2 x d``) with torch's global generator seeded
    from the study (reproducible raw samples) and restored afterwards; the caller holds
    ``_GLOBAL_RNG``.

    Returns:
        The candidates, ``count x d`` (before reshaping), and ``None``; with
        ``every_restart`` (``count`` 1 only) every restart's end point, ``r x 1 x d``, and
        its acquisition value, ``r``: BoTorch's best is their argmax, so the end point at
        the argmax is what the call without ``every_restart`` returns.
    """
    torch_state = torch.random.get_rng_state()
    torch.manual_seed(data.seed + data.n_trials)
    try:
        with warnings.catch_warnings():
            # Flat acquisition surfaces (e.g. a saturated kernel early on) are expected; the
            # optimiser still returns its best point and we check it for duplicates below.
            warnings.simplefilter("ignore", BadInitialCandidatesWarning)
            warnings.simplefilter("ignore", OptimizationWarning)
            warnings.simplefilter("ignore", RuntimeWarning)
            candidates, values = optimize_acqf(
                acquisition,
                bounds=bounds,
                q=count,
                num_restarts=settings.num_restarts,
                raw_samples=settings.raw_samples,
                options={
                    "maxiter": settings.max_iterations,
                    # All restarts in one batched L-BFGS-B; all raw samples in one call:
                    # per-call overhead, not arithmetic, dominates at these sizes.
                    "batch_limit": settings.num_restarts,
                    "init_batch_limit": settings.raw_samples,
                    "sample_around_best": True,
                },
                sequential=count > 1,
                return_best_only=not every_restart,
                retry_on_optimization_warning=False,
                gen_candidates=_gen_candidates,
            )
    finally:
        torch.random.set_rng_state(torch_state)
    return candidates, (values if every_restart else None)


def suggest(
    data: StudyData,
    count: int = 1,
    *,
    model: FittedModel | None = None,
    warm_start: ModelState | None = None,
    settings: AcquisitionSettings | None = None,
    failures: FailureModel | None = None,
    others: Sequence[FittedModel] = (),
) -> Suggestion:
    """The next ``count`` policies of a study.

    Args:
        data: the study's trials.
        count: how many policies (a batch for parallel workers).
        model: a GP already fitted on exactly ``data``'s completed trials (reused as is).
        warm_start: hyperparameters to start a new fit from.
        settings: the optimiser's effort.
        failures: the failure model of exactly ``data``'s completed and failed trials
            (fitted here if ``None`` and ``data`` has failed trials).
        others: with ``data.outcomes``, the GPs of its columns after the first (the
            caller fits them; see ``gmmbo.service.bo.outcomes``).

    Returns:
        ``count x d`` unit-cube vectors, where they came from, and the model used.
    """
    settings = settings or AcquisitionSettings()
    if uses_sobol(data):
        return Suggestion(_bounded(data, initial_points(data, count)), "sobol")
    if model is None:
        model = fit_study_model(data, warm_start=warm_start, settings=settings)
    failures = study_failures(data, failures)
    acquisition = study_acquisition(data, model, count, settings, failures, others)
    bounds = search_bounds(data, model)
    # optimize_acqf draws its raw samples from torch's global generator (its API takes no
    # generator): seed it, holding a lock, so that two studies asked at once on the
    # service's threads cannot reseed or restore it under each other.
    with _GLOBAL_RNG:
        candidates, _ = _optimize_seeded(data, acquisition, count, settings, bounds)
    return Suggestion(finish_candidates(data, candidates, count), "gp", model)


def study_failures(data: StudyData, failures: FailureModel | None) -> FailureModel | None:
    """``failures``, or the failure model of ``data`` fitted here if it has failed trials."""
    if failures is None and data.failed_x is not None:
        failures = fit_failure_model(
            data.space, data.completed_x, data.failed_x, seed=data.seed, n_restarts=1
        )
    return failures


def study_acquisition(
    data: StudyData,
    model: FittedModel,
    count: int,
    settings: AcquisitionSettings,
    failures: FailureModel | None = None,
    others: Sequence[FittedModel] = (),
) -> AcquisitionFunction:
    """What ``suggest`` maximises for the next ``count`` trials of ``data``: the path's
    acquisition (``_acquisition``) weighed by the probability of success and penalised
    beyond the divergence bound, where the study has them."""
    acquisition = _acquisition(data, model, count, settings, others)
    if failures is not None:
        acquisition = weigh_by_success(acquisition, failures)
    if data.divergence_bound is not None and data.space.centre is not None:
        acquisition = penalise_divergence(
            acquisition,
            data.space,
            data.space.encode(data.space.centre),
            data.divergence_bound,
        )
    return acquisition


def search_bounds(data: StudyData, model: FittedModel) -> Tensor:
    """``2 x d``: where ``suggest`` searches: the unit cube, or the study's trust region,
    cut to the training subset's box when the GP is fitted on a local subset."""
    region = region_of(data, model)
    bounds = data.space.bounds if region is None else region.bounds
    if data.training.local:
        bounds = _within_box(bounds, data.training.box())
    return bounds


def finish_candidates(data: StudyData, candidates: Tensor, count: int) -> Tensor:
    """An optimiser's ``count`` candidates as ``suggest`` returns them (``count x d``):
    clamped to the cube, within the divergence bound, duplicates of known trials or of
    each other replaced by fresh Sobol points."""
    candidates = candidates.detach().reshape(count, data.space.dim).clamp(0.0, 1.0)
    if not torch.isfinite(candidates).all():  # pragma: no cover - defensive
        candidates = sobol_points(data, count, skip=data.n_trials + 1000)
    candidates = _bounded(data, candidates)
    return _bounded(data, _replace_duplicates(data, candidates))


def restart_ends(
    data: StudyData,
    acquisition: AcquisitionFunction,
    settings: AcquisitionSettings,
    bounds: Tensor,
) -> tuple[Tensor, Tensor]:
    """``suggest``'s search for one trial, every restart kept: their end points (``r x d``)
    and acquisition values (``r``). The argmax's row, through ``finish_candidates``, is
    exactly ``suggest(data, 1)``'s trial (same seed, same raw samples, same optimiser)."""
    with _GLOBAL_RNG:
        ends, values = _optimize_seeded(data, acquisition, 1, settings, bounds, every_restart=True)
    assert values is not None
    return ends.detach().reshape(-1, data.space.dim), values.detach().reshape(-1)


def known_points(data: StudyData) -> Tensor:
    """``m x d``: every completed, pending and failed trial's vector (what a new trial must
    not repeat, within ``DUPLICATE_TOLERANCE``)."""
    failed = [] if data.failed_x is None else [data.failed_x]
    return torch.cat([data.completed_x, data.pending_x, *failed])


__all__ = [
    "DUPLICATE_TOLERANCE",
    "FAST_ACQUISITION",
    "AcquisitionSettings",
    "StudyData",
    "Suggestion",
    "acquisition_for_effort",
    "finish_candidates",
    "fit_study_model",
    "known_points",
    "region_of",
    "restart_ends",
    "search_bounds",
    "study_acquisition",
    "study_failures",
    "suggest",
    "uses_sobol",
]

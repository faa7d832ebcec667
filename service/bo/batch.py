"""Several trials served by one computation: one acquisition search, then a pool drawn from.

When asks on one study arrive while it computes (``gmmbo.service.operations``), when one ask
wants several trials, and when the service prepares the next asks of a study's workers, the
study needs ``q >= 2`` trials at once on one model. Three ways to get them, measured at
q = 4, n = 40 (K = 3, D = 2, ``gmm-ard``, default effort):

* joint qLogNEI (BoTorch's ``optimize_acqf`` with ``q``): 37 s of CPU;
* each trial as a single ask after the earlier ones (``suggest_batch(pooled=False)``: the
  Kriging believer, one full ``optimize_acqf`` per trial): 7.9 s, ``q`` times a single ask;
* :func:`suggest_batch`: the first trial's search, kept whole, then greedy picks.

:func:`suggest_batch` runs the first trial's search exactly as a single ask would
(``suggest``: same seed, raw samples, restarts; its trial is that ask's) but keeps every
restart's end point. With them it builds a *pool*: the end points, ``raw_samples`` Sobol
points of the search box, and Gaussian perturbations around the end points and the best
trials (the regions the acquisition favours). Each next trial is the pool point that
maximises the acquisition with the earlier picks pending (for a single objective the
believer's: the GP conditioned on them at its posterior mean, whose variance collapses
there, with their believed values counted in the best value, so a pick repels the next ones
even where the GP predicts an improvement), never within ``DUPLICATE_TOLERANCE`` of a trial
or an earlier pick, then polished by a few L-BFGS-B iterations. (Without the believed best,
as the service had it before session 10, trials predicted better than every observation
kept their expected improvement however close they were: at n = 40, q = 8 five of eight
trials in turn were within 0.015 of each other in the unit cube.) That is BoTorch's
``optimize_acqf_discrete`` (sequential conditioning over a fixed set of choices, each pick
``X_pending`` for the next) over a pool seeded by a continuous search, plus a local polish:
a pool evaluation costs about one raw-sample pass (and after the second pick only its best
points are evaluated again), a polish a third of a search, so the trials after the first
cost a fraction of a search each. Measured with ``benchmarks.batch`` (K = 4, D = 3, 4
pending, q = 8, default effort, CPU on one thread, a machine at load 10-12): ``gmm-ard``
2.80 s in turn against 1.41 s at n = 40, 4.36 s against 1.72 s at n = 100; ``trajectory``
and ``ppk-smooth`` at n = 16: 2.16 s against 1.01 s, 1.85 s against 1.18 s. The
local-penalisation idea of González et al. (2016, "Batch Bayesian optimization via local
penalization": one acquisition, its maximisers repelled by the batch so far) is the same
trade; the believer gives the repulsion from the GP itself instead of a Lipschitz estimate.

Studies with several objectives or outcome constraints keep the trials in turn (their
acquisitions are MC functions with the pending trials as ``X_pending``; no believer).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import torch
from botorch.acquisition import AcquisitionFunction
from botorch.exceptions.warnings import OptimizationWarning
from botorch.generation.gen import gen_candidates_scipy
from torch import Tensor

from gmmbo.service.bo.failures import FailureModel
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.space import DTYPE
from gmmbo.service.bo.suggest import (
    DUPLICATE_TOLERANCE,
    AcquisitionSettings,
    StudyData,
    Suggestion,
    finish_candidates,
    fit_study_model,
    known_points,
    restart_ends,
    search_bounds,
    study_acquisition,
    study_failures,
    suggest,
    uses_sobol,
)

#: The pool's perturbations: this many per centre and scale, at these standard deviations
#: (fractions of the search box's width), around the restarts' ends and the best trials.
PERTURBATIONS = 16
SCALES = (0.02, 0.1)
BEST_TRIALS = 5
#: Pool points evaluated per acquisition call (memory: ``chunk x n`` cross kernels).
CHUNK = 512
#: Pool points evaluated again for each pick after the second (``pick_from_pool``), and
#: how far (log units) a point's old value may lie below the best's and still be evaluated
#: again: the believer's GP re-standardises its outcomes with each pick, which raised values
#: by up to 0.72 (a factor 2 in EI) at n = 12.
SCREEN = 32
LAZY_MARGIN = 1.0


def suggest_batch(
    data: StudyData,
    counts: Sequence[int],
    *,
    model: FittedModel | None = None,
    settings: AcquisitionSettings | None = None,
    failures: FailureModel | None = None,
    others: Sequence[FittedModel] = (),
    pooled: bool = True,
) -> list[Suggestion]:
    """One suggestion per ask, ``counts[i] x d`` each, in the order of ``counts``.

    The asks still in the initial design get their Sobol points, each as if asked alone
    right after the earlier ones (their trials pending, the Sobol index that asks one after
    the other would have had). The trials after them come from one acquisition search and
    its pool (the module's docstring). With one trial in all, or several objectives, or
    outcome constraints, or without ``pooled``, every ask is ``suggest``'s in turn, as if
    asked alone after the earlier ones (a full search each: what the service did before the
    pool): a single ask's suggestion does not change.

    Args:
        data: the study as the first ask sees it.
        counts: each ask's number of trials.
        model: a GP fitted on ``data``'s completed trials (needed once any ask is past the
            initial design; fitted here otherwise).
        failures: the failure model of ``data`` (see ``suggest``).
        others: the GPs of the study's other modelled metrics (see ``suggest``).
        pooled: the trials past the initial design from one search (else in turn).
    """
    settings = settings or AcquisitionSettings()
    out: list[Suggestion] = []
    pending = data.pending_x
    for i, count in enumerate(counts):
        step = dataclasses.replace(
            data, pending_x=pending, n_trials=data.n_trials + sum(s.x.shape[0] for s in out)
        )
        if pooled and sum(counts[i:]) >= 2 and data.outcomes is None and not uses_sobol(step):
            out.extend(_from_one_search(step, counts[i:], model, settings, failures, others))
            break
        suggestion = suggest(
            step, count, model=model, settings=settings, failures=failures, others=others
        )
        out.append(suggestion)
        pending = torch.cat([pending, suggestion.x])
    return out


def _from_one_search(
    data: StudyData,
    counts: Sequence[int],
    model: FittedModel | None,
    settings: AcquisitionSettings,
    failures: FailureModel | None,
    others: Sequence[FittedModel],
) -> list[Suggestion]:
    """``sum(counts)`` trials of a study past its initial design: the first ``suggest``'s,
    the others greedy picks from the pool (``pick_from_pool``), split by ``counts``."""
    if model is None:
        model = fit_study_model(data, settings=settings)
    failures = study_failures(data, failures)
    bounds = search_bounds(data, model)
    acquisition = study_acquisition(data, model, 1, settings, failures, others)
    ends, end_values = restart_ends(data, acquisition, settings, bounds)
    picks = [finish_candidates(data, ends[int(end_values.argmax())], 1)]
    pool = candidate_pool(data, ends, bounds, settings.raw_samples)
    values: Tensor | None = None  # the pool's under the last acquisition: evaluated at pick 2
    for k in range(1, sum(counts)):
        step = dataclasses.replace(
            data, pending_x=torch.cat([data.pending_x, *picks]), n_trials=data.n_trials + k
        )
        acquisition = study_acquisition(step, model, 1, settings, failures, others)
        x, values = pick_from_pool(acquisition, pool, values, known_points(step), bounds, settings)
        picks.append(finish_candidates(step, x, 1))
    x = torch.cat(picks)
    out: list[Suggestion] = []
    start = 0
    for count in counts:
        out.append(Suggestion(x[start : start + count], "gp", model))
        start += count
    return out


def candidate_pool(data: StudyData, ends: Tensor, bounds: Tensor, n_sobol: int) -> Tensor:
    """The points the trials after the first are picked from, ``p x d``, within ``bounds``
    (``2 x d``): the restarts' ends (``r x d``), ``n_sobol`` scrambled Sobol points of the
    box, and ``PERTURBATIONS`` Gaussian perturbations per scale around each end and each of
    the ``BEST_TRIALS`` best training trials. Seeded from the study, on generators of its
    own (torch's global one is not touched)."""
    low, high = bounds[0], bounds[1]
    width = high - low
    seed = data.seed + data.n_trials
    engine = torch.quasirandom.SobolEngine(data.space.dim, scramble=True, seed=seed)
    sobol = low + width * engine.draw(n_sobol, dtype=DTYPE)
    best = (data.sign * data.training.y).argsort(descending=True)[:BEST_TRIALS]
    centres = torch.cat([ends, data.training.x[best]])
    generator = torch.Generator().manual_seed(seed)
    around = [
        centres.unsqueeze(1)
        + scale
        * width
        * torch.randn(
            centres.shape[0], PERTURBATIONS, data.space.dim, dtype=DTYPE, generator=generator
        )
        for scale in SCALES
    ]
    pool = torch.cat([ends, sobol, *(a.reshape(-1, data.space.dim) for a in around)])
    return torch.minimum(torch.maximum(pool, low), high)


def pool_values(acquisition: AcquisitionFunction, points: Tensor) -> Tensor:
    """``acquisition`` (a single-trial one) at ``points`` (``p x d``): ``p`` values, NaN as
    ``-inf``."""
    with torch.no_grad():
        values = torch.cat([acquisition(chunk.unsqueeze(-2)) for chunk in points.split(CHUNK)])
    return torch.nan_to_num(values, nan=float("-inf"))


def pick_from_pool(
    acquisition: AcquisitionFunction,
    pool: Tensor,
    values: Tensor | None,
    known: Tensor,
    bounds: Tensor,
    settings: AcquisitionSettings,
) -> tuple[Tensor, Tensor]:
    """The pool point (``pool``: ``p x d``) of highest ``acquisition`` (a single-trial one)
    that is not within ``DUPLICATE_TOLERANCE`` of ``known`` (``m x d``), polished by
    ``settings.polish_iterations`` of L-BFGS-B within ``bounds`` from the best
    ``settings.polish_starts`` of them.

    ``values``: the pool's values under the previous pick's acquisition (``p``), or
    ``None`` to evaluate the whole pool. With the believer, a pick pending only lowers the
    acquisition (the GP's mean stays, its variance shrinks, the best value can only rise),
    up to the outcome's re-standardisation, so the old values bound the new ones from
    above to within ``LAZY_MARGIN`` and only the best of them are evaluated again (lazy
    greedy): the ``SCREEN`` best, then every one within the margin of the best
    ``polish_starts``. For an acquisition where that does not hold (qLogNEI) this is a
    screen of the pool by its last values.

    Returns:
        The point, ``d`` (the caller still checks the polished point for duplicates:
        ``finish_candidates``), and the pool's values for the next pick (``p``: fresh
        where evaluated, the old bound elsewhere, ``-inf`` at known points).
    """
    if values is None:
        values = pool_values(acquisition, pool)
        fresh = torch.ones(pool.shape[0], dtype=torch.bool)
    else:
        values = values.clone()
        fresh = torch.zeros(pool.shape[0], dtype=torch.bool)
    if known.shape[0]:
        near = torch.cdist(pool, known, p=float("inf")).amin(-1) < DUPLICATE_TOLERANCE
        values = values.masked_fill(near, float("-inf"))
        fresh |= near
    n_starts = min(max(1, settings.polish_starts), pool.shape[0])
    stale = values.topk(min(SCREEN, pool.shape[0])).indices
    stale = stale[~fresh[stale]]
    while stale.numel():
        values[stale] = pool_values(acquisition, pool[stale])
        fresh[stale] = True
        # Every point whose old value, plus the margin, could beat the starts is fresh.
        threshold = values.topk(n_starts).values[-1] - LAZY_MARGIN
        stale = torch.nonzero(~fresh & (values > threshold)).flatten()
    starts = values.topk(n_starts).indices
    best = pool[starts[0]]
    if settings.polish_iterations <= 0 or not torch.isfinite(values[starts[0]]):
        return best, values
    with warnings.catch_warnings():
        # A flat or saturated surface ends the polish early: its start stands.
        warnings.simplefilter("ignore", OptimizationWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        polished, polished_values = gen_candidates_scipy(
            pool[starts].unsqueeze(-2),
            acquisition,
            lower_bounds=bounds[0],
            upper_bounds=bounds[1],
            options={"maxiter": settings.polish_iterations},
        )
    i = int(polished_values.argmax())
    point = polished[i, 0].detach()
    repeats = known.shape[0] > 0 and bool(
        (known - point).abs().amax(-1).min() < DUPLICATE_TOLERANCE
    )
    if bool(polished_values[i] > values[starts[0]]) and not repeats:
        return point, values
    return best, values


__all__ = ["candidate_pool", "pick_from_pool", "pool_values", "suggest_batch"]

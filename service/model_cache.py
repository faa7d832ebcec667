"""The per-study model cache: fitted GPs, their kernel terms, and the fits that make them.

``StudyOperations`` asks this cache for a study's GP; the cache decides whether to reuse,
wait or fit:

* **Single-flight fits.** Every fit registers in its study's entry under its identity (the
  digest of the completed trials it is fitted on, and for ``auto`` whether it may compare
  the candidate kernels) before it starts: an ask's synchronous fit, a background refit
  after a tell, a fit a model read needs. A second caller of an identical fit waits for the
  first's result instead of running it again (``FitStats.joined`` counts them).
* **Background refits.** After a tell or an attach (``schedule``) a thread refits the GP on
  the new data in the fit worker (``gmmbo.service.fitting``), so that the next ask finds it.
* **Carried hyperparameters.** An ask of a study with pending trials may use the last fit's
  hyperparameters on the new data while a refit catches up, as long as that fit saw all but
  ``MAX_FIT_LAG`` of the observations; with several trials pending (several workers, whose
  tells outrun the refits), all but ``MAX_PARALLEL_FIT_LAG`` (``allowed_fit_lag``).
* **Reproducible seeded studies.** A study created with a ``seed`` asking with no pending
  trial (one worker) always gets a GP whose hyperparameters were fitted on exactly its
  data (``exact``), and every fit of a seeded study is warm-started from the model the
  study's previous ask used (``StudyModels.asked_state``), never from a refit that happened
  to finish on other data: the fit, and so the trial, is a function of the data and the
  seed, whatever finished first. After a restart (or with ``gp_cache_size = 0``) a seeded
  study's first fit starts cold.

Fitted models live in a bounded LRU cache (``gp_cache_size``); their hyperparameters are
saved in the database, so after a restart the first fit of an unseeded study is
warm-started too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import torch

from gmmbo.client.schema import FittedKernelName, GMMPolicy, ModelSummary, StudyCreate
from gmmbo.service.bo.errors import ModelFittingError
from gmmbo.service.bo.failures import FailureModel, fit_failure_model, has_failure_data
from gmmbo.service.bo.kernels.terms import AnyTerms, updated_terms
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.outcomes import OutcomeConstraint, Outcomes
from gmmbo.service.bo.selection import (
    ModelState,
    comparison_due,
    model_from_state,
    model_state,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import StudyData
from gmmbo.service.errors import NotFoundError
from gmmbo.service.fitting import FitRunner
from gmmbo.service.settings import Settings
from gmmbo.service.storage import Storage, StudyRecord, StudySnapshot, TrialRecord
from gmmbo.service.storage.records import thaw_json

logger = logging.getLogger("gmmbo.model_cache")

#: Hyperparameters fitted on at least (1 − MAX_FIT_LAG) of the observations are reused by
#: asks while a refit runs; staler ones make the ask wait for a fit.
MAX_FIT_LAG = 0.1

#: The same with several trials pending, as the stress runs of session 11 measured it
#: (``Settings.parallel_fit_lag``, whose default stays ``MAX_FIT_LAG``: off):
#: hyperparameters fitted on at least half the observations are reused. N workers tell N
#: trials per cycle, faster than one background refit fits them: with ``MAX_FIT_LAG``
#: every computation of their asks waited for a fit (issue 13, ``gmmbo_ask_phase_seconds``).
#: A lag of a half bounds how stale the hyperparameters get (the posterior is always on all
#: the data); the asks block on a fit at most about once per doubling of the data. Not the
#: default: the one quality run with it (8 workers, 10 seeds, unpaired) ended at a median
#: of 8.4e-4 against 4.9e-4 without it, which does not rule out a cost in rollouts.
MAX_PARALLEL_FIT_LAG = 0.5


def allowed_fit_lag(n: int, n_busy: int, parallel: float = MAX_FIT_LAG) -> int:
    """How many of ``n`` observations the hyperparameters an ask reuses may not have seen,
    with ``n_busy`` trials pending or other workers' asks answered with it:
    ``parallel`` of them (``Settings.parallel_fit_lag``) with two or more (several workers), else
    ``MAX_FIT_LAG``. One pending trial is a single worker's abandoned one as often as
    another worker's, and a single worker's refits keep up."""
    share = max(parallel, MAX_FIT_LAG) if n_busy >= 2 else MAX_FIT_LAG
    return int(share * n)


#: A fit's identity: the data digest, and whether an ``auto`` fit may compare kernels.
FitKey = tuple[str, bool]

#: How an ask got its GP: the cached model (``cached``), the last fit's hyperparameters on
#: its data (``carried``), the result of an identical fit another thread was running
#: (``awaited``), or a fit of its own (``fitted``).
ModelWay = Literal["cached", "carried", "awaited", "fitted"]


class AskModel(NamedTuple):
    """The GP an ask uses, how it was got (``ModelWay``), and how many observations the
    study's newest fit had not seen then (``None``: no fit yet)."""

    model: FittedModel
    way: ModelWay
    lag: int | None = None


def data_key(trials: Sequence[TrialRecord], metric: str) -> str:
    """A digest of the completed trials and their values: the data a GP is fitted on."""
    digest = hashlib.blake2b(digest_size=16)
    for trial in trials:
        if trial.status == "completed" and trial.values is not None:
            digest.update(f"{trial.id}={trial.values[metric]!r};".encode())
    return digest.hexdigest()


def known_variances(completed: Sequence[TrialRecord], metric: str) -> torch.Tensor | None:
    """The squared standard errors of ``metric`` of completed trials (``n``; 0 where a trial
    gave none), or ``None`` if none gave one: the study's GP then learns its noise alone."""
    sems = [(t.sems or {}).get(metric) for t in completed]
    if all(sem is None for sem in sems):
        return None
    # A standard error past 1e100 says as little as 1e100 (and its square must stay finite).
    return torch.tensor(
        [0.0 if s is None else min(float(s), 1e100) ** 2 for s in sems], dtype=DTYPE
    )


def is_reported_failure(trial: TrialRecord) -> bool:
    """Whether ``trial`` was told failed (an observation of failure of its policy)."""
    return trial.status == "failed" and trial.failure_reason == "reported"


def seed_from_id(study_id: str) -> int:
    """The seed of a study created without one."""
    return int(hashlib.blake2b(study_id.encode(), digest_size=4).hexdigest(), 16) % (2**31 - 1)


@dataclass
class StudyModels:
    """What one study keeps in memory between requests (all of it can be rebuilt)."""

    space: PolicySpace
    encoded: dict[str, torch.Tensor] = field(default_factory=dict)  # trial id -> d
    model_key: str | None = None
    model: FittedModel | None = None
    summary: ModelSummary | None = None
    fitted_n: int | None = None  # observations of the newest fit
    #: ``auto``: the newest comparison of candidate kernels, kept even when it finished after
    #: newer data arrived (then its choice applies to the next model built).
    choice: ModelState | None = None
    #: The fits in flight, by identity: an identical fit waits for the registered one.
    fitting: dict[FitKey, Future[FittedModel]] = field(default_factory=dict)
    #: The kernel in use's terms of the newest completed trials a model was built on (one
    #: entry): the next model extends them by the trials appended since.
    terms: dict[str, AnyTerms] = field(default_factory=dict)
    #: The state of the model the study's last GP ask used: a seeded study's warm start.
    asked_state: ModelState | None = None
    #: The failure model and the digest of the completed and failed trials it was fitted on.
    failures: tuple[str, FailureModel] | None = None
    #: The GPs of the other modelled metrics (several objectives, constraints) the asks
    #: used: metric -> (data key, model); each is the next ask's warm start.
    outcome_models: dict[str, tuple[str, FittedModel]] = field(default_factory=dict)
    #: The same fitted for reads (``GET /model?metric=``, ``/predict``) on data no ask has
    #: seen: kept apart, so that looking at a model never changes what a seeded study asks.
    outcome_reads: dict[str, tuple[str, FittedModel]] = field(default_factory=dict)


@dataclass
class FitStats:
    """What the cache's fits did (counters since the cache was made)."""

    run: int = 0  # fits computed
    joined: int = 0  # callers that waited for an identical fit in flight instead


class ModelCache:
    """The studies' fitted GPs, and where and when they are fitted.

    Args:
        storage: where the snapshots of background refits are read and fits' states saved.
        settings: ``gp_cache_size``, ``gp_fit_mode``, ``torch_threads``.
        fit_restarts: marginal-likelihood restarts per fit.
        background: refit after tells on a background thread.
    """

    def __init__(
        self, storage: Storage, settings: Settings, *, fit_restarts: int, background: bool
    ) -> None:
        self.storage = storage
        self.settings = settings
        self.fit_restarts = fit_restarts
        self.stats = FitStats()
        self.on_fit: Callable[[float], None] | None = None  # metrics hook: seconds per fit
        #: Called with the study's id after each background refit that fitted a model.
        self.on_refit: Callable[[str], None] | None = None
        self._lock = threading.Lock()
        self._entries: OrderedDict[str, StudyModels] = OrderedDict()
        self._queued: set[str] = set()
        self._executor = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="gmmbo-fit")
            if background
            else None
        )
        self._fits = FitRunner(settings.gp_fit_mode, settings.torch_threads)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
        self._fits.close()

    # ------------------------------------------------------------------ entries

    def entry(self, study: StudyRecord) -> StudyModels:
        """The study's entry; with ``gp_cache_size = 0`` a new one for this request only
        (nothing, no GP, is kept between requests)."""
        with self._lock:
            entry = self._entries.get(study.id)
            if entry is not None:
                self._entries.move_to_end(study.id)
                return entry
            entry = StudyModels(PolicySpace.from_spec(study.spec_model().space))
            if self.settings.gp_cache_size > 0:
                self._entries[study.id] = entry
                while len(self._entries) > self.settings.gp_cache_size:
                    self._entries.popitem(last=False)
            return entry

    @property
    def cached_studies(self) -> int:
        """How many studies' GPs are in memory (at most ``settings.gp_cache_size``)."""
        with self._lock:
            return len(self._entries)

    def forget(self, study_id: str) -> None:
        with self._lock:
            self._entries.pop(study_id, None)

    def cached_summary(self, entry: StudyModels, model: FittedModel) -> ModelSummary | None:
        """The summary kept for ``model``, if it is still the entry's model."""
        with self._lock:
            return entry.summary if entry.model is model else None

    def keep_summary(self, entry: StudyModels, model: FittedModel, summary: ModelSummary) -> None:
        with self._lock:
            if entry.model is model:
                entry.summary = summary

    # ------------------------------------------------------------------ data

    def study_data(self, snapshot: StudySnapshot, entry: StudyModels) -> StudyData:
        """What the engine reads of a snapshot, with the entry's cached encodings."""
        spec = snapshot.study.spec_model()
        metric = spec.primary.metric
        completed = [t for t in snapshot.trials if t.status == "completed" and t.values]
        pending = [t for t in snapshot.trials if t.status == "pending"]
        # Only a reported failure is the policy's: an expired lease is the worker's.
        failed = [t for t in snapshot.trials if is_reported_failure(t)]
        seed = spec.seed if spec.seed is not None else seed_from_id(snapshot.study.id)
        outcomes = None
        if len(spec.outcome_metrics) > 1:
            outcomes = Outcomes(
                y=torch.tensor(
                    [[float(t.values[m]) for m in spec.outcome_metrics] for t in completed],  # type: ignore[index]
                    dtype=DTYPE,
                ).reshape(len(completed), len(spec.outcome_metrics)),
                signs=tuple(1.0 if o.goal == "maximize" else -1.0 for o in spec.all_objectives),
                constraints=tuple(
                    OutcomeConstraint(len(spec.all_objectives) + j, c.op, c.bound)
                    for j, c in enumerate(spec.constraints)
                ),
                reference_point=(
                    tuple(spec.reference_point) if spec.reference_point is not None else None
                ),
            )
        return StudyData(
            space=entry.space,
            kernel=spec.kernel,
            goal=spec.primary.goal,
            n_initial=spec.n_initial,
            trust_region=spec.trust_region,
            divergence_bound=spec.divergence_bound,
            start_at_centre=spec.start_at_centre,
            seed=seed,
            completed_x=self._encode(completed, entry),
            completed_y=torch.tensor(
                [float(t.values[metric]) for t in completed],  # type: ignore[index]
                dtype=DTYPE,
            ),
            pending_x=self._encode(pending, entry),
            n_trials=snapshot.study.n_trials,
            failed_x=self._encode(failed, entry) if failed and spec.learn_failures else None,
            completed_yvar=known_variances(completed, metric),
            outcomes=outcomes,
        )

    def failure_model(
        self, snapshot: StudySnapshot, data: StudyData, entry: StudyModels
    ) -> FailureModel | None:
        """The failure model of ``data`` (``None`` without a reported failure and a
        success): the entry's if it was fitted on the same trials, else a new fit (tens of
        milliseconds: on the ask's thread)."""
        n_failed = 0 if data.failed_x is None else int(data.failed_x.shape[0])
        if data.failed_x is None or not has_failure_data(n_failed, data.completed_x.shape[0]):
            return None
        digest = hashlib.blake2b(digest_size=16)
        for trial in snapshot.trials:
            if (trial.status == "completed" and trial.values) or is_reported_failure(trial):
                digest.update(f"{trial.id}:{trial.status};".encode())
        key = digest.hexdigest()
        with self._lock:
            known = entry.failures
        if known is not None and known[0] == key:
            return known[1]
        try:
            model = fit_failure_model(data.space, data.completed_x, data.failed_x, seed=data.seed)
        except ModelFittingError:  # the study's asks go on without it, as before failures
            logger.warning("failure model fit failed", extra={"study_id": snapshot.study.id})
            return None
        if model is not None:
            with self._lock:
                entry.failures = (key, model)
        return model

    def encode(self, trials: Sequence[TrialRecord], entry: StudyModels) -> torch.Tensor:
        """The trials' unit-cube vectors (``n x d``), from the entry's cache where it has them."""
        return self._encode(trials, entry)

    @staticmethod
    def _encode(trials: Sequence[TrialRecord], entry: StudyModels) -> torch.Tensor:
        rows = []
        for trial in trials:
            vector = entry.encoded.get(trial.id)
            if vector is None:
                # Stored policies were checked against the space when they were stored.
                policy = GMMPolicy.model_validate(thaw_json(trial.policy))
                vector = entry.space.encode(policy)
                entry.encoded[trial.id] = vector
            rows.append(vector)
        if not rows:
            return torch.empty(0, entry.space.dim, dtype=DTYPE)
        return torch.stack(rows)

    # ------------------------------------------------------------------ models

    def for_ask(
        self,
        study: StudyRecord,
        data: StudyData,
        key: str,
        entry: StudyModels,
        *,
        exact: bool,
        others: int = 0,
    ) -> AskModel:
        """The GP an ask on ``data`` uses, as cheaply as it can be had:

        1. the cached model, if it was built on exactly these data (and, with ``exact``,
           its hyperparameters fitted on them);
        2. without ``exact``: the last fit's hyperparameters on these data (the exact
           posterior, hyperparameters one fit behind) while a background refit catches up,
           as long as that fit saw all but ``allowed_fit_lag`` of the observations;
        3. a fit on these data: the one in flight, or a new one.

        ``others``: other workers' asks answered with the model (``allowed_fit_lag``).
        Returns the model and how it was got (``ModelWay``: what an ask's latency hangs on).
        The model's state becomes the entry's ``asked_state``.
        """
        asked = self._for_ask(study, data, key, entry, exact=exact, others=others)
        with self._lock:
            entry.asked_state = model_state(asked.model)
        return asked

    def current(
        self, study: StudyRecord, data: StudyData, key: str, entry: StudyModels
    ) -> FittedModel:
        """The GP on ``data`` as an unseeded ask would get it, for reads (``predict``): not
        recorded as an ask's, so a read never changes a seeded study's next warm start."""
        return self._for_ask(study, data, key, entry, exact=False).model

    def _for_ask(
        self,
        study: StudyRecord,
        data: StudyData,
        key: str,
        entry: StudyModels,
        *,
        exact: bool,
        others: int = 0,
    ) -> AskModel:
        if exact:
            return self._fit_waiting(study, data, key, entry, compare=True)
        n = int(data.completed_y.numel())
        with self._lock:
            if entry.model_key == key and entry.model is not None:
                return AskModel(entry.model, "cached")
            in_flight = entry.fitting.get((key, True))
            previous = entry.model
            fitted_n = entry.fitted_n
        # Carried-over hyperparameters are only as good as the data they were fitted on:
        # within a tenth of the observations they barely move, but early on a few points
        # change them a lot (measured: with fits lagging 4-5 observations at n < 30, BO on
        # an instant objective was no better than random search). Several workers get more
        # (``allowed_fit_lag``): their tells outrun any refit.
        lag = None if fitted_n is None else n - fitted_n
        busy = int(data.pending_x.shape[0]) + others
        allowed = allowed_fit_lag(n, busy, self.settings.parallel_fit_lag)
        lag_ok = lag is not None and lag <= allowed
        # ``auto`` compares its candidates in background fits only: an ask that needs a
        # fit now refits the kernel in use (on the fit pool's other worker) rather than
        # wait for a comparison of every candidate.
        compares = data.kernel == "auto"
        if (
            in_flight is not None
            and (previous is None or not lag_ok)
            and not (compares and previous is not None)
        ):
            # A fit on exactly these data is running: wait for it.
            return AskModel(in_flight.result(), "awaited", lag)
        state = _newest_state(previous, entry.choice) or _saved_state(study)
        if state is not None and self._executor is not None and lag_ok:
            model = self._model_on(entry, data, state)
            if model is not None:
                with self._lock:
                    if entry.model_key != key:
                        entry.model_key, entry.model, entry.summary = key, model, None
                self.schedule(study.id)
                return AskModel(model, "carried", lag)
        # Without background fits (tests, and ``background=False``) nothing else would
        # ever compare the candidates: then the ask's own fit may.
        background = self._executor is not None
        asked = self._fit_waiting(
            study, data, key, entry, compare=not compares or previous is None or not background
        )
        if compares:
            self.schedule(study.id)  # the comparison this fit may have skipped
        return asked._replace(lag=lag)

    def fitted(
        self, study: StudyRecord, data: StudyData, key: str, entry: StudyModels
    ) -> FittedModel:
        """A GP whose hyperparameters were fitted on exactly ``data``: the cached one, the
        fit in flight's, or a new fit (what a model read needs)."""
        return self.fit(study, data, key, entry)

    def fit(
        self,
        study: StudyRecord,
        data: StudyData,
        key: str,
        entry: StudyModels,
        *,
        compare: bool = True,
    ) -> FittedModel:
        """The fit on ``data`` (single-flight): the cached result, or the identical fit in
        flight's, or this thread's own, registered so that others wait for it.

        Args:
            compare: ``auto`` only: whether the fit may compare the candidate kernels (see
                ``gmmbo.service.bo.selection.fit_gp``).
        """
        return self._fit_waiting(study, data, key, entry, compare=compare).model

    def _fit_waiting(
        self, study: StudyRecord, data: StudyData, key: str, entry: StudyModels, *, compare: bool
    ) -> AskModel:
        """``_fit_once`` waiting for a fit in flight: always a model."""
        asked = self._fit_once(study, data, key, entry, compare=compare, wait=True)
        assert asked is not None  # wait=True always gives a model
        return asked

    def _fit_once(
        self,
        study: StudyRecord,
        data: StudyData,
        key: str,
        entry: StudyModels,
        *,
        compare: bool,
        wait: bool,
    ) -> AskModel | None:
        """``fit``, and how its model was got; with ``wait=False``, ``None`` instead of
        waiting for a fit in flight or returning a current cached model (a background refit
        that has nothing to do)."""
        identity: FitKey = (key, compare or data.kernel != "auto")
        with self._lock:
            model = entry.model
            if (
                entry.model_key == key
                and model is not None
                and model.fitted
                and (not identity[1] or not comparison_due(model.selection, model.n_observations))
            ):
                return AskModel(model, "cached") if wait else None
            future = entry.fitting.get(identity)
            owner = future is None
            if future is None:
                future = Future()
                entry.fitting[identity] = future
                self.stats.run += 1
            elif wait:
                self.stats.joined += 1
        if not owner:
            return AskModel(future.result(), "awaited") if wait else None
        try:
            model = self._fit(study, data, key, entry, compare=identity[1])
        except BaseException as exc:  # the waiters re-raise it
            future.set_exception(exc)
            raise
        else:
            future.set_result(model)
            return AskModel(model, "fitted")
        finally:
            with self._lock:
                entry.fitting.pop(identity, None)

    def _warm_start(self, study: StudyRecord, entry: StudyModels) -> ModelState | None:
        if study.spec_model().seed is not None:
            # Reproducible: the model the last ask used, whatever else finished since.
            return entry.asked_state
        return _newest_state(entry.model, entry.choice) or _saved_state(study)

    def _fit(
        self, study: StudyRecord, data: StudyData, key: str, entry: StudyModels, *, compare: bool
    ) -> FittedModel:
        with self._lock:
            warm = self._warm_start(study, entry)
        start = time.perf_counter()
        state = self._fits.fit(
            study.spec_model().space,
            data.kernel,
            data.training.x,
            data.training.y,
            warm_start=warm,
            n_restarts=self.fit_restarts,
            seed=data.seed,
            compare=compare,
            train_yvar=data.training.yvar,
        )
        rebuilt = self._model_on(entry, data, state)
        if rebuilt is None:  # pragma: no cover - the worker fitted this very model
            raise ModelFittingError("the fitted hyperparameters do not fit the model")
        model = dataclasses.replace(rebuilt, fitted=True)
        elapsed = time.perf_counter() - start
        if self.on_fit is not None:
            self.on_fit(elapsed)
        logger.info(
            "fitted GP",
            extra={
                "study_id": study.id,
                "n": model.n_observations,
                "kernel": model.kernel,
                "seconds": round(elapsed, 3),
            },
        )
        with self._lock:
            entry.fitted_n = max(entry.fitted_n or 0, model.n_completed)
            if _chosen_at(model) > _chosen_at(entry.choice):
                # A comparison that finished after newer data arrived loses the race for
                # the cache slot below, but its choice of kernel must not be lost with it
                # (with fast rollouts every comparison finishes late).
                entry.choice = model_state(model)
            # A fit finishing late must not replace a model built on newer data (a study's
            # completed trials only ever grow, so more observations means newer data).
            current = entry.model
            if current is None or _freshness(model) >= _freshness(current):
                entry.model_key, entry.model, entry.summary = key, model, None
        self.storage.save_model_state(study.id, state.to_json(), study.version)
        return model

    def _model_on(
        self, entry: StudyModels, data: StudyData, state: ModelState
    ) -> FittedModel | None:
        """``state``'s GP on ``data``'s training set (its completed trials, or their local
        subset), without a fit, built with the entry's terms (only the new trials' pairs are
        computed)."""
        training = data.training
        model = model_from_state(
            data.space,
            training.x,
            training.y.unsqueeze(-1),
            state,
            terms=self._terms(entry, state.kernel, training.x),
            train_yvar=data.yvar_column(),
        )
        if model is None or not training.local:
            return model
        return dataclasses.replace(model, n_data=int(data.completed_y.numel()))

    def _terms(
        self, entry: StudyModels, kernel: FittedKernelName, x: torch.Tensor
    ) -> AnyTerms | None:
        """``kernel``'s terms of the completed trials ``x``, from the cached ones: the same
        object while no trial was completed, extended when trials were appended."""
        with self._lock:
            previous = entry.terms.get(kernel)
        terms = updated_terms(previous, entry.space, kernel, x)
        if terms is not None and terms is not previous:
            with self._lock:
                # Completed trials only grow: a model built late on older data (a fit that
                # finished after an ask saw newer data) keeps the newer terms in place.
                known = entry.terms.get(kernel)
                if known is None or known.n <= terms.n:
                    # Only the kernel in use keeps terms: those of a kernel ``auto`` moved
                    # away from would only take memory.
                    entry.terms = {kernel: terms}
        return terms

    def other_outcomes(
        self,
        study: StudyRecord,
        data: StudyData,
        trials: Sequence[TrialRecord],
        entry: StudyModels,
    ) -> list[FittedModel]:
        """The GPs of ``data.outcomes``' columns after the first (the first is the study's
        model), as an ask uses them (:meth:`outcome_model`). Fitted when an ask needs them
        (no background refits); the study's asks and its prepared suggestions are computed
        one at a time, so no two of their fits of one metric race."""
        if data.outcomes is None:
            return []
        metrics = study.spec_model().outcome_metrics[1:]
        return [self.outcome_model(study, data, trials, entry, m) for m in metrics]

    def outcome_model(
        self,
        study: StudyRecord,
        data: StudyData,
        trials: Sequence[TrialRecord],
        entry: StudyModels,
        metric: str,
        *,
        read: bool = False,
    ) -> FittedModel:
        """The GP of ``metric``, a modelled metric after the first: the cached one if fitted
        on exactly these data, else a fit in the fit worker warm-started from the one the
        last ask used. ``read``: for a read of the model, whose fits are kept apart from
        the asks' (a seeded study's next ask warm-starts from its last ask's, whether
        anyone looked or not; a read and an ask may then fit the same data at once)."""
        key = data_key(trials, metric)
        with self._lock:
            known = entry.outcome_models.get(metric)
            seen = entry.outcome_reads.get(metric) if read else None
        for cached in (known, seen):
            if cached is not None and cached[0] == key:
                return cached[1]
        column = study.spec_model().outcome_metrics.index(metric)
        model = self._fit_outcome(study.spec_model(), data, column, known)
        with self._lock:
            (entry.outcome_reads if read else entry.outcome_models)[metric] = (key, model)
        return model

    def _fit_outcome(
        self,
        spec: StudyCreate,
        data: StudyData,
        column: int,
        known: tuple[str, FittedModel] | None,
    ) -> FittedModel:
        """The GP of ``data.outcomes``' column ``column``, warm-started from ``known``."""
        assert data.outcomes is not None
        y = data.outcomes.y[:, column]
        start = time.perf_counter()
        state = self._fits.fit(
            spec.space,
            data.kernel,
            data.completed_x,
            y,
            warm_start=model_state(known[1]) if known is not None else None,
            n_restarts=self.fit_restarts,
            seed=data.seed,
        )
        model = model_from_state(data.space, data.completed_x, y.unsqueeze(-1), state)
        if model is None:  # pragma: no cover - the worker fitted this very model
            raise ModelFittingError("the fitted hyperparameters do not fit the model")
        if self.on_fit is not None:
            self.on_fit(time.perf_counter() - start)
        return model

    # ------------------------------------------------------------------ background refits

    def schedule(self, study_id: str) -> None:
        """Refit in the background on the study's new data (after a tell or an attach).

        Only a study id is queued: the tell returns at once, and the background thread reads
        the data itself. Several tells in a row queue the study once.
        """
        if self._executor is None or self.settings.gp_cache_size == 0:
            return  # without a cache the fit would be dropped: the next ask fits instead
        with self._lock:
            if study_id in self._queued:
                return
            self._queued.add(study_id)
        self._executor.submit(self._refit, study_id)

    def _refit(self, study_id: str) -> None:
        with self._lock:
            self._queued.discard(study_id)
        try:
            snapshot = self.storage.snapshot(study_id)
        except NotFoundError:
            return  # deleted meanwhile
        entry = self.entry(snapshot.study)
        data = self.study_data(snapshot, entry)
        if data.completed_y.numel() < 2 or data.n_trials + 1 < data.n_initial:
            return  # the next ask still comes from the initial design
        key = data_key(snapshot.trials, snapshot.study.spec_model().primary.metric)
        try:
            self._fit_once(snapshot.study, data, key, entry, compare=True, wait=False)
        except NotFoundError:  # the study was deleted while it was being fitted
            return
        except Exception:  # an ask waiting on it re-raises it
            logger.exception("background fit failed", extra={"study_id": study_id})
            return
        if self.on_refit is not None:
            self.on_refit(study_id)


def _saved_state(study: StudyRecord) -> ModelState | None:
    """The model state an earlier fit saved in the database (survives restarts): the
    hyperparameters and, for ``auto``, the chosen kernel and every candidate's fit."""
    if study.model_state is None:
        return None
    return ModelState.from_json(thaw_json(study.model_state), study.spec_model().kernel)


def _chosen_at(fit: FittedModel | ModelState | None) -> int:
    """Observations at the ``auto`` comparison behind ``fit`` (0: none)."""
    selection = fit.selection if fit is not None else None
    return selection.chosen_at if selection is not None else 0


def _freshness(model: FittedModel) -> tuple[int, int]:
    """Which of two fits is newer: more observations, then the later kernel comparison
    (an ask's quick refit of the kernel in use must not undo a comparison on the same data)."""
    return model.n_completed, _chosen_at(model)


def _newest_state(model: FittedModel | None, choice: ModelState | None) -> ModelState | None:
    """The state to build the next model from: the model's own, unless a newer comparison
    of kernels chose differently since (its kernel and hyperparameters then apply)."""
    if model is None:
        return choice
    if choice is not None and _chosen_at(choice) > _chosen_at(model):
        return choice
    return model_state(model)

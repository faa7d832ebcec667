"""Study operations: what the HTTP routes call. Transactions, locks and caches live here.

The routes parse and serialise; the BO engine (``gmmbo.service.bo``) computes; the storage
persists. This layer joins them:

* **ask** returns a worker's pending trials if it has any (a retried ask creates nothing);
  otherwise it reads a snapshot, computes a suggestion with every pending trial as
  ``X_pending``, and inserts it only if no trial was created in between
  (``expected_n_trials``); if one was, it recomputes. Asks on one study are serialised
  within a process (a lock per study), and across replicas by that check.
* **GP fits move off the request path**: after a tell or an attach, a background thread
  refits the study's GP on the new data, warm-started from the last fit, so that the next
  ask finds a fitted model. An ask that arrives first waits for that fit rather than
  starting a second one. Fitted models live in a bounded LRU cache; their hyperparameters
  are saved in the database, so after a restart the first fit is warm-started too.
* **Leases**: with ``trial_lease_seconds``, a pending trial whose worker stops sending
  heartbeats is failed (``"lease_expired"``) by the storage, inside the study's next write
  transaction; an ask expires stale trials before it reads the study (so they stop counting
  as pending), and ``gmmbo.service.maintenance`` sweeps every study a few times per lease.
* **Idempotency keys**: ``tell`` and ``attach`` pass an ``Idempotency-Key`` and a
  fingerprint of the request to the storage, which stores them with the trial written, in
  the transaction of the effect; a retry gets that trial back (``replayed``);
  ``gmmbo.service.maintenance`` prunes keys older than ``idempotency_key_retention_seconds``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import torch
from pydantic import BaseModel

from gmmbo.client.schema import (
    AttachRequest,
    FittedKernelName,
    GMMPolicy,
    KernelCandidate,
    ModelSummary,
    PredictResponse,
    StudyCreate,
    TellRequest,
)
from gmmbo.service.bo.errors import BOError, InvalidPolicyError, ModelFittingError
from gmmbo.service.bo.kernels.terms import AnyTerms, updated_terms
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.relevance import component_relevance
from gmmbo.service.bo.selection import (
    ModelState,
    comparison_due,
    finite_or_none,
    model_from_state,
    model_state,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import (
    AcquisitionSettings,
    StudyData,
    suggest,
    uses_sobol,
)
from gmmbo.service.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    StaleStateError,
    UnavailableError,
)
from gmmbo.service.fitting import FitRunner
from gmmbo.service.settings import Settings
from gmmbo.service.storage import (
    IdempotencyKey,
    Storage,
    StudyRecord,
    StudySnapshot,
    TrialRecord,
    TrialWrite,
)
from gmmbo.service.storage.records import thaw_json

logger = logging.getLogger("gmmbo.operations")

#: Hyperparameters fitted on at least (1 − MAX_FIT_LAG) of the observations are reused by
#: asks while a refit runs; staler ones make the ask wait for a fit.
MAX_FIT_LAG = 0.1

#: How often an ask recomputes after losing the race to another ask, before it gives up.
MAX_ASK_ATTEMPTS = 8

#: The routes whose requests may carry an ``Idempotency-Key``.
KeyedRoute = Literal["tell", "attach"]


def request_fingerprint(route: KeyedRoute, request: BaseModel) -> str:
    """SHA-256 hex of a request as parsed: its route and its body as canonical JSON.

    Parsed, so that key order, whitespace and spelled-out defaults do not make a retry look
    like another request.
    """
    canonical = json.dumps(
        {"route": route, "body": request.model_dump(mode="json")},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


def _data_key(trials: Sequence[TrialRecord], metric: str) -> str:
    """A digest of the completed trials and their values: the data a GP is fitted on."""
    digest = hashlib.blake2b(digest_size=16)
    for trial in trials:
        if trial.status == "completed" and trial.values is not None:
            digest.update(f"{trial.id}={trial.values[metric]!r};".encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class AskResult:
    """What an ask returns: the trials, whether this call created them, and from where."""

    trials: tuple[TrialRecord, ...]
    created: bool
    source: str | None  # "sobol" or "gp" when created


@dataclass
class _StudyCache:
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
    fitting: dict[str, Future[FittedModel]] = field(default_factory=dict)
    #: The kernel in use's terms of the newest completed trials a model was built on (one
    #: entry): the next model extends them by the trials appended since.
    terms: dict[str, AnyTerms] = field(default_factory=dict)


class _StudyLock:
    """A study's ask lock; an object so that the registry can hold it weakly."""

    __slots__ = ("__weakref__", "lock")

    def __init__(self) -> None:
        self.lock = threading.Lock()


class StudyOperations:
    """The service's use cases over one storage.

    Args:
        storage: where studies and trials live (``SQLStorage.from_settings(settings)``: its
            lease must be ``settings.trial_lease_seconds``).
        settings: limits and cache sizes.
        acquisition: the optimiser's effort (tests turn it down).
        background_fits: refit after tells on a background thread (off for deterministic
            tests of the synchronous path).
    """

    def __init__(
        self,
        storage: Storage,
        settings: Settings,
        *,
        acquisition: AcquisitionSettings | None = None,
        background_fits: bool = True,
    ) -> None:
        self.storage = storage
        self.settings = settings
        self.acquisition = acquisition or AcquisitionSettings()
        self._caches: OrderedDict[str, _StudyCache] = OrderedDict()
        self._caches_lock = threading.Lock()
        # Held only while some thread uses it: a million studies do not leave a million locks.
        self._study_locks: weakref.WeakValueDictionary[str, _StudyLock] = (
            weakref.WeakValueDictionary()
        )
        self._queued_fits: set[str] = set()
        self._specs: OrderedDict[str, tuple[str | None, StudyCreate]] = OrderedDict()
        self._executor = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="gmmbo-fit")
            if background_fits
            else None
        )
        self._fits = FitRunner(settings.gp_fit_mode, settings.torch_threads)
        self.on_fit: Callable[[float], None] | None = None  # metrics hook: seconds per fit

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
        self._fits.close()

    # ------------------------------------------------------------------ caches and locks

    def _cache(self, study: StudyRecord) -> _StudyCache:
        """The study's cache; with ``gp_cache_size = 0`` a new one for this request only
        (nothing, no GP, is kept between requests)."""
        with self._caches_lock:
            cache = self._caches.get(study.id)
            if cache is not None:
                self._caches.move_to_end(study.id)
                return cache
            cache = _StudyCache(PolicySpace.from_spec(study.spec_model().space))
            if self.settings.gp_cache_size > 0:
                self._caches[study.id] = cache
                while len(self._caches) > self.settings.gp_cache_size:
                    self._caches.popitem(last=False)
            return cache

    @contextmanager
    def _study_lock(self, study_id: str) -> Iterator[None]:
        with self._caches_lock:
            lock = self._study_locks.get(study_id)
            if lock is None:
                lock = _StudyLock()
                self._study_locks[study_id] = lock
        with lock.lock:
            yield

    @property
    def cached_studies(self) -> int:
        """How many studies' GP caches are in memory (at most ``settings.gp_cache_size``)."""
        with self._caches_lock:
            return len(self._caches)

    def _spec(self, study_id: str, owner: str | None) -> StudyCreate:
        """A study's creation spec, which never changes: read once, then from memory.

        Saves the tell path a read transaction. A study deleted by another replica is
        still refused by the storage call that follows.
        """
        with self._caches_lock:
            known = self._specs.get(study_id)
        if known is None:
            study = self.storage.get_study(study_id, owner)
            known = (study.owner, study.spec_model())
            with self._caches_lock:
                self._specs[study_id] = known
                while len(self._specs) > 16 * max(1, self.settings.gp_cache_size):
                    self._specs.popitem(last=False)
        study_owner, spec = known
        if owner is not None and study_owner != owner:
            raise NotFoundError(
                f"no study with id {study_id!r}", resource="study", resource_id=study_id
            )
        return spec

    def _forget(self, study_id: str) -> None:
        with self._caches_lock:
            self._caches.pop(study_id, None)
            self._study_locks.pop(study_id, None)
            self._specs.pop(study_id, None)

    # ------------------------------------------------------------------ studies

    def create_study(self, spec: StudyCreate, owner: str | None = None) -> StudyRecord:
        _check_space(spec)
        return self.storage.create_study(spec, owner)

    def create_or_load_study(
        self, spec: StudyCreate, owner: str | None = None
    ) -> tuple[StudyRecord, bool]:
        """The oldest study called ``spec.name`` if it has the same space, objective and
        kernel (its own ``n_initial`` and seed stay), else a new study; whether it is new.

        Raises:
            ConflictError: ``study_exists``: a study of that name optimises something else.
        """
        _check_space(spec)
        study, created = self.storage.create_or_load_study(spec, owner)
        if not created:
            differences = _differences(study.spec_model(), spec)
            if differences:
                raise ConflictError(
                    f"a study named {spec.name!r} exists (id {study.id}) with another "
                    f"{', '.join(differences)}; delete it (`gmmbo studies delete {study.id}`) "
                    "or choose another name",
                    code="study_exists",
                )
        return study, created

    def get_study(self, study_id: str, owner: str | None = None) -> StudyRecord:
        return self.storage.get_study(study_id, owner)

    def list_studies(
        self, owner: str | None = None, *, name: str | None = None
    ) -> tuple[StudyRecord, ...]:
        return self.storage.list_studies(owner, name=name)

    def delete_study(self, study_id: str, owner: str | None = None) -> None:
        self.storage.delete_study(study_id, owner)
        self._forget(study_id)

    # ------------------------------------------------------------------ data for the engine

    def _study_data(self, snapshot: StudySnapshot, cache: _StudyCache) -> StudyData:
        spec = snapshot.study.spec_model()
        metric = spec.objective.metric
        completed = [t for t in snapshot.trials if t.status == "completed" and t.values]
        pending = [t for t in snapshot.trials if t.status == "pending"]
        seed = spec.seed if spec.seed is not None else _seed_from_id(snapshot.study.id)
        return StudyData(
            space=cache.space,
            kernel=spec.kernel,
            goal=spec.objective.goal,
            n_initial=spec.n_initial,
            seed=seed,
            completed_x=self._encode_trials(completed, cache),
            completed_y=torch.tensor(
                [float(t.values[metric]) for t in completed],  # type: ignore[index]
                dtype=DTYPE,
            ),
            pending_x=self._encode_trials(pending, cache),
            n_trials=snapshot.study.n_trials,
        )

    def _encode_trials(self, trials: Sequence[TrialRecord], cache: _StudyCache) -> torch.Tensor:
        rows = []
        for trial in trials:
            vector = cache.encoded.get(trial.id)
            if vector is None:
                # Stored policies were checked against the space when they were stored.
                policy = GMMPolicy.model_validate(thaw_json(trial.policy))
                vector = cache.space.encode(policy)
                cache.encoded[trial.id] = vector
            rows.append(vector)
        if not rows:
            return torch.empty(0, cache.space.dim, dtype=DTYPE)
        return torch.stack(rows)

    # ------------------------------------------------------------------ models

    def _fitted_model(
        self, study: StudyRecord, data: StudyData, key: str, cache: _StudyCache
    ) -> FittedModel:
        """The GP on ``data``, as cheaply as it can be had:

        1. the cached model, if it was built on exactly these data;
        2. the last fit's hyperparameters on these data (no fit: the exact posterior with
           hyperparameters one fit behind), while a background refit catches up, as long
           as that fit saw all but ``MAX_FIT_LAG`` of the observations;
        3. a fit now, warm-started from the database's saved hyperparameters if any.
        """
        n = int(data.completed_y.numel())
        with self._caches_lock:
            if cache.model_key == key and cache.model is not None:
                return cache.model
            future = cache.fitting.get(key)
            previous = cache.model
            fitted_n = cache.fitted_n
        # Carried-over hyperparameters are only as good as the data they were fitted on:
        # within a tenth of the observations they barely move, but early on a few points
        # change them a lot (measured: with fits lagging 4-5 observations at n < 30, BO on
        # an instant objective was no better than random search).
        lag_ok = fitted_n is not None and n - fitted_n <= int(MAX_FIT_LAG * n)
        # ``auto`` compares its candidates in background fits only: an ask that needs a
        # fit now refits the kernel in use (on the fit pool's other worker) rather than
        # wait for a comparison of every candidate.
        compares = data.kernel == "auto"
        if (
            future is not None
            and (previous is None or not lag_ok)
            and not (compares and previous is not None)
        ):
            return future.result()  # a fit on exactly these data is running: wait for it
        state = _newest_state(previous, cache.choice) or _saved_state(study)
        if state is not None and self._executor is not None and lag_ok:
            model = model_from_state(
                data.space,
                data.completed_x,
                data.completed_y.unsqueeze(-1),
                state,
                # The last model's terms: only the new trials' pairs are computed.
                terms=self._terms(cache, state.kernel, data.completed_x),
            )
            if model is not None:
                with self._caches_lock:
                    if cache.model_key != key:
                        cache.model_key, cache.model, cache.summary = key, model, None
                self._schedule_fit(study.id)
                return model
        # Without background fits (tests, and ``background_fits=False``) nothing else would
        # ever compare the candidates: then the ask's own fit may.
        background = self._executor is not None
        model = self._fit(
            study, data, key, cache, compare=not compares or previous is None or not background
        )
        if compares:
            self._schedule_fit(study.id)  # the comparison this fit may have skipped
        return model

    def _fit(
        self,
        study: StudyRecord,
        data: StudyData,
        key: str,
        cache: _StudyCache,
        *,
        compare: bool = True,
    ) -> FittedModel:
        warm = _newest_state(cache.model, cache.choice) or _saved_state(study)
        start = time.perf_counter()
        state = self._fits.fit(
            study.spec_model().space,
            data.kernel,
            data.completed_x,
            data.completed_y,
            warm_start=warm,
            n_restarts=self.acquisition.fit_restarts,
            seed=data.seed,
            compare=compare,
        )
        rebuilt = model_from_state(
            data.space,
            data.completed_x,
            data.completed_y.unsqueeze(-1),
            state,
            terms=self._terms(cache, state.kernel, data.completed_x),
        )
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
        with self._caches_lock:
            cache.fitted_n = max(cache.fitted_n or 0, model.n_observations)
            if _chosen_at(model) > _chosen_at(cache.choice):
                # A comparison that finished after newer data arrived loses the race for
                # the cache slot below, but its choice of kernel must not be lost with it
                # (with fast rollouts every comparison finishes late).
                cache.choice = model_state(model)
            # A fit finishing late must not replace a model built on newer data (a study's
            # completed trials only ever grow, so more observations means newer data).
            current = cache.model
            if current is None or _freshness(model) >= _freshness(current):
                cache.model_key, cache.model, cache.summary = key, model, None
        self.storage.save_model_state(study.id, state.to_json(), study.version)
        return model

    def _terms(
        self, cache: _StudyCache, kernel: FittedKernelName, x: torch.Tensor
    ) -> AnyTerms | None:
        """``kernel``'s terms of the completed trials ``x``, from the cached ones: the same
        object while no trial was completed, extended when trials were appended."""
        with self._caches_lock:
            previous = cache.terms.get(kernel)
        terms = updated_terms(previous, cache.space, kernel, x)
        if terms is not None and terms is not previous:
            with self._caches_lock:
                # Completed trials only grow: a model built late on older data (a fit that
                # finished after an ask saw newer data) keeps the newer terms in place.
                known = cache.terms.get(kernel)
                if known is None or known.n <= terms.n:
                    # Only the kernel in use keeps terms: those of a kernel ``auto`` moved
                    # away from would only take memory.
                    cache.terms = {kernel: terms}
        return terms

    def _schedule_fit(self, study_id: str) -> None:
        """Refit in the background on the study's new data (after a tell or an attach).

        Only a study id is queued: the tell returns at once, and the background thread reads
        the data itself. Several tells in a row queue the study once.
        """
        if self._executor is None or self.settings.gp_cache_size == 0:
            return  # without a cache the fit would be dropped: the next ask fits instead
        with self._caches_lock:
            if study_id in self._queued_fits:
                return
            self._queued_fits.add(study_id)
        self._executor.submit(self._refit, study_id)

    def _refit(self, study_id: str) -> None:
        with self._caches_lock:
            self._queued_fits.discard(study_id)
        try:
            snapshot = self.storage.snapshot(study_id)
        except NotFoundError:
            return  # deleted meanwhile
        cache = self._cache(snapshot.study)
        data = self._study_data(snapshot, cache)
        if data.completed_y.numel() < 2 or data.n_trials + 1 < data.n_initial:
            return  # the next ask still comes from the initial design
        key = _data_key(snapshot.trials, snapshot.study.spec_model().objective.metric)
        with self._caches_lock:
            model = cache.model
            current = (
                cache.model_key == key
                and model is not None
                and model.fitted
                and not comparison_due(model.selection, model.n_observations)
            )
            if current or key in cache.fitting:
                return
            future: Future[FittedModel] = Future()
            cache.fitting[key] = future
        try:
            future.set_result(self._fit(snapshot.study, data, key, cache))
        except NotFoundError as exc:  # the study was deleted while it was being fitted
            future.set_exception(exc)
        except Exception as exc:  # the ask waiting on it re-raises it
            logger.exception("background fit failed", extra={"study_id": study_id})
            future.set_exception(exc)
        finally:
            with self._caches_lock:
                cache.fitting.pop(key, None)

    # ------------------------------------------------------------------ ask / tell

    def ask(
        self, study_id: str, count: int, worker_id: str | None, owner: str | None = None
    ) -> AskResult:
        """Pending trials for a worker: its existing ones, or ``count`` new suggestions."""
        metric = self._spec(study_id, owner).objective.metric  # visibility check, no query
        if count > self.settings.max_ask_count:
            raise InvalidInputError(
                f"count: at most {self.settings.max_ask_count} trials per ask, got {count}",
                field="count",
            )
        if worker_id is not None:
            renew = self.settings.trial_lease_seconds is not None
            pending = self.storage.pending_trials_of(study_id, worker_id, renew=renew)
            if pending:
                return AskResult(pending, created=False, source=None)
        with self._study_lock(study_id):
            if self.settings.trial_lease_seconds is not None:
                # Expired trials must not count as pending, nor be X_pending.
                self.storage.expire_trials(study_id)
            for _ in range(MAX_ASK_ATTEMPTS):
                snapshot = self.storage.snapshot(study_id)
                if snapshot.study.n_pending + count > self.settings.max_pending_per_study:
                    raise ConflictError(
                        f"count: the study has {snapshot.study.n_pending} pending trials and "
                        f"allows {self.settings.max_pending_per_study}; tell or fail some first",
                        code="too_many_pending",
                    )
                cache = self._cache(snapshot.study)
                data = self._study_data(snapshot, cache)
                model = None
                if not uses_sobol(data):
                    key = _data_key(snapshot.trials, metric)
                    model = self._fitted_model(snapshot.study, data, key, cache)
                suggestion = suggest(data, count, model=model, settings=self.acquisition)
                policies = cache.space.to_policies(suggestion.x)
                try:
                    trials, created = self.storage.insert_asked_trials(
                        study_id,
                        [p.model_dump() for p in policies],
                        worker_id,
                        None,
                        expected_n_trials=snapshot.study.n_trials,
                        suggested_by=suggestion.source,
                        suggested_kernel=suggestion.model.kernel if suggestion.model else None,
                    )
                except StaleStateError:
                    continue  # another ask or attach got in first: recompute with it pending
                if created:  # else: the worker's trials from a concurrent identical ask
                    for trial, x in zip(trials, suggestion.x, strict=True):
                        cache.encoded[trial.id] = x.clone()
                return AskResult(trials, created, suggestion.source if created else None)
        raise UnavailableError(
            "the study is busy: other asks kept changing it; retry", code="study_busy"
        )

    def tell(
        self,
        study_id: str,
        request: TellRequest,
        owner: str | None = None,
        *,
        idempotency_key: str | None = None,
    ) -> TrialWrite:
        """Finish a trial; with an ``Idempotency-Key``, at most once per key (a retry gets
        the trial back, ``replayed``, and changes nothing)."""
        self._check_tell(study_id, request, owner)
        written = self.storage.finish_trial(
            study_id,
            request.trial_id,
            request.status,
            request.values,
            idempotency_key=_idempotency("tell", request, idempotency_key, owner),
        )
        if request.status == "completed" and not written.replayed:
            self._schedule_fit(study_id)
        return written

    def _check_tell(self, study_id: str, request: TellRequest, owner: str | None) -> None:
        metric = self._spec(study_id, owner).objective.metric
        if request.status == "completed":
            assert request.values is not None  # TellRequest's validator
            if metric not in request.values:
                raise InvalidInputError(
                    f"values: must contain the objective's metric {metric!r}",
                    field=f"values.{metric}",
                )

    def attach(
        self,
        study_id: str,
        request: AttachRequest,
        owner: str | None = None,
        *,
        idempotency_key: str | None = None,
    ) -> TrialWrite:
        """Add a trial evaluated elsewhere; with an ``Idempotency-Key`` (see ``tell``), a
        retry after a lost response attaches nothing more."""
        cache, vector = self._check_attach(study_id, request, owner)
        written = self.storage.attach_trial(
            study_id,
            request.policy.model_dump(),
            request.values,
            idempotency_key=_idempotency("attach", request, idempotency_key, owner),
        )
        if not written.replayed:
            cache.encoded[written.trial.id] = vector
            self._schedule_fit(study_id)
        return written

    def _check_attach(
        self, study_id: str, request: AttachRequest, owner: str | None
    ) -> tuple[_StudyCache, torch.Tensor]:
        study = self.storage.get_study(study_id, owner)
        spec = study.spec_model()
        if spec.objective.metric not in request.values:
            raise InvalidInputError(
                f"values: must contain the objective's metric {spec.objective.metric!r}",
                field=f"values.{spec.objective.metric}",
            )
        cache = self._cache(study)
        return cache, self._checked_encoding(cache.space, request.policy, "policy")

    def heartbeat(self, study_id: str, trial_id: str, owner: str | None = None) -> TrialRecord:
        """Renew a pending trial's lease (``ConflictError`` ``trial_expired`` if too late)."""
        self._spec(study_id, owner)  # visibility check
        return self.storage.heartbeat_trial(study_id, trial_id)

    @staticmethod
    def _checked_encoding(space: PolicySpace, policy: GMMPolicy, where: str) -> torch.Tensor:
        try:
            return space.encode(policy)
        except InvalidPolicyError as exc:
            field = f"{where}.{exc.field}" if exc.field else where
            raise InvalidInputError(f"{where}.{exc.message}", field=field) from exc

    # ------------------------------------------------------------------ reads

    def trials(self, study_id: str, owner: str | None = None) -> tuple[TrialRecord, ...]:
        self.storage.get_study(study_id, owner)
        return self.storage.list_trials(study_id)

    def trial(self, study_id: str, trial_id: str, owner: str | None = None) -> TrialRecord:
        self._spec(study_id, owner)
        return self.storage.get_trial(study_id, trial_id)

    def best(self, study_id: str, owner: str | None = None) -> TrialRecord:
        study = self.storage.get_study(study_id, owner)
        objective = study.spec_model().objective
        completed = [
            t for t in self.storage.list_trials(study_id) if t.status == "completed" and t.values
        ]
        if not completed:  # the study exists: 409 like `model`, not a 404 for a missing one
            raise ConflictError(
                f"study {study_id} has no completed trials yet", code="no_completed_trials"
            )
        sign = 1.0 if objective.goal == "maximize" else -1.0
        return max(completed, key=lambda t: (sign * float(t.values[objective.metric]), -t.number))  # type: ignore[index]

    def _current_model(
        self, study_id: str, owner: str | None, *, fitted: bool = False
    ) -> tuple[FittedModel, _StudyCache]:
        """The GP on the study's current data; with ``fitted``, one whose hyperparameters
        were fitted to exactly these data (waits for the fit in flight, or fits now)."""
        study = self.storage.get_study(study_id, owner)
        snapshot = self.storage.snapshot(study_id)
        cache = self._cache(study)
        data = self._study_data(snapshot, cache)
        if data.completed_y.numel() < 2:
            raise ConflictError(
                f"the study has {data.completed_y.numel()} completed trials; a GP needs 2",
                code="no_model_yet",
            )
        key = _data_key(snapshot.trials, study.spec_model().objective.metric)
        model = self._fitted_model(snapshot.study, data, key, cache)
        if fitted and not model.fitted:
            with self._caches_lock:
                future = cache.fitting.get(key)
            model = future.result() if future is not None else None  # type: ignore[assignment]
            if model is None or not model.fitted:
                model = self._fit(snapshot.study, data, key, cache)
        return model, cache

    def model_summary(self, study_id: str, owner: str | None = None) -> ModelSummary:
        # What a user reads off the model (relevance, lengthscales) must describe a fit to
        # all the data, not hyperparameters carried over while a refit runs.
        model, cache = self._current_model(study_id, owner, fitted=True)
        with self._caches_lock:
            if cache.summary is not None and cache.model is model:
                return cache.summary
        relevance = component_relevance(model.predict_mean, cache.space)
        hyper = model.hyperparameters()
        selection = model.selection
        summary = ModelSummary(
            kernel=model.kernel,
            requested_kernel=self._spec(study_id, owner).kernel,
            candidates=[
                KernelCandidate(
                    kernel=c.kernel,
                    n_observations=c.n_observations,
                    loo_log_density=finite_or_none(c.loo_log_density),
                    log_evidence=finite_or_none(c.log_evidence),
                )
                for c in (selection.candidates if selection is not None else ())
            ],
            selection=selection.criterion if selection is not None else None,
            n_observations=model.n_observations,
            component_relevance=relevance.tolist(),
            component_lengthscales=hyper["component_lengthscales"],
            lengthscales=hyper["lengthscales"],
            outputscale=hyper["outputscale"],
            noise=hyper["noise"],
        )
        with self._caches_lock:
            if cache.model is model:
                cache.summary = summary
        return summary

    def predict(
        self, study_id: str, policies: Sequence[GMMPolicy], owner: str | None = None
    ) -> PredictResponse:
        # Refuse bad policies before fitting: a refused request must not store a fit. The
        # spec comes from memory (visibility checked), so this costs no extra read.
        space = PolicySpace.from_spec(self._spec(study_id, owner).space)
        x = torch.stack(
            [
                self._checked_encoding(space, policy, f"policies[{i}]")
                for i, policy in enumerate(policies)
            ]
        )
        model, _ = self._current_model(study_id, owner)
        mean, std = model.predict(x)
        return PredictResponse(mean=mean.tolist(), std=std.tolist())


def _idempotency(
    route: KeyedRoute, request: BaseModel, key: str | None, owner: str | None
) -> IdempotencyKey | None:
    """What the storage keeps of a keyed request (``None`` without a key)."""
    if key is None:
        return None
    return IdempotencyKey(key, owner, route, request_fingerprint(route, request))


def _check_space(spec: StudyCreate) -> None:
    """422 for a space the engine cannot encode, naming the field."""
    try:
        PolicySpace.from_spec(spec.space)
    except BOError as exc:
        raise InvalidInputError(exc.message, field=f"space.{exc.field or ''}".rstrip(".")) from exc


def _differences(stored: StudyCreate, requested: StudyCreate) -> list[str]:
    """What makes ``requested`` another study than ``stored``: the fields of the space that
    differ, the objective's metric or goal, the kernel (``n_initial`` and ``seed`` do not)."""
    out: list[str] = []
    old_space, new_space = stored.space.model_dump(), requested.space.model_dump()
    out += [f"space.{key}" for key in old_space if old_space[key] != new_space.get(key)]
    for key in ("metric", "goal"):
        old, new = getattr(stored.objective, key), getattr(requested.objective, key)
        if old != new:
            out.append(f"objective.{key} ({old!r}, not {new!r})")
    if stored.kernel != requested.kernel:
        out.append(f"kernel ({stored.kernel!r}, not {requested.kernel!r})")
    return out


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
    return model.n_observations, _chosen_at(model)


def _newest_state(model: FittedModel | None, choice: ModelState | None) -> ModelState | None:
    """The state to build the next model from: the model's own, unless a newer comparison
    of kernels chose differently since (its kernel and hyperparameters then apply)."""
    if model is None:
        return choice
    if choice is not None and _chosen_at(choice) > _chosen_at(model):
        return choice
    return model_state(model)


def _seed_from_id(study_id: str) -> int:
    return int(hashlib.blake2b(study_id.encode(), digest_size=4).hexdigest(), 16) % (2**31 - 1)

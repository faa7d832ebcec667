"""Study operations: what the HTTP routes call. Transactions, locks and caches live here.

The routes parse and serialise; the BO engine (``gmmbo.service.bo``) computes; the storage
persists. This layer joins them:

* **ask** returns a worker's pending trials if it has any (a retried ask creates nothing);
  otherwise it reads a snapshot, computes a suggestion with every pending trial as
  ``X_pending``, and inserts it only if no trial was created in between
  (``expected_n_trials``); if one was, it recomputes. Within a process one thread
  computes a study's suggestions at a time; across replicas that check keeps them apart.
* **Asks served together**: asks on one study that arrive while it computes a suggestion
  wait for it; the next computation serves all of them at once (one snapshot, one model,
  one acquisition search: the first trial is the one a single ask would get, the others
  greedy picks from the search's pool with the earlier ones pending, ``bo.batch``), stored
  one insert per ask, each with the check above.
* **Prepared suggestions** (``gmmbo.service.prepared``): after an ask that leaves several
  trials pending, the next asks are computed in the background, so that the workers'
  next asks are served from them without a fit or an acquisition optimisation (within
  ``Settings.prepared_max_lag`` trials finished since they were computed); after a
  background refit of a study with nothing pending, its next ask is computed on exactly
  its data, as the ask would compute it, so that a worker who asks after the refit
  (its robot still resetting) is answered at once.
* **GP fits** are the model cache's (``gmmbo.service.model_cache``): single-flight fits,
  background refits after tells, hyperparameters carried over while a refit runs, and the
  rules that make a seeded study reproducible.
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
import functools
import hashlib
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import torch
from pydantic import BaseModel

from gmmbo.client.schema import (
    AttachRequest,
    BestBy,
    FailureModelSummary,
    FittedKernelName,
    GMMPolicy,
    KernelCandidate,
    ModelSummary,
    ObjectiveSpec,
    PredictResponse,
    StudyCreate,
    Suggester,
    TellRequest,
    TrustRegionSummary,
    feasible,
)
from gmmbo.service.ask_phases import AskComputation, AskTiming
from gmmbo.service.bo.batch import suggest_batch
from gmmbo.service.bo.errors import BOError, InvalidPolicyError
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.ranking import best_by_model
from gmmbo.service.bo.relevance import component_relevance
from gmmbo.service.bo.selection import finite_or_none
from gmmbo.service.bo.space import PolicySpace
from gmmbo.service.bo.suggest import (
    AcquisitionSettings,
    StudyData,
    region_of,
    uses_sobol,
)
from gmmbo.service.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    StaleStateError,
    UnavailableError,
)
from gmmbo.service.model_cache import AskModel, ModelCache, StudyModels, data_key
from gmmbo.service.prepared import PreparedStock
from gmmbo.service.settings import Settings
from gmmbo.service.storage import (
    IdempotencyKey,
    Storage,
    StudyRecord,
    StudySnapshot,
    StudyStates,
    TrialRecord,
    TrialWrite,
)

logger = logging.getLogger("gmmbo.operations")

#: How often an ask recomputes after losing the race to another ask, before it gives up.
MAX_ASK_ATTEMPTS = 8

#: Preparations never served in a row past which the skips stop growing (2**3 - 1 = 7).
MAX_PREPARE_BACKOFF = 3

#: The routes whose requests may carry an ``Idempotency-Key``.
KeyedRoute = Literal["tell", "attach"]


def request_fingerprint(route: KeyedRoute, request: BaseModel) -> str:
    """SHA-256 hex of a request as parsed: its route and its body as canonical JSON.

    Parsed, so that key order, whitespace and spelled-out defaults do not make a retry look
    like another request.
    """
    body = request.model_dump(mode="json")
    for name in ("sems", "episodes"):  # fields added later: a request without them
        if body.get(name, "") is None:  # hashes as it did before they existed
            del body[name]
    canonical = json.dumps(
        {"route": route, "body": body},
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )
    return hashlib.sha256(canonical.encode()).hexdigest()


@dataclass(frozen=True)
class AskResult:
    """What an ask returns: the trials, whether this call created them, and from where."""

    trials: tuple[TrialRecord, ...]
    created: bool
    source: str | None  # "sobol", "gp" or "prepared" (``_serve_prepared``) when created


@dataclass
class _AskTicket:
    """One ask waiting for its study's next computation.

    ``done`` is set when the ask is answered (``result`` or ``error``), or, with neither,
    when its thread is to lead the study's next computation. ``arrived`` and ``answered``
    (``time.perf_counter()``) and the ``computation`` that took it time its phases.
    """

    count: int
    worker_id: str | None
    done: threading.Event = field(default_factory=threading.Event)
    result: AskResult | None = None
    error: BaseException | None = None
    arrived: float = field(default_factory=time.perf_counter)
    answered: float | None = None
    computation: AskComputation | None = None

    def finish(self, result: AskResult | None = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self.answered = time.perf_counter()
        self.done.set()

    def timing(self) -> AskTiming | None:
        """Where the ask's time went (``None`` unless a computation answered it)."""
        computation = self.computation
        if computation is None or self.result is None or self.answered is None:
            return None
        ways = computation.model_ways
        return AskTiming(
            computation.study_id,
            self.result.source,
            computation.breakdown(self.arrived, self.answered),
            ways[-1] if ways and self.result.source == "gp" else None,
        )


@dataclass
class _AskQueue:
    """A study's asks: one thread computes (``leading``), the others wait to be served."""

    waiting: list[_AskTicket] = field(default_factory=list)
    leading: bool = False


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
        self.models = ModelCache(
            storage,
            settings,
            fit_restarts=self.acquisition.fit_restarts,
            background=background_fits,
        )
        self._lock = threading.Lock()
        # Held only while some thread asks: a million studies do not leave a million queues.
        self._ask_queues: dict[str, _AskQueue] = {}
        self._specs: OrderedDict[str, tuple[str | None, StudyCreate]] = OrderedDict()
        #: Each study's prepared suggestions (``gmmbo.service.prepared``), least recent first.
        self._prepared: OrderedDict[str, PreparedStock] = OrderedDict()
        #: Studies with a preparation queued or running: set when it is done.
        self._preparing: dict[str, threading.Event] = {}
        #: Each study's preparations after ordinary asks that were never served, in a row,
        #: and how many more such preparations to skip (``_preparation_due``).
        self._prepare_misses: OrderedDict[str, tuple[int, int]] = OrderedDict()
        self._prepare_executor = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="gmmbo-prepare")
            if background_fits and settings.prepared_max_lag > 0
            else None
        )
        #: Metrics hook: one suggestion computed for ``count`` trials of ``asks`` asks.
        self.on_suggestion: Callable[[str, int, int], None] | None = None
        #: Metrics hook: where the time of an ask a computation answered went.
        self.on_ask_timing: Callable[[AskTiming], None] | None = None
        if self._prepare_executor is not None:
            # After a refit: only a study with nothing pending (its worker's next ask). With
            # several pending, the stock prepared after their asks stands (CPU is the limit).
            self.models.on_refit = functools.partial(self._schedule_preparation, idle_only=True)

    def close(self) -> None:
        if self._prepare_executor is not None:
            self._prepare_executor.shutdown(wait=True, cancel_futures=True)
        self.models.close()

    @property
    def on_fit(self) -> Callable[[float], None] | None:
        """Metrics hook: seconds per GP fit."""
        return self.models.on_fit

    @on_fit.setter
    def on_fit(self, hook: Callable[[float], None] | None) -> None:
        self.models.on_fit = hook

    @property
    def cached_studies(self) -> int:
        """How many studies' GP caches are in memory (at most ``settings.gp_cache_size``)."""
        return self.models.cached_studies

    def _spec(self, study_id: str, owner: str | None) -> StudyCreate:
        """A study's creation spec, which never changes: read once, then from memory.

        Saves the tell path a read transaction. A study deleted by another replica is
        still refused by the storage call that follows.
        """
        with self._lock:
            known = self._specs.get(study_id)
        if known is None:
            study = self.storage.get_study(study_id, owner)
            known = (study.owner, study.spec_model())
            with self._lock:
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
        self.models.forget(study_id)
        with self._lock:
            self._specs.pop(study_id, None)
            self._prepared.pop(study_id, None)
            self._prepare_misses.pop(study_id, None)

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

    # ------------------------------------------------------------------ ask / tell

    def ask(
        self, study_id: str, count: int, worker_id: str | None, owner: str | None = None
    ) -> AskResult:
        """Pending trials for a worker: its existing ones, or ``count`` new suggestions.

        Asks that arrive while the study computes a suggestion wait for that computation;
        the next one serves all of them from one batch (see ``_lead``).
        """
        metric = self._spec(study_id, owner).primary.metric  # visibility check, no query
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
        ticket = _AskTicket(count, worker_id)
        with self._lock:
            queue = self._ask_queues.setdefault(study_id, _AskQueue())
            queue.waiting.append(ticket)
            leads = not queue.leading
            queue.leading = True
        if not leads:
            ticket.done.wait()  # answered, or promoted to lead the next computation
        if not ticket.done.is_set() or (ticket.result is None and ticket.error is None):
            try:
                self._lead(study_id, metric, queue, ticket)
            finally:
                with self._lock:
                    if queue.waiting:
                        queue.waiting[0].done.set()  # the oldest waiting ask leads next
                    else:
                        queue.leading = False
                        del self._ask_queues[study_id]
        if ticket.error is not None:
            raise ticket.error
        assert ticket.result is not None  # _lead answers every ticket it takes
        timing = ticket.timing()
        if timing is not None:
            if self.on_ask_timing is not None:
                self.on_ask_timing(timing)
            logger.debug(
                "ask phases",
                extra={
                    "study_id": study_id,
                    "source": timing.source,
                    "model_way": timing.model_way,
                    "phases": {k: round(v, 4) for k, v in timing.phases.items()},
                },
            )
        return ticket.result

    def _take(
        self,
        queue: _AskQueue,
        own: _AskTicket,
        taken: list[_AskTicket],
        computation: AskComputation,
    ) -> None:
        """Move the study's waiting asks into ``taken`` (the leader's own first), up to
        ``max_ask_count`` trials in all, for ``computation``; the rest wait for the next."""
        room = self.settings.max_ask_count - sum(t.count for t in taken)
        with self._lock:
            if own in queue.waiting:
                queue.waiting.remove(own)
                taken.insert(0, own)
                room -= own.count
                own.computation = computation
            kept = []
            for ticket in queue.waiting:
                if ticket.count <= room:
                    taken.append(ticket)
                    room -= ticket.count
                    ticket.computation = computation
                else:
                    kept.append(ticket)
            queue.waiting[:] = kept

    def _lead(self, study_id: str, metric: str, queue: _AskQueue, own: _AskTicket) -> None:
        """Serve ``own`` and every ask waiting on the study in one computation.

        The model is got first (the slow part: a fit may be waited for); then the asks
        waiting by then are taken, and their trials are suggested together
        (``bo.batch.suggest_batch``: one acquisition search, the first trial the one a
        single ask would get, the others picked from its pool with the earlier ones
        pending) and stored, one insert per ask, each checking that no trial was created in
        between.
        """
        unserved: list[_AskTicket] = []
        computation = AskComputation(study_id)
        try:
            if self.settings.trial_lease_seconds is not None:
                # Expired trials must not count as pending, nor be X_pending.
                with computation.phase("read"):
                    self.storage.expire_trials(study_id)
            waited = False  # for a preparation in flight: once per ask
            for _ in range(MAX_ASK_ATTEMPTS):
                computation.attempts += 1
                if not waited:
                    with computation.phase("preparation"):
                        waited = self._awaited_preparation(study_id)
                with self._lock:
                    stock = self._prepared.get(study_id)
                if stock is not None and stock.items:
                    # Ids and statuses are all a prepared ask checks: no policies parsed.
                    with computation.phase("read"):
                        states = self.storage.trial_states(study_id)
                    if self._serve_prepared(states, queue, own, unserved, computation):
                        if not unserved:
                            return
                        continue  # the rest on a read with the trials just stored
                with computation.phase("read"):
                    snapshot = self.storage.snapshot(study_id)
                    entry = self.models.entry(snapshot.study)
                    data = self.models.study_data(snapshot, entry)
                model = None
                if not uses_sobol(data):
                    key = data_key(snapshot.trials, metric)
                    with self._lock:  # other workers' asks this computation will answer
                        others = sum(
                            t is not own and t.worker_id != own.worker_id for t in queue.waiting
                        )
                    with computation.phase("model"):
                        asked = self._ask_model(snapshot, data, key, entry, others=others)
                    model = asked.model
                    computation.got(asked)
                self._take(queue, own, unserved, computation)
                if self._serve(snapshot, data, model, entry, unserved, computation):
                    if model is not None and self._preparation_due(study_id):
                        self._schedule_preparation(study_id)
                    return
        except BaseException as exc:
            self._take(queue, own, unserved, computation)
            for ticket in unserved:
                ticket.finish(error=exc)
            raise
        finally:
            self._log_computation(computation)
        busy = UnavailableError(
            "the study is busy: other asks kept changing it; retry", code="study_busy"
        )
        for ticket in unserved:
            ticket.finish(error=busy)

    @staticmethod
    def _log_computation(computation: AskComputation) -> None:
        """One log line per computation: the asks it answered, how it got its GP, and its
        seconds by phase (``gmmbo.service.ask_phases``)."""
        logger.info(
            "ask computation",
            extra={
                "study_id": computation.study_id,
                "asks": computation.asks,
                "attempts": computation.attempts,
                "model_ways": computation.model_ways,
                "fit_lags": computation.fit_lags,
                "seconds": round(time.perf_counter() - computation.started, 4),
                "phases": {k: round(v, 4) for k, v in computation.seconds().items()},
            },
        )

    def _serve(
        self,
        snapshot: StudySnapshot,
        data: StudyData,
        model: FittedModel | None,
        entry: StudyModels,
        tickets: list[_AskTicket],
        computation: AskComputation,
    ) -> bool:
        """One suggestion for ``tickets``, stored ask by ask; answered tickets leave the list.

        Returns:
            Whether every ticket was answered (``False``: another ask or attach created
            trials in between; recompute with them pending).
        """
        study_id = snapshot.study.id
        room = self.settings.max_pending_per_study - snapshot.study.n_pending
        served: list[_AskTicket] = []  # first ticket of each worker, in order
        same_worker: dict[str, list[_AskTicket]] = {}
        for ticket in list(tickets):
            if ticket.worker_id is not None and ticket.worker_id in same_worker:
                same_worker[ticket.worker_id].append(ticket)  # answered with the first's
            elif ticket.count > room:
                ticket.finish(
                    error=ConflictError(
                        f"count: the study has {self.settings.max_pending_per_study - room} "
                        f"pending trials and allows {self.settings.max_pending_per_study}; "
                        "tell or fail some first",
                        code="too_many_pending",
                    )
                )
                tickets.remove(ticket)
            else:
                served.append(ticket)
                room -= ticket.count
                if ticket.worker_id is not None:
                    same_worker[ticket.worker_id] = []
        if not served:
            tickets.clear()
            return True
        # A model for every ask past the initial design, even if the first ask is not.
        last = dataclasses.replace(data, n_trials=data.n_trials + sum(t.count for t in served) - 1)
        with computation.phase("model"):
            if model is None and not uses_sobol(last):
                key = data_key(snapshot.trials, snapshot.study.spec_model().primary.metric)
                asked = self.models.for_ask(
                    snapshot.study, data, key, entry, exact=False, others=len(served) - 1
                )
                model = asked.model
                computation.got(asked)
            others = (
                self.models.other_outcomes(snapshot.study, data, snapshot.trials, entry)
                if model is not None
                else []
            )
            failures = (
                None if uses_sobol(last) else self.models.failure_model(snapshot, data, entry)
            )
        with computation.phase("suggest"):
            suggestions = suggest_batch(
                data,
                [t.count for t in served],
                model=model,
                settings=self.acquisition,
                failures=failures,
                others=others,
            )
        if self.on_suggestion is not None:
            total = sum(t.count for t in served)
            self.on_suggestion(suggestions[-1].source, total, len(served))
        created_so_far = 0
        for ticket, suggestion in zip(served, suggestions, strict=True):
            try:
                with computation.phase("insert"):
                    trials, created = self._insert_asked(
                        entry,
                        study_id,
                        ticket.worker_id,
                        suggestion.x,
                        snapshot.study.n_trials + created_so_far,
                        suggestion.source,
                        suggestion.model.kernel if suggestion.model else None,
                    )
            except StaleStateError:
                return False  # the unanswered tickets are computed again
            if created:  # else: the worker's trials from a concurrent identical ask
                created_so_far += len(trials)
            result = AskResult(trials, created, suggestion.source if created else None)
            ticket.finish(result)
            tickets.remove(ticket)
            computation.asks += 1
            for follower in same_worker.get(ticket.worker_id or "", []):
                follower.finish(AskResult(trials, created=False, source=None))
                tickets.remove(follower)
                computation.asks += 1
        return True

    def _insert_asked(
        self,
        entry: StudyModels,
        study_id: str,
        worker_id: str | None,
        x: torch.Tensor,
        expected_n_trials: int,
        source: Suggester,
        kernel: FittedKernelName | None,
    ) -> tuple[tuple[TrialRecord, ...], bool]:
        """Store one ask's trials (``x``: ``count x d``) if the study still has
        ``expected_n_trials`` trials, keeping their encodings; the trials, and whether they
        were created (else: the worker's trials from a concurrent identical ask).

        Raises:
            StaleStateError: another ask or attach created trials in between.
        """
        trials, created = self.storage.insert_asked_trials(
            study_id,
            [p.model_dump() for p in entry.space.to_policies(x)],
            worker_id,
            None,
            expected_n_trials=expected_n_trials,
            suggested_by=source,
            suggested_kernel=kernel,
        )
        if created:
            for trial, row in zip(trials, x, strict=True):
                entry.encoded[trial.id] = row.clone()
        return trials, created

    # ------------------------------------------------------------------ prepared asks

    def _serve_prepared(
        self,
        snapshot: StudyStates,
        queue: _AskQueue,
        own: _AskTicket,
        tickets: list[_AskTicket],
        computation: AskComputation,
    ) -> bool:
        """Answer what the study's prepared suggestions can of the waiting asks, in order,
        each stored with the check that no trial was created in between; answered tickets
        leave ``tickets``.

        Returns:
            Whether any ask was answered (the caller re-reads the study for the rest).
        """
        study_id = snapshot.study.id
        max_lag = self.settings.prepared_max_lag
        with self._lock:
            stock = self._prepared.get(study_id)
        if stock is None:
            return False
        if not stock.servable(snapshot, own.count, max_lag):
            if not stock.served:
                self._missed(study_id, stock)
            return False
        self._take(queue, own, tickets, computation)
        entry = self.models.entry(snapshot.study)
        room = self.settings.max_pending_per_study - snapshot.study.n_pending
        created_so_far = 0
        answered: dict[str, tuple[TrialRecord, ...]] = {}  # by worker, this pass
        for ticket in list(tickets):
            if ticket.worker_id is not None and ticket.worker_id in answered:
                ticket.finish(AskResult(answered[ticket.worker_id], created=False, source=None))
                tickets.remove(ticket)
                computation.asks += 1
                continue
            with self._lock:
                usable = self._prepared.get(study_id) is stock and stock.servable(
                    snapshot, ticket.count, max_lag
                )
            if not usable or ticket.count > room - created_so_far:
                break  # the ordinary path answers this ask and the ones after it
            item = stock.items[0]
            try:
                with computation.phase("insert"):
                    trials, created = self._insert_asked(
                        entry,
                        study_id,
                        ticket.worker_id,
                        item.x,
                        snapshot.study.n_trials + created_so_far,
                        item.source,
                        item.kernel,
                    )
            except StaleStateError:
                with self._lock:  # created elsewhere: the stock ignores those trials
                    if self._prepared.get(study_id) is stock:
                        del self._prepared[study_id]
                break
            if created:
                with self._lock:
                    stock.take()
                    stock.stored([t.id for t in trials])
                created_so_far += len(trials)
                if self.on_suggestion is not None:
                    self.on_suggestion("prepared", len(trials), 1)
            ticket.finish(AskResult(trials, created, "prepared" if created else None))
            tickets.remove(ticket)
            computation.asks += 1
            if ticket.worker_id is not None:
                answered[ticket.worker_id] = trials
        if created_so_far:
            with self._lock:
                self._prepare_misses.pop(study_id, None)  # preparing pays off here
        if created_so_far and not stock.items:
            # The next stock, prepared with every trial of this one pending. Not before it is
            # used up: one prepared beside it would not know the trials it still serves.
            self._schedule_preparation(study_id)
        return created_so_far > 0 or len(answered) > 0

    def _missed(self, study_id: str, stock: PreparedStock) -> None:
        """``stock`` can serve no ask (stale on arrival: its asks came after more than
        ``prepared_max_lag`` of its pending trials finished, or after trials it never saw):
        drop it, and back off from preparing after the study's ordinary asks."""
        with self._lock:
            if self._prepared.get(study_id) is stock:
                del self._prepared[study_id]
            misses, _ = self._prepare_misses.pop(study_id, (0, 0))
            misses = min(misses + 1, MAX_PREPARE_BACKOFF)
            self._prepare_misses[study_id] = (misses, 2**misses - 1)
            while len(self._prepare_misses) > max(1, self.settings.gp_cache_size):
                self._prepare_misses.popitem(last=False)

    def _preparation_due(self, study_id: str) -> bool:
        """Whether to prepare after an ordinary ask of the study: not while backing off.

        Workers that tell and ask in lock step (fast rollouts) make every stock stale before
        their next asks arrive, and the asks then wait for it in vain (it must finish before
        they compute): after ``m`` such misses in a row the next ``2**m - 1`` preparations
        are skipped (``m`` at most ``MAX_PREPARE_BACKOFF``), and a stock that serves an ask
        resets the count."""
        with self._lock:
            misses, skips = self._prepare_misses.get(study_id, (0, 0))
            if skips == 0:
                return True
            self._prepare_misses[study_id] = (misses, skips - 1)
            return False

    def _schedule_preparation(self, study_id: str, *, idle_only: bool = False) -> None:
        """Prepare the study's next asks in the background (queued once per study;
        ``idle_only``: only if nothing is pending then)."""
        if self._prepare_executor is None:
            return
        with self._lock:
            if study_id in self._preparing:
                return
            done = self._preparing[study_id] = threading.Event()
        try:
            self._prepare_executor.submit(self._prepare_then_signal, study_id, done, idle_only)
        except RuntimeError:  # shut down: the service is closing
            with self._lock:
                self._preparing.pop(study_id, None)
            done.set()

    def _awaited_preparation(self, study_id: str) -> bool:
        """Wait for the study's preparation in flight, if there is one (whether it was).

        An ask must not compute beside it: the two would share the CPU, and the trial the
        ask stores would make the stock stale on arrival (it never saw that trial)."""
        with self._lock:
            done = self._preparing.get(study_id)
        if done is None:
            return False
        done.wait()
        return True

    def _prepare_then_signal(self, study_id: str, done: threading.Event, idle_only: bool) -> None:
        try:
            self._prepare(study_id, idle_only=idle_only)
        finally:
            with self._lock:
                if self._preparing.get(study_id) is done:
                    del self._preparing[study_id]
            done.set()

    def _ask_model(
        self,
        snapshot: StudySnapshot,
        data: StudyData,
        key: str,
        entry: StudyModels,
        *,
        others: int = 0,
    ) -> AskModel:
        """The GP an ask (and the suggestion prepared for an idle worker) is computed on.
        A seeded study's only worker gets the same model whatever finished first:
        hyperparameters fitted on exactly these data. ``others``: other workers' asks
        waiting to be answered with it; then the study has several workers even if nothing
        is pending (they told their trials and asked at once), and it is not that case."""
        exact = (
            snapshot.study.spec_model().seed is not None
            and data.pending_x.shape[0] == 0
            and others == 0
        )
        return self.models.for_ask(snapshot.study, data, key, entry, exact=exact, others=others)

    def _prepare(self, study_id: str, *, idle_only: bool = False) -> None:
        """Suggestions for the asks the study's workers will make next, conditioned on the
        pending trials (``suggest_batch``): with two or more pending, one per pending
        trial, at most ``prepared_max_lag``, each with the earlier prepared ones pending;
        with none pending, the one ask an idle worker makes next, computed as that ask would
        compute it (for a seeded study on a model fitted on exactly these data), so serving
        it changes no trial. With one pending, nothing: the worker of that trial asks after
        telling it, and a suggestion that did not know its value would not be served."""
        try:
            snapshot = self.storage.snapshot(study_id)
            n_pending = sum(1 for t in snapshot.trials if t.status == "pending")
            if n_pending == 1 or (idle_only and n_pending > 0):
                return
            with self._lock:
                current = self._prepared.get(study_id)
                asking = n_pending == 0 and study_id in self._ask_queues
            if current is not None and current.version >= snapshot.study.version:
                return  # prepared on these data already
            if asking:
                return  # that ask computes the suggestion itself: it would be stale here
            entry = self.models.entry(snapshot.study)
            data = self.models.study_data(snapshot, entry)
            if uses_sobol(data):
                return  # the initial design costs nothing to compute on the ask
            started = time.perf_counter()
            metric = snapshot.study.spec_model().primary.metric
            key = data_key(snapshot.trials, metric)
            if n_pending == 0:
                model = self._ask_model(snapshot, data, key, entry).model  # as _lead's
                count = 1
            else:
                model = self.models.current(snapshot.study, data, key, entry)
                count = min(n_pending, self.settings.prepared_max_lag)
            modelled = time.perf_counter()
            suggestions = suggest_batch(
                data,
                [1] * count,
                model=model,
                settings=self.acquisition,
                failures=self.models.failure_model(snapshot, data, entry),
                others=self.models.other_outcomes(snapshot.study, data, snapshot.trials, entry),
            )
        except NotFoundError:
            return  # deleted meanwhile
        except Exception:  # the asks compute on their own path instead
            logger.exception("preparing suggestions failed", extra={"study_id": study_id})
            return
        stock = PreparedStock.from_suggestions(snapshot, suggestions)
        with self._lock:
            current = self._prepared.get(study_id)
            if current is None or current.version < stock.version:
                self._prepared[study_id] = stock
                self._prepared.move_to_end(study_id)
                while len(self._prepared) > max(1, self.settings.gp_cache_size):
                    self._prepared.popitem(last=False)
        logger.info(
            "prepared suggestions",
            extra={
                "study_id": study_id,
                "count": count,
                "version": stock.version,
                "model_seconds": round(modelled - started, 4),
                "suggest_seconds": round(time.perf_counter() - modelled, 4),
            },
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
        values, sems = request.observed()  # episodes: their mean and its standard error
        written = self.storage.finish_trial(
            study_id,
            request.trial_id,
            request.status,
            values,
            idempotency_key=_idempotency("tell", request, idempotency_key, owner),
            sems=sems,
            episodes=request.episodes,
        )
        if request.status == "completed" and not written.replayed:
            self.models.schedule(study_id)
        return written

    def _check_tell(self, study_id: str, request: TellRequest, owner: str | None) -> None:
        spec = self._spec(study_id, owner)  # the visibility check, for every status
        if request.status == "completed":
            told = {**(request.values or {}), **(request.episodes or {})}
            _check_values(spec, told)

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
        entry, vector = self._check_attach(study_id, request, owner)
        written = self.storage.attach_trial(
            study_id,
            request.policy.model_dump(),
            request.values,
            idempotency_key=_idempotency("attach", request, idempotency_key, owner),
        )
        if not written.replayed:
            entry.encoded[written.trial.id] = vector
            self.models.schedule(study_id)
        return written

    def _check_attach(
        self, study_id: str, request: AttachRequest, owner: str | None
    ) -> tuple[StudyModels, torch.Tensor]:
        study = self.storage.get_study(study_id, owner)
        _check_values(study.spec_model(), request.values)
        entry = self.models.entry(study)
        return entry, self._checked_encoding(entry.space, request.policy, "policy")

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

    def best(
        self, study_id: str, owner: str | None = None, *, by: BestBy | None = None
    ) -> TrialRecord:
        """The best feasible completed trial of a single-objective study, by its told value
        (``observed``) or by the GP's posterior mean at it (``model``); ``None``: ``model``
        if any trial has a standard error, else ``observed``."""
        study = self.storage.get_study(study_id, owner)
        spec = study.spec_model()
        if spec.multi_objective:
            raise ConflictError(
                f"study {study_id} has {len(spec.all_objectives)} objectives and no single "
                f"best trial: GET /v1/studies/{study_id}/pareto gives its Pareto front",
                code="multi_objective",
            )
        objective = spec.primary
        completed = self._feasible(study_id, spec)
        sign = 1.0 if objective.goal == "maximize" else -1.0
        if by is None:
            by = "model" if any(t.sems for t in completed) else "observed"
        if by == "model" and len(completed) >= 2:
            model, entry, _, _ = self._current_model(study_id, owner)
            means = model.predict_mean(self.models.encode(completed, entry)).tolist()
            index = best_by_model(
                [float(t.values[objective.metric]) for t in completed],  # type: ignore[index]
                [float((t.sems or {}).get(objective.metric, 0.0)) for t in completed],
                means,
                [t.number for t in completed],
                sign,
            )
            return completed[index]
        return max(completed, key=lambda t: (sign * float(t.values[objective.metric]), -t.number))  # type: ignore[index]

    def pareto(self, study_id: str, owner: str | None = None) -> tuple[TrialRecord, ...]:
        """The non-dominated feasible completed trials, by number (for one objective: the
        best trial)."""
        study = self.storage.get_study(study_id, owner)
        spec = study.spec_model()
        return pareto_front(self._feasible(study_id, spec), spec.all_objectives)

    def _feasible(self, study_id: str, spec: StudyCreate) -> list[TrialRecord]:
        """The study's completed trials that meet its constraints (409 if none)."""
        completed = [
            t for t in self.storage.list_trials(study_id) if t.status == "completed" and t.values
        ]
        if not completed:  # the study exists: 409 like `model`, not a 404 for a missing one
            raise ConflictError(
                f"study {study_id} has no completed trials yet", code="no_completed_trials"
            )
        kept = [t for t in completed if feasible(t.values, spec.constraints)]  # type: ignore[arg-type]
        if not kept:
            raise ConflictError(
                f"none of study {study_id}'s {len(completed)} completed trials meets its "
                "constraints yet",
                code="no_feasible_trials",
            )
        return kept

    def _current_model(
        self,
        study_id: str,
        owner: str | None,
        *,
        fitted: bool = False,
        metric: str | None = None,
    ) -> tuple[FittedModel, StudyModels, StudySnapshot, StudyData]:
        """The GP on the study's current data; with ``fitted``, one whose hyperparameters
        were fitted to exactly these data (waits for the fit in flight, or fits now). Also
        the study's entry, and the snapshot and data the GP is on (for the model's
        summary: one read). ``metric``: the GP of another modelled metric than the first
        objective (a second objective, a constrained metric), always fitted on these data;
        422 naming ``metric`` for one the study does not model."""
        study = self.storage.get_study(study_id, owner)
        spec = study.spec_model()
        column = self._metric_column(spec, metric)
        snapshot = self.storage.snapshot(study_id)
        entry = self.models.entry(study)
        data = self.models.study_data(snapshot, entry)
        if data.completed_y.numel() < 2:
            raise ConflictError(
                f"the study has {data.completed_y.numel()} completed trials; a GP needs 2",
                code="no_model_yet",
            )
        if column > 0:
            model = self.models.outcome_model(
                snapshot.study,
                data,
                snapshot.trials,
                entry,
                spec.outcome_metrics[column],
                read=True,
            )
            return model, entry, snapshot, data
        key = data_key(snapshot.trials, spec.primary.metric)
        if fitted:
            return self.models.fitted(snapshot.study, data, key, entry), entry, snapshot, data
        return self.models.current(snapshot.study, data, key, entry), entry, snapshot, data

    @staticmethod
    def _metric_column(spec: StudyCreate, metric: str | None) -> int:
        """Which of the study's modelled metrics ``metric`` is (0: the first objective's,
        also for ``None``); 422 naming ``metric`` for one it does not model."""
        if metric is None:
            return 0
        if metric not in spec.outcome_metrics:
            raise InvalidInputError(
                f"metric: the study models {list(spec.outcome_metrics)}, not {metric!r}",
                field="metric",
            )
        return spec.outcome_metrics.index(metric)

    def model_summary(
        self, study_id: str, owner: str | None = None, *, metric: str | None = None
    ) -> ModelSummary:
        # What a user reads off the model (relevance, lengthscales) must describe a fit to
        # all the data, not hyperparameters carried over while a refit runs.
        model, entry, snapshot, data = self._current_model(
            study_id, owner, fitted=True, metric=metric
        )
        spec = snapshot.study.spec_model()
        column = self._metric_column(spec, metric)
        primary = column == 0
        known = self.models.cached_summary(entry, model) if primary else None
        if known is not None:
            return self._with_failures(known, entry, snapshot, data)
        relevance = component_relevance(model.predict_mean, entry.space)
        hyper = model.hyperparameters()
        selection = model.selection
        summary = ModelSummary(
            metric=spec.outcome_metrics[column],
            kernel=model.kernel,
            requested_kernel=spec.kernel,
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
            # The trust region follows the first objective: its summary carries it.
            trust_region=self._trust_region_summary(snapshot, data, model) if primary else None,
        )
        if primary:
            self.models.keep_summary(entry, model, summary)
        return self._with_failures(summary, entry, snapshot, data)

    @staticmethod
    def _trust_region_summary(
        snapshot: StudySnapshot, data: StudyData, model: FittedModel
    ) -> TrustRegionSummary | None:
        """The box the study's next GP ask optimises in (``None`` without a trust region)."""
        region = region_of(data, model)
        if region is None:
            return None
        completed = [t for t in snapshot.trials if t.status == "completed" and t.values]
        return TrustRegionSummary(
            length=region.length,
            lower=region.bounds[0].tolist(),
            upper=region.bounds[1].tolist(),
            centre_trial=completed[region.centre_index].number,
            successes=region.successes,
            failures=region.failures,
            restarts=region.restarts,
        )

    def _with_failures(
        self, summary: ModelSummary, entry: StudyModels, snapshot: StudySnapshot, data: StudyData
    ) -> ModelSummary:
        """``summary`` with the failure model of the snapshot's trials (not cached with the
        GP's summary: a failed tell changes it, not the GP)."""
        failures = self.models.failure_model(snapshot, data, entry)
        if failures is None:
            return summary
        part = FailureModelSummary(
            n_failures=failures.n_failures,
            n_successes=failures.n_successes,
            lengthscales=failures.lengthscales(),
        )
        return summary.model_copy(update={"failures": part})

    def predict(
        self,
        study_id: str,
        policies: Sequence[GMMPolicy],
        owner: str | None = None,
        *,
        metric: str | None = None,
    ) -> PredictResponse:
        # Refuse bad policies and metrics before fitting: a refused request must not store
        # a fit. The spec comes from memory (visibility checked): no extra read.
        spec = self._spec(study_id, owner)
        self._metric_column(spec, metric)
        space = PolicySpace.from_spec(spec.space)
        x = torch.stack(
            [
                self._checked_encoding(space, policy, f"policies[{i}]")
                for i, policy in enumerate(policies)
            ]
        )
        model, *_ = self._current_model(study_id, owner, metric=metric)
        mean, std = model.predict(x)
        return PredictResponse(mean=mean.tolist(), std=std.tolist())


def _idempotency(
    route: KeyedRoute, request: BaseModel, key: str | None, owner: str | None
) -> IdempotencyKey | None:
    """What the storage keeps of a keyed request (``None`` without a key)."""
    if key is None:
        return None
    return IdempotencyKey(key, owner, route, request_fingerprint(route, request))


def _check_values(spec: StudyCreate, values: Mapping[str, object]) -> None:
    """422 naming the first objective's or constrained metric that ``values`` lacks."""
    for metric in spec.outcome_metrics:
        if metric not in values:
            constrained = metric in {c.metric for c in spec.constraints}
            what = "constrained" if constrained else "objective's"
            raise InvalidInputError(
                f"values: must contain the {what} metric {metric!r}",
                field=f"values.{metric}",
            )


def pareto_front(
    trials: Sequence[TrialRecord], objectives: Sequence[ObjectiveSpec]
) -> tuple[TrialRecord, ...]:
    """The trials no other trial dominates (at least as good on every objective and better
    on one), by number; equal trials are all kept."""
    signs = [1.0 if o.goal == "maximize" else -1.0 for o in objectives]
    points = [
        [s * float(t.values[o.metric]) for s, o in zip(signs, objectives, strict=True)]  # type: ignore[index]
        for t in trials
    ]

    def dominated(p: list[float]) -> bool:
        return any(all(a >= b for a, b in zip(q, p, strict=True)) and q != p for q in points)

    return tuple(
        sorted(
            (t for t, p in zip(trials, points, strict=True) if not dominated(p)),
            key=lambda t: t.number,
        )
    )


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
    old_objectives, new_objectives = stored.all_objectives, requested.all_objectives
    if len(old_objectives) != len(new_objectives):
        out.append(f"number of objectives ({len(old_objectives)}, not {len(new_objectives)})")
    for old_objective, new_objective in zip(old_objectives, new_objectives, strict=False):
        for key in ("metric", "goal"):
            old, new = getattr(old_objective, key), getattr(new_objective, key)
            if old != new:
                out.append(f"objective.{key} ({old!r}, not {new!r})")
    if stored.constraints != requested.constraints:
        out.append("constraints")
    if stored.reference_point != requested.reference_point:
        out.append("reference_point")
    if stored.kernel != requested.kernel:
        out.append(f"kernel ({stored.kernel!r}, not {requested.kernel!r})")
    return out

"""``Study``: one study of the service, with an Optuna-like ``optimize`` loop.

Example::

    from gmmbo.client import Client, GMMPolicy, Study

    def evaluate(policy: GMMPolicy) -> float:
        return run_on_the_robot(policy)            # the cost of one rollout

    with Client("http://127.0.0.1:8000") as client:
        study = Study.create(client, "reach", space, metric="cost", n_initial=8)
        best = study.optimize(evaluate, n_trials=40, n_workers=4)
        print(best.number, best.values, best.policy)

``optimize`` runs ``n_workers`` threads; each has its own ``worker_id`` and repeats
ask -> ``evaluate(policy)`` -> tell until ``n_trials`` trials have been started. An
``evaluate`` that raises (or returns something that is not a finite number or a dict of
them holding the objective's metric) is told as a failed trial and the loop goes on. An
error of the service (after the client's retries) stops every worker and is raised.

When the service has a trial lease, one more thread renews the lease of every trial being
evaluated (a heartbeat every third of the lease), so a long rollout is not taken for a dead
worker. A trial that expires all the same (the service unreachable for a whole lease) is
reported as failed, and the loop goes on.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from numbers import Real
from typing import Any

from gmmbo.client.exceptions import (
    AmbiguousStudyNameError,
    ConflictError,
    GmmboClientError,
    NotFoundError,
)
from gmmbo.client.schema import (
    BestBy,
    ConstraintSpec,
    GMMPolicy,
    Goal,
    KernelName,
    ModelSummary,
    ObjectiveSpec,
    PredictResponse,
    SpaceSpec,
    StudyPublic,
    TellRequest,
    TrialPublic,
    TrustRegionSpec,
    feasible,
)
from gmmbo.client.sync import Client

__all__ = ["Evaluate", "Progress", "Study", "find_study", "lease_seconds"]

#: The service's 409 codes of a study that has no best trial yet.
NO_TRIALS_YET = ("no_completed_trials", "no_feasible_trials")

logger = logging.getLogger("gmmbo.client.study")

#: What ``evaluate`` returns: the objective, or a dict of metrics that holds it.
EvaluateResult = float | Mapping[str, float]
Evaluate = Callable[[GMMPolicy], EvaluateResult]

#: Heartbeats per lease: one lost or slow heartbeat still leaves time for the next two.
HEARTBEATS_PER_LEASE = 3


def lease_seconds(trial: TrialPublic) -> float | None:
    """The service's lease on a pending trial, in seconds; ``None`` if it has none.

    ``lease_expires_at - heartbeat_at``: both come from the service's clock, so the
    difference is right however far this machine's clock is from it.
    """
    if trial.lease_expires_at is None or trial.heartbeat_at is None:
        return None
    return (trial.lease_expires_at - trial.heartbeat_at).total_seconds()


@dataclass(frozen=True)
class Progress:
    """What ``optimize``'s ``progress`` callback receives after each tell.

    Attributes:
        trial: The trial as told (``status`` ``"completed"`` or ``"failed"``).
        worker_id: The worker that evaluated it.
        n_done: Trials finished by this ``optimize`` call so far (this one included).
        n_failed: How many of them failed.
        n_trials: The ``n_trials`` asked for.
        best: The study's best completed trial so far (``None`` while there is none).
        error: Why the trial failed (the exception ``evaluate`` raised, or the
            ``ConflictError`` ``"trial_expired"`` of a tell too late), else ``None``.
    """

    trial: TrialPublic
    worker_id: str
    n_done: int
    n_failed: int
    n_trials: int
    best: TrialPublic | None
    error: BaseException | None


class Study:
    """A handle on one study of the service, through a :class:`gmmbo.client.Client`.

    Make one with :meth:`create` or :meth:`load`. ``info`` is the study as last read
    (:meth:`refresh` reads it again); ``best_trial`` is the best trial ``optimize`` found.
    """

    def __init__(self, client: Client, info: StudyPublic) -> None:
        self.client = client
        self.info = info
        self.best_trial: TrialPublic | None = None

    @classmethod
    def create(
        cls,
        client: Client,
        name: str,
        space: SpaceSpec | Mapping[str, Any],
        *,
        metric: str = "cost",
        goal: Goal = "minimize",
        kernel: KernelName = "auto",
        n_initial: int = 8,
        seed: int | None = None,
        load_if_exists: bool = False,
        trust_region: TrustRegionSpec | Mapping[str, Any] | None = None,
        learn_failures: bool = True,
        divergence_bound: float | None = None,
        start_at_centre: bool = True,
        objectives: Sequence[ObjectiveSpec | Mapping[str, Any]] | None = None,
        constraints: Sequence[ConstraintSpec | Mapping[str, Any]] = (),
        reference_point: Sequence[float] | None = None,
    ) -> Study:
        """Create a study on the service (see :meth:`client.Client.create_study`).

        With ``load_if_exists=True`` a program run twice (or by several robots at once)
        continues the study called ``name`` instead of starting a second one; a study of
        that name with another space, objective or kernel is a ``ConflictError`` (code
        ``"study_exists"``) that says what differs.
        """
        info = client.create_study(
            name,
            space,
            metric=metric,
            goal=goal,
            kernel=kernel,
            n_initial=n_initial,
            seed=seed,
            load_if_exists=load_if_exists,
            trust_region=trust_region,
            learn_failures=learn_failures,
            divergence_bound=divergence_bound,
            start_at_centre=start_at_centre,
            objectives=objectives,
            constraints=constraints,
            reference_point=reference_point,
        )
        return cls(client, info)

    @classmethod
    def load(cls, client: Client, name: str) -> Study:
        """The study called ``name``, or whose id is ``name``.

        Raises:
            AmbiguousStudyNameError: several studies have that name (load one by id).
            NotFoundError: no study has that name or that id.
        """
        return cls(client, find_study(client, name))

    def __repr__(self) -> str:
        return f"Study(id={self.id!r}, name={self.name!r}, {self.goal} {self.metric!r})"

    # ------------------------------------------------------------------ what it is

    @property
    def id(self) -> str:
        return self.info.id

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def metric(self) -> str:
        """The objective's metric."""
        return self.info.objective.metric

    @property
    def goal(self) -> Goal:
        return self.info.objective.goal

    @property
    def metrics(self) -> list[str]:
        """Every metric a tell must carry: the objectives', then the constrained ones."""
        return [o.metric for o in self.info.objectives] + [c.metric for c in self.info.constraints]

    @property
    def multi_objective(self) -> bool:
        """Whether the study has several objectives (a Pareto front, no single best)."""
        return len(self.info.objectives) > 1

    @property
    def space(self) -> SpaceSpec:
        return self.info.space

    def refresh(self) -> StudyPublic:
        """Read the study again (its trial counts change)."""
        self.info = self.client.get_study(self.id)
        return self.info

    def delete(self) -> None:
        """Delete the study and its trials on the service."""
        self.client.delete_study(self.id)

    # ------------------------------------------------------------------ ask / tell

    def ask(self, count: int = 1, worker_id: str | None = None) -> list[TrialPublic]:
        """Policies to evaluate next (see :meth:`client.Client.ask`)."""
        return self.client.ask(self.id, count, worker_id)

    def tell(
        self,
        trial: TrialPublic | str,
        value: float | Mapping[str, float] | None = None,
        *,
        failed: bool = False,
        idempotency_key: str | None = None,
        sems: float | Mapping[str, float] | None = None,
        episodes: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
    ) -> TrialPublic:
        """Report a trial's result: the objective as a number, or a dict of metrics that
        holds it; or ``failed=True`` (see :meth:`client.Client.tell`).

        A noisy result may carry ``sems`` (a number: the objective's standard error; or a
        dict per metric of ``value``) or ``episodes`` instead of ``value`` (a list: the
        objective's episode values; or a dict of lists per metric), e.g.
        ``study.tell(trial, episodes=[0.12, 0.10, 0.15])``.
        """
        trial_id = trial if isinstance(trial, str) else trial.id
        values = None if value is None else self._values(value)
        if sems is not None and not isinstance(sems, Mapping):
            sems = {self.metric: sems}
        if episodes is not None and not isinstance(episodes, Mapping):
            episodes = {self.metric: episodes}
        return self.client.tell(
            self.id,
            trial_id,
            values,
            failed=failed,
            idempotency_key=idempotency_key,
            sems=sems,
            episodes=episodes,
        )

    def attach(
        self,
        policy: GMMPolicy | Mapping[str, Any],
        value: float | Mapping[str, float],
        *,
        idempotency_key: str | None = None,
    ) -> TrialPublic:
        """Add a policy evaluated elsewhere (a warm start; see :meth:`client.Client.attach`)."""
        return self.client.attach(
            self.id, policy, self._values(value), idempotency_key=idempotency_key
        )

    def heartbeat(self, trial: TrialPublic | str) -> TrialPublic:
        """Renew a pending trial's lease (see :meth:`client.Client.heartbeat`)."""
        return self.client.heartbeat(self.id, trial if isinstance(trial, str) else trial.id)

    def trial(self, trial_id: str) -> TrialPublic:
        """One trial, as stored now."""
        return self.client.trial(self.id, trial_id)

    def trials(self) -> list[TrialPublic]:
        """Every trial, by number."""
        return self.client.trials(self.id)

    def best(self, by: BestBy | None = None) -> TrialPublic | None:
        """The best completed trial that meets the constraints, or ``None`` while there is
        none (the service's 409 ``no_completed_trials`` or ``no_feasible_trials``), and
        for a study with several objectives (see :meth:`pareto_front`); ``NotFoundError``
        if the study is gone. ``by``: see :meth:`client.Client.best` (``"model"``: by the
        GP's posterior mean)."""
        if self.multi_objective:
            return None
        try:
            return self.client.best(self.id, by)
        except ConflictError as exc:
            if exc.code in NO_TRIALS_YET:
                return None
            raise

    def pareto_front(self) -> list[TrialPublic]:
        """The completed trials that meet the constraints and that no other dominates, by
        number (for one objective: the best); ``[]`` while there is none."""
        try:
            return self.client.pareto_front(self.id)
        except ConflictError as exc:
            if exc.code in NO_TRIALS_YET:
                return []
            raise

    def feasible(self, trial: TrialPublic) -> bool:
        """Whether a completed trial meets the study's constraints."""
        return trial.status == "completed" and feasible(trial.values, self.info.constraints)

    def model(self, metric: str | None = None) -> ModelSummary:
        """The fitted GP of the first objective or of ``metric`` (see
        :meth:`client.Client.model`)."""
        return self.client.model(self.id, metric)

    def predict(
        self, policies: Iterable[GMMPolicy | Mapping[str, Any]], metric: str | None = None
    ) -> PredictResponse:
        """The GP's posterior at ``policies`` (see :meth:`client.Client.predict`)."""
        return self.client.predict(self.id, policies, metric)

    def objective_of(self, trial: TrialPublic) -> float | None:
        """The trial's objective value (``None`` unless it completed)."""
        if trial.status != "completed" or trial.values is None:
            return None
        value = trial.values.get(self.metric)
        return None if value is None else float(value)

    def is_better(self, a: TrialPublic, b: TrialPublic | None) -> bool:
        """Whether completed trial ``a`` beats ``b`` (ties: the earlier trial wins)."""
        value = self.objective_of(a)
        if value is None or self.multi_objective or not self.feasible(a):
            return False
        if b is None or (other := self.objective_of(b)) is None:
            return True
        if value == other:
            return a.number < b.number
        return value < other if self.goal == "minimize" else value > other

    def _values(self, value: float | Mapping[str, float]) -> dict[str, float]:
        """``evaluate``'s result as the values of a tell; ``ValueError``/``TypeError`` if it
        is not one."""
        if isinstance(value, Mapping):
            values = {str(k): _finite(v, str(k)) for k, v in value.items()}
            objectives = [o.metric for o in self.info.objectives]
            for metric in self.metrics:
                if metric not in values:
                    what = "objective's" if metric in objectives else "constrained"
                    raise ValueError(
                        f"the metrics {sorted(values)} lack the {what} metric {metric!r}"
                    )
        elif len(self.metrics) > 1:
            raise TypeError(f"expected a dict of the metrics {self.metrics}, got a number")
        else:
            values = {self.metric: _finite(value, self.metric)}
        TellRequest(trial_id="-", values=values)  # metric names and counts, as the API checks
        return values

    # ------------------------------------------------------------------ the loop

    def optimize(
        self,
        evaluate: Evaluate,
        n_trials: int,
        *,
        n_workers: int = 1,
        worker_prefix: str | None = None,
        progress: Callable[[Progress], None] | None = None,
    ) -> TrialPublic | None:
        """Run ask -> ``evaluate`` -> tell for ``n_trials`` trials on ``n_workers`` threads.

        Args:
            evaluate: Takes a policy, returns its objective (a float) or a dict of metrics
                holding the objective's metric. Called from the worker threads, up to
                ``n_workers`` at a time. Whatever it raises (an ``Exception``) fails the
                trial, which is logged and told ``failed``; the loop goes on.
            n_trials: Trials to start in all (failed ones count).
            n_workers: Parallel workers; worker ``i`` asks as ``f"{worker_prefix}-{i}"``.
            worker_prefix: Default: unique per call (host, process, random), so two loops
                never share a worker's pending trials. Reusing the prefix of an interrupted
                loop makes its workers first evaluate the trials left pending.
            progress: Called after each tell with a :class:`Progress`, one call at a time
                (from the worker threads). What it raises stops the loop and is raised.

        Returns:
            The study's best completed trial (also kept in ``best_trial``), ``None`` if no
            trial has completed.

        Raises:
            gmmbo.client.exceptions.GmmboClientError: a call to the service failed (after the
                client's retries); the other workers stop after their current trial.
        """
        if n_trials < 0:
            raise ValueError(f"n_trials: must be non-negative, got {n_trials}")
        if n_workers < 1:
            raise ValueError(f"n_workers: at least 1, got {n_workers}")
        prefix = worker_prefix or _unique_prefix()
        loop = _Loop(self, evaluate, n_trials, progress, self.best(), _Heartbeats(self))
        threads = [
            threading.Thread(
                target=loop.work,
                args=(f"{prefix}-{i}",),
                name=f"gmmbo-worker-{i}",
                daemon=True,  # a Ctrl-C must not wait for an evaluate to return
            )
            for i in range(min(n_workers, max(n_trials, 1)))
        ]
        try:
            for thread in threads:
                thread.start()
            for thread in threads:
                while thread.is_alive():
                    thread.join(timeout=0.2)  # stay responsive to Ctrl-C
        except BaseException:
            loop.stop.set()
            loop.heartbeats.close(wait=False)  # Ctrl-C: at once, as the workers
            raise
        loop.heartbeats.close()
        if loop.error is not None:
            raise loop.error
        self.best_trial = self.best()
        return self.best_trial


class _Loop:
    """The state the workers of one ``optimize`` call share (guarded by ``lock``)."""

    def __init__(
        self,
        study: Study,
        evaluate: Evaluate,
        n_trials: int,
        progress: Callable[[Progress], None] | None,
        best: TrialPublic | None,
        heartbeats: _Heartbeats,
    ) -> None:
        self.study = study
        self.heartbeats = heartbeats
        self.evaluate = evaluate
        self.n_trials = n_trials
        self.progress = progress
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.to_start = n_trials
        self.n_done = 0
        self.n_failed = 0
        self.best = best
        self.error: BaseException | None = None
        #: Exception types whose traceback was logged: a robot that fails often (a joint
        #: limit, a fall) gets one traceback per kind of failure, then a line per trial.
        self.traced: set[type[BaseException]] = set()

    def _claim(self) -> bool:
        with self.lock:
            if self.stop.is_set() or self.to_start == 0:
                return False
            self.to_start -= 1
            return True

    def work(self, worker_id: str) -> None:
        try:
            while self._claim():
                self._one_trial(worker_id)
        except BaseException as exc:
            with self.lock:
                if self.error is None:
                    self.error = exc
            self.stop.set()

    def _one_trial(self, worker_id: str) -> None:
        study = self.study
        # A worker has at most one pending trial here; an ask returns it again if a tell
        # was lost, and the pending trials of a reused worker id first.
        trial = study.ask(1, worker_id)[0]
        error: BaseException | None = None
        values: dict[str, float] | None = None
        self.heartbeats.add(trial)
        try:
            values = study._values(self.evaluate(trial.policy))
        except Exception as exc:
            error = exc
            with self.lock:
                first = type(exc) not in self.traced
                self.traced.add(type(exc))
            logger.warning(
                "trial %d failed: %s: %s%s",
                trial.number,
                type(exc).__name__,
                exc,
                "" if first else " (traceback logged for its first failure)",
                exc_info=exc if first else None,
            )
        finally:
            self.heartbeats.remove(trial.id)
        try:
            told = study.tell(trial, values, failed=values is None)
        except ConflictError as exc:
            if exc.code != "trial_expired":
                raise
            # The service failed the trial: its result cannot be stored any more.
            logger.warning("trial %d expired before it was told: %s", trial.number, exc.detail)
            error = error or exc
            told = study.trial(trial.id)
        with self.lock:
            self.n_done += 1
            self.n_failed += told.status == "failed"
            if study.is_better(told, self.best):
                self.best = told
            if self.progress is not None:
                self.progress(
                    Progress(
                        trial=told,
                        worker_id=worker_id,
                        n_done=self.n_done,
                        n_failed=self.n_failed,
                        n_trials=self.n_trials,
                        best=self.best,
                        error=error,
                    )
                )


class _Heartbeats:
    """Renews the leases of the trials being evaluated, from one thread per ``optimize``.

    Workers ``add`` a trial when they start evaluating it and ``remove`` it before they
    tell; a trial without a lease (``lease_seconds`` is ``None``) is not tracked, and the
    thread starts with the first trial that has one.
    """

    def __init__(self, study: Study) -> None:
        self.study = study
        self._due: dict[str, tuple[float, float]] = {}  # trial id -> (next beat, interval)
        self._changed = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def add(self, trial: TrialPublic) -> None:
        lease = lease_seconds(trial)
        if lease is None:
            return
        interval = lease / HEARTBEATS_PER_LEASE
        with self._changed:
            self._due[trial.id] = (time.monotonic() + interval, interval)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="gmmbo-heartbeats", daemon=True
                )
                self._thread.start()
            self._changed.notify()

    def remove(self, trial_id: str) -> None:
        with self._changed:
            self._due.pop(trial_id, None)

    def close(self, *, wait: bool = True) -> None:
        """Stop sending heartbeats; with ``wait``, until the one in flight is done."""
        with self._changed:
            self._closed = True
            self._changed.notify()
        if wait and self._thread is not None:
            self._thread.join()

    def _run(self) -> None:
        while True:
            with self._changed:
                while True:
                    if self._closed:
                        return
                    now = time.monotonic()
                    ready = [tid for tid, (due, _) in self._due.items() if due <= now]
                    if ready:
                        break
                    soonest = min((due for due, _ in self._due.values()), default=now + 60.0)
                    self._changed.wait(soonest - now)
            for trial_id in ready:
                self._beat(trial_id)

    def _beat(self, trial_id: str) -> None:
        try:
            self.study.client.heartbeat(self.study.id, trial_id)
        except ConflictError as exc:  # expired, or told meanwhile: no more heartbeats
            with self._changed:
                tracked = self._due.pop(trial_id, None) is not None
            if tracked:
                logger.warning("heartbeat of trial %s refused: %s", trial_id, exc.detail)
            return
        except GmmboClientError as exc:  # after the client's retries; the next may pass
            logger.warning("heartbeat of trial %s failed: %s", trial_id, exc)
        with self._changed:
            if trial_id in self._due:
                interval = self._due[trial_id][1]
                self._due[trial_id] = (time.monotonic() + interval, interval)


def find_study(client: Client, name: str) -> StudyPublic:
    """The one study called ``name``, else the study whose id is ``name`` (see
    :meth:`Study.load`)."""
    named = client.list_studies(name=name)
    if len(named) > 1:
        raise AmbiguousStudyNameError(name, named)
    if named:
        return named[0]
    try:
        return client.get_study(name)
    except NotFoundError as exc:
        raise NotFoundError(
            exc.status,
            exc.code,
            f"no study is called {name!r} or has that id",
            request=exc.request,
            response=exc.response,
        ) from exc


def _finite(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name}: expected a finite number, got {number}")
    return number


def _unique_prefix() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"

"""``AsyncClient``: the asynchronous SDK of the gmmbo HTTP API (over ``httpx.AsyncClient``).

Example::

    from gmmbo.client import AsyncClient

    async with AsyncClient("http://127.0.0.1:8000") as client:
        study = await client.create_study("reach", space, metric="f2", n_initial=8)
        (trial,) = await client.ask(study.id, worker_id="robot-1")
        await client.tell(study.id, trial.id, {"f2": 0.04})

The call logic (request building, response parsing, error mapping, when to retry) lives in
``gmmbo.client._base``, shared with :class:`gmmbo.client.Client`; this module only sends. It runs on
asyncio or trio (the waits between retries are ``anyio.sleep``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from types import TracebackType
from typing import Any, TypeVar

import anyio
import httpx

from gmmbo.client._base import (
    DEFAULT_TIMEOUT,
    Attempts,
    BaseClient,
    Call,
    RetryPolicy,
    StudyOutcomes,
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
    TrialPublic,
    TrustRegionSpec,
)

__all__ = ["AsyncClient"]

T = TypeVar("T")


class AsyncClient(BaseClient):
    """An asynchronous client of the gmmbo service; tasks may share one.

    Args:
        base_url: The service, e.g. ``"http://127.0.0.1:8000"`` (default: ``GMMBO_URL``,
            else ``http://127.0.0.1:8000``). A path prefix is kept.
        api_key: Sent as ``Authorization: Bearer KEY`` (default: ``GMMBO_API_KEY``, else
            none).
        timeout: Seconds, or an ``httpx.Timeout`` (default: 5 s to connect, 60 s to answer;
            ``None``: wait forever).
        retries: Retries after a failed attempt, when safe (see ``gmmbo.client._base``): an int
            (that many, with the default backoff) or a :class:`gmmbo.client.RetryPolicy`
            (default: ``RetryPolicy()``, up to 7 retries); ``0`` never retries.
        transport: The httpx transport (default: a fresh ``httpx.AsyncHTTPTransport``); tests
            inject one to drop responses or fake failures.
        headers: Extra headers sent with every request.

    Every method raises a :mod:`gmmbo.client.exceptions` error when the call fails.
    """

    def __init__(
        self,
        base_url: str | httpx.URL | None = None,
        *,
        api_key: str | None = None,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT,
        retries: int | RetryPolicy | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(
            base_url, api_key=api_key, timeout=timeout, retries=retries, headers=headers
        )
        self._http = httpx.AsyncClient(
            base_url=self.base_url,
            headers=self._headers,
            timeout=self.timeout,
            transport=transport,
        )

    async def aclose(self) -> None:
        """Close the connections (``async with AsyncClient(...) as client:`` does it)."""
        await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def _send(self, call: Call[T]) -> T:
        request = self._http.build_request(
            call.method, call.path, json=call.body, headers=call.headers, params=call.params
        )
        attempts = Attempts()
        while True:
            try:
                response = await self._http.send(request)
            except httpx.TransportError as exc:
                delay = self._retry_delay(call, attempts, error=exc)
                if delay is None:
                    raise self._transport_error(exc, request) from exc
                attempts.retry(error=exc)
            else:
                delay = self._retry_delay(call, attempts, response=response)
                if delay is None:
                    return self._result(call, response, attempts)
                attempts.retry(response=response)
            await anyio.sleep(delay)

    # ------------------------------------------------------------------ studies

    async def create_study(
        self,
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
    ) -> StudyPublic:
        """Create a study (``POST /v1/studies``).

        Args:
            name: A name for people (not unique).
            space: The policy space (a ``SpaceSpec`` or its JSON).
            metric: The reported metric the study optimises.
            goal: ``"minimize"`` or ``"maximize"`` it.
            objectives: Instead of ``metric`` and ``goal``: 1 to 4 ``{metric, goal}``
                (``ObjectiveSpec``) optimised together; with two or more the study
                searches for their Pareto front (:meth:`pareto_front`).
            constraints: Outcome constraints ``{metric, op: "<=" | ">=", bound}``
                (``ConstraintSpec``): ``best`` and ``pareto_front`` keep the trials that
                meet them, and the search weighs by the probability that they hold.
            reference_point: Several objectives: the hypervolume's reference point, one
                value per objective (default: inferred from the observed front).
            kernel: ``"auto"`` (default: the best-predicting of the others, chosen at
                every refit), ``"trajectory"`` (needs ``space.gmr``), ``"euclidean"``,
                ``"ppk-smooth"``, ``"gmm-ard"`` (eq. 4) or ``"gmm"`` (eq. 2).
            n_initial: Sobol trials before the GP takes over.
            seed: Seed of the Sobol sequence and the GP fits (``None``: from the id).
            load_if_exists: Return the oldest study called ``name`` instead, if there is
                one; it must have the same space, objective and kernel (else
                ``ConflictError`` with code ``"study_exists"``) and keeps its own
                ``n_initial`` and seed. Workers that start together get the same study.
            trust_region: Optimise the acquisition in a TuRBO-style box around the best
                trial (``{}`` for TuRBO-1's defaults; see ``TrustRegionSpec``); ``None``:
                over the whole space.
            learn_failures: Learn from trials told failed (default): a failure model
                weighs the acquisition by the probability of success and failed policies are
                never suggested again; ``False`` ignores failed trials.
            divergence_bound: Keep every suggestion within this normalised PPK distance of
                ``space.centre`` (a space built with ``SpaceSpec.around``); ``None``: no bound.
            start_at_centre: Trial 0 is the space's centre (default): ``space.centre``
                if given, else the middle of every box; ``False``: a Sobol point.

        Not retried after a timeout or a dropped response (it would create a second study),
        except with ``load_if_exists``, which finds the first one again.
        """
        options = (n_initial, seed, load_if_exists, trust_region, learn_failures)
        call = self._create_study(
            name,
            space,
            metric,
            goal,
            kernel,
            *options,
            divergence_bound=divergence_bound,
            start_at_centre=start_at_centre,
            outcomes=StudyOutcomes(objectives, constraints, reference_point),
        )
        return await self._send(call)

    async def get_study(self, study_id: str) -> StudyPublic:
        """One study with its trial counts (``NotFoundError`` if there is none)."""
        return await self._send(self._get_study(study_id))

    async def list_studies(self, name: str | None = None) -> list[StudyPublic]:
        """Every study this API key can see (only those called ``name``, if given), oldest
        first."""
        return await self._send(self._list_studies(name))

    async def delete_study(self, study_id: str) -> None:
        """Delete a study and its trials."""
        await self._send(self._delete_study(study_id))

    # ------------------------------------------------------------------ trials

    async def ask(
        self, study_id: str, count: int = 1, worker_id: str | None = None
    ) -> list[TrialPublic]:
        """Policies to evaluate next (``count`` pending trials).

        With a ``worker_id``, asking again while that worker has pending trials returns
        those same trials, so the call is retried safely; without one, only when the
        request was not sent.
        """
        return await self._send(self._ask(study_id, count, worker_id))

    async def tell(
        self,
        study_id: str,
        trial_id: str,
        values: Mapping[str, float] | None = None,
        *,
        failed: bool = False,
        idempotency_key: str | None = None,
        sems: Mapping[str, float] | None = None,
        episodes: Mapping[str, Sequence[float]] | None = None,
    ) -> TrialPublic:
        """Report a trial's metrics (``values``, which must hold the objective's metric) or
        its failure (``failed=True``, no values). A noisy evaluation may give ``sems`` (a
        standard error per metric of ``values``: the GP takes it as known noise) or
        ``episodes`` (several episodes' values of a metric instead of one value; the
        service stores them, their mean and its standard error). An identical repeated
        tell returns the same trial; a different one on a finished trial is a ``ConflictError``
        (``"trial_finished"``), any tell on a trial whose lease expired too
        (``"trial_expired"``).

        Sent with an ``Idempotency-Key`` (``idempotency_key``, default a fresh UUID), the
        same on every retry: the service stores one result and answers retries with the
        first response. Pass your own key to make a tell repeated across restarts safe.
        """
        call = self._tell(study_id, trial_id, values, failed, idempotency_key, sems, episodes)
        return await self._send(call)

    async def attach(
        self,
        study_id: str,
        policy: GMMPolicy | Mapping[str, Any],
        values: Mapping[str, float],
        *,
        idempotency_key: str | None = None,
    ) -> TrialPublic:
        """Add a policy evaluated elsewhere, with its metrics (a warm start).

        Sent with an ``Idempotency-Key`` (``idempotency_key``, default a fresh UUID), so a
        retry after a lost response attaches nothing more and returns the first trial.
        """
        return await self._send(self._attach(study_id, policy, values, idempotency_key))

    async def heartbeat(self, study_id: str, trial_id: str) -> TrialPublic:
        """Renew a pending trial's lease while it is evaluated (``POST .../heartbeat``).

        When the service has a lease, a pending trial's ``lease_expires_at`` is set: without
        a heartbeat by then it is failed (``failure_reason`` ``"lease_expired"``), and this
        call and its tell raise ``ConflictError`` with code ``"trial_expired"``.
        :meth:`client.Study.optimize` sends heartbeats by itself.
        """
        return await self._send(self._heartbeat(study_id, trial_id))

    async def trial(self, study_id: str, trial_id: str) -> TrialPublic:
        """One trial of the study (``NotFoundError`` if there is none)."""
        return await self._send(self._trial(study_id, trial_id))

    async def trials(self, study_id: str) -> list[TrialPublic]:
        """Every trial of the study, by number."""
        return await self._send(self._trials(study_id))

    async def best(self, study_id: str, by: BestBy | None = None) -> TrialPublic:
        """The best completed trial that meets the constraints (``ConflictError`` with code
        ``"no_completed_trials"`` while there is none, ``"no_feasible_trials"`` while none
        meets them, ``"multi_objective"`` for several objectives: see
        :meth:`pareto_front`). ``by="model"``: the best by the GP's posterior
        mean (noise-aware), ``"observed"`` by its told value; default ``"model"`` for a
        study with standard errors or episodes, else ``"observed"``."""
        return await self._send(self._best(study_id, by))

    async def pareto_front(self, study_id: str) -> list[TrialPublic]:
        """The completed trials that meet the constraints and that no other dominates, by
        number (for one objective: the best). ``ConflictError`` like :meth:`best`."""
        return await self._send(self._pareto(study_id))

    # ------------------------------------------------------------------ the model

    async def model(self, study_id: str, metric: str | None = None) -> ModelSummary:
        """The fitted GP of the first objective, or of ``metric`` (a second objective or a
        constrained metric: each has its own GP): hyperparameters and each component's
        relevance (``ConflictError`` with code ``"no_model_yet"`` below 2 completed
        trials; ``InvalidInputError`` for a metric the study does not model)."""
        return await self._send(self._model(study_id, metric))

    async def predict(
        self,
        study_id: str,
        policies: Iterable[GMMPolicy | Mapping[str, Any]],
        metric: str | None = None,
    ) -> PredictResponse:
        """The GP's posterior mean and standard deviation at ``policies``, in the units of
        the first objective or of ``metric``."""
        return await self._send(self._predict(study_id, policies, metric))

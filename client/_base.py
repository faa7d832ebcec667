"""What ``Client`` and ``AsyncClient`` share: request building, response parsing, error
mapping and the retry policy.

Like httpx's ``BaseClient``, everything that does not wait on the network lives here, once.
Each API call is described by a :class:`Call`: its method, path, JSON body, how to parse a
success, and whether repeating it is safe. ``Client._send`` and ``AsyncClient._send`` only
carry a call out: send, ask :meth:`BaseClient._retry_delay` whether to try again, note the
attempt in the call's :class:`Attempts`, sleep (``time.sleep`` or ``anyio.sleep``), and
finally :meth:`BaseClient._result`.

When is a retry safe? A request that never reached the service (connect errors, a pool
timeout) can always be sent again. One that may have reached it (a timeout, a dropped
response, a 503) is sent again only if repeating it changes nothing:

* reads (``GET``, ``predict``);
* ``ask`` with a ``worker_id``: the service returns that worker's pending trials instead of
  creating new ones, so a retried ask yields the trials of the first;
* ``tell`` and ``attach``: each call sends an ``Idempotency-Key`` (a fresh UUID, or the
  caller's own), the same on every attempt, so the service stores one result and answers a
  retry with the first response;
* ``heartbeat``: renewing a lease twice is renewing it;
* ``delete_study``: a retried delete that finds the study gone has done its job, if an
  earlier attempt may have reached the service (a 404 after attempts that were all refused
  or never sent is the service's answer: there was no such study).

``create_study`` and ``ask`` without ``worker_id`` would create a second study or trial, so
they are retried only when the request was not sent. 4xx answers are never retried: the
same request would get the same answer.

A refused connection is retried only once the client has had an answer from the service (a
restart, a replica going away). Before that, nothing listens at the URL and waiting will not
change it: the call fails at once with "is `gmmbo serve` running at URL?".
"""

from __future__ import annotations

import numbers
import os
import random
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, Literal, NamedTuple, TypeVar
from urllib.parse import quote

import httpx
from pydantic import BaseModel
from pydantic import ValidationError as PydanticValidationError

from gmmbo.client import exceptions
from gmmbo.client.schema import (
    AskRequest,
    AskResponse,
    AttachRequest,
    BestBy,
    ConstraintSpec,
    ErrorBody,
    GMMPolicy,
    Goal,
    KernelName,
    ModelSummary,
    ObjectiveSpec,
    PredictRequest,
    PredictResponse,
    SpaceSpec,
    StudyCreate,
    StudyList,
    StudyPublic,
    TellRequest,
    TrialList,
    TrialPublic,
    TrustRegionSpec,
)

__all__ = [
    "API_KEY_VARIABLE",
    "DEFAULT_TIMEOUT",
    "DEFAULT_URL",
    "IDEMPOTENCY_KEY_HEADER",
    "URL_VARIABLE",
    "Attempts",
    "BaseClient",
    "Call",
    "RetryPolicy",
]

T = TypeVar("T")

#: Where the service is when neither ``base_url`` nor ``GMMBO_URL`` says.
DEFAULT_URL = "http://127.0.0.1:8000"
URL_VARIABLE = "GMMBO_URL"
API_KEY_VARIABLE = "GMMBO_API_KEY"
#: 5 s to connect; 60 s for an answer (an ask that fits a GP can take seconds).
DEFAULT_TIMEOUT = httpx.Timeout(60.0, connect=5.0)
USER_AGENT = f"gmmbo-client/0.1.0 httpx/{httpx.__version__}"
#: Sent with tells and attaches, so that their retries are safe.
IDEMPOTENCY_KEY_HEADER = "Idempotency-Key"

#: httpx errors after which the request had provably not been sent.
_UNSENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
#: httpx errors after which the service may have acted on the request.
_MAYBE_SENT = (httpx.TimeoutException, httpx.NetworkError, httpx.RemoteProtocolError)


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how patiently a call is retried (when it is safe, see the module).

    The wait before retry ``n`` (1, 2, ...) is ``min(max_backoff, backoff * 2**(n-1))``
    shortened by a random fraction of up to ``jitter`` (so that many workers do not retry in
    step), and never shorter than the service's ``Retry-After`` (capped at ``max_backoff``).

    Attributes:
        max_attempts: Attempts in all, the first included (1: never retry).
        backoff: Seconds before the first retry.
        max_backoff: Longest wait between two attempts.
        jitter: Largest fraction (0 to 1) cut at random from each wait.
    """

    #: Eight: the waits of a 503 add up to 17-32 s (with the service's ``Retry-After: 1``
    #: as the floor), longer than a database restart, so a call spans one.
    max_attempts: int = 8
    backoff: float = 0.5
    max_backoff: float = 8.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts: at least 1 (the first attempt)")
        if self.backoff < 0 or self.max_backoff < 0:
            raise ValueError("backoff, max_backoff: must be non-negative")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError("jitter: must lie in [0, 1]")

    def delay(self, retry: int, retry_after: float | None, rng: random.Random) -> float:
        """Seconds to wait before retry number ``retry`` (1-based)."""
        wait = min(self.max_backoff, self.backoff * 2.0 ** (retry - 1))
        wait *= 1.0 - self.jitter * rng.random()
        if retry_after is not None:
            wait = max(wait, min(retry_after, self.max_backoff))
        return wait


#: ``retries=None`` and no argument: seven retries, 0.5 s, 1 s, 2 s, 4 s, then 8 s (less
#: jitter) apart.
DEFAULT_RETRIES = RetryPolicy()

Method = Literal["GET", "POST", "DELETE"]


@dataclass(frozen=True)
class Call(Generic[T]):
    """One API call, described without sending it.

    Attributes:
        method: The HTTP method.
        path: The path below the base URL (ids already quoted).
        parse: Turns a success response into the call's result.
        body: The JSON body, if any.
        idempotent: Whether sending it twice has the effect of sending it once (then it is
            retried after timeouts, dropped responses and 503s, not only connect errors).
        gone_is_done: A 404 on a retry means an earlier attempt did the job (delete), when
            one may have reached the service.
        expect: The success statuses.
        headers: Headers of this call only (the same on every attempt), e.g. its
            ``Idempotency-Key``.
        params: The query string's parameters.
    """

    method: Method
    path: str
    parse: Callable[[httpx.Response], T]
    body: dict[str, Any] | None = None
    idempotent: bool = True
    gone_is_done: bool = False
    expect: tuple[int, ...] = field(default=(200,))
    headers: dict[str, str] | None = None
    params: dict[str, str] | None = None


@dataclass
class Attempts:
    """The attempts of one call so far (each send loop keeps its own: a client is shared
    between threads).

    Attributes:
        number: The current attempt, from 1.
        may_have_arrived: Whether an earlier attempt may have reached the service and acted
            (an answer came, or the request went out before the connection failed); not
            after connect errors and pool timeouts only, which were provably never sent.
    """

    number: int = 1
    may_have_arrived: bool = False

    def retry(
        self, *, error: httpx.TransportError | None = None, response: httpx.Response | None = None
    ) -> None:
        """Note how the current attempt ended (``error`` or ``response``) and go to the next."""
        if response is not None or not isinstance(error, _UNSENT):
            self.may_have_arrived = True
        self.number += 1


M = TypeVar("M", bound=BaseModel)


def _parser(model: type[M]) -> Callable[[httpx.Response], M]:
    def parse(response: httpx.Response) -> M:
        return model.model_validate_json(response.content)

    return parse


def _studies(response: httpx.Response) -> list[StudyPublic]:
    return StudyList.model_validate_json(response.content).studies


def _trials(response: httpx.Response) -> list[TrialPublic]:
    return TrialList.model_validate_json(response.content).trials


def _asked(response: httpx.Response) -> list[TrialPublic]:
    return AskResponse.model_validate_json(response.content).trials


def _nothing(response: httpx.Response) -> None:
    return None


def _segment(value: str) -> str:
    """``value`` as one URL path segment (an id can never climb out of its route)."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"expected a non-empty id string, got {value!r}")
    return quote(value, safe="")


def _metric_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """Metric values as Python floats: numpy scalars (``np.float32`` included) are numbers
    here; anything else (a bool, a string) is left for the wire schema to refuse."""
    return {
        name: float(value)
        if isinstance(value, numbers.Real) and not isinstance(value, bool)
        else value
        for name, value in values.items()
    }


class StudyOutcomes(NamedTuple):
    """What a study optimises besides one ``metric`` (see ``Client.create_study``)."""

    objectives: Sequence[ObjectiveSpec | Mapping[str, Any]] | None = None
    constraints: Sequence[ConstraintSpec | Mapping[str, Any]] = ()
    reference_point: Sequence[float] | None = None


def _body(model: BaseModel) -> dict[str, Any]:
    return model.model_dump(mode="json", exclude_none=True)


def _idempotency_headers(key: str | None) -> dict[str, str]:
    """The ``Idempotency-Key`` of one call: the caller's, or a fresh UUID."""
    if key is None:
        key = str(uuid.uuid4())
    elif (
        not isinstance(key, str)
        or not 1 <= len(key) <= 255
        or not all("!" <= c <= "~" for c in key)
    ):
        raise ValueError(
            "idempotency_key: 1 to 255 visible ASCII characters (no spaces), e.g. a UUID"
        )
    return {IDEMPOTENCY_KEY_HEADER: key}


def _policy(policy: GMMPolicy | Mapping[str, Any]) -> GMMPolicy:
    return policy if isinstance(policy, GMMPolicy) else GMMPolicy.model_validate(policy)


class BaseClient:
    """The configuration and the call logic of :class:`gmmbo.client.Client` and
    :class:`gmmbo.client.AsyncClient` (see their docstrings for the arguments)."""

    def __init__(
        self,
        base_url: str | httpx.URL | None = None,
        *,
        api_key: str | None = None,
        timeout: float | httpx.Timeout | None = DEFAULT_TIMEOUT,
        retries: int | RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        url = base_url if base_url is not None else os.environ.get(URL_VARIABLE) or DEFAULT_URL
        self.base_url = httpx.URL(str(url))
        if self.base_url.scheme not in ("http", "https") or not self.base_url.host:
            raise ValueError(f"base_url: expected http(s)://host[:port][/prefix], got {url!r}")
        key = api_key if api_key is not None else os.environ.get(API_KEY_VARIABLE) or None
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)
        if retries is None:
            self.retries = DEFAULT_RETRIES
        elif isinstance(retries, int):
            self.retries = RetryPolicy(max_attempts=retries + 1)
        else:
            self.retries = retries
        self._headers = {"User-Agent": USER_AGENT, "Accept": "application/json"}
        if key:
            self._headers["Authorization"] = f"Bearer {key}"
        self._headers.update(headers or {})
        self._rng = random.Random()
        #: Whether any response has come from the service (then a refused connection is
        #: worth retrying: it was there a moment ago).
        self._reached = False

    def __repr__(self) -> str:  # never shows the key
        return f"{type(self).__name__}({str(self.base_url)!r})"

    # ------------------------------------------------------------------ the calls

    def _create_study(
        self,
        name: str,
        space: SpaceSpec | Mapping[str, Any],
        metric: str,
        goal: Goal,
        kernel: KernelName,
        n_initial: int,
        seed: int | None,
        load_if_exists: bool = False,
        trust_region: TrustRegionSpec | Mapping[str, Any] | None = None,
        learn_failures: bool = True,
        divergence_bound: float | None = None,
        start_at_centre: bool = True,
        outcomes: StudyOutcomes | None = None,
    ) -> Call[StudyPublic]:
        objectives, constraints, reference_point = outcomes or StudyOutcomes()
        several = None
        if objectives is not None:
            several = [
                o if isinstance(o, ObjectiveSpec) else ObjectiveSpec.model_validate(o)
                for o in objectives
            ]
        body = StudyCreate(
            name=name,
            space=space if isinstance(space, SpaceSpec) else SpaceSpec.model_validate(space),
            objective=ObjectiveSpec(metric=metric, goal=goal) if several is None else None,
            objectives=several,
            constraints=[
                c if isinstance(c, ConstraintSpec) else ConstraintSpec.model_validate(c)
                for c in constraints
            ],
            reference_point=list(reference_point) if reference_point is not None else None,
            kernel=kernel,
            n_initial=n_initial,
            seed=seed,
            trust_region=(
                trust_region
                if trust_region is None or isinstance(trust_region, TrustRegionSpec)
                else TrustRegionSpec.model_validate(trust_region)
            ),
            learn_failures=learn_failures,
            divergence_bound=divergence_bound,
            start_at_centre=start_at_centre,
        )
        if load_if_exists:  # the service finds the study again: safe to repeat
            return Call(
                "POST",
                "/v1/studies",
                _parser(StudyPublic),
                _body(body),
                expect=(200, 201),
                params={"load_if_exists": "true"},
            )
        return Call(
            "POST",
            "/v1/studies",
            _parser(StudyPublic),
            _body(body),
            idempotent=False,
            expect=(201,),
        )

    def _get_study(self, study_id: str) -> Call[StudyPublic]:
        return Call("GET", f"/v1/studies/{_segment(study_id)}", _parser(StudyPublic))

    def _list_studies(self, name: str | None = None) -> Call[list[StudyPublic]]:
        return Call("GET", "/v1/studies", _studies, params=None if name is None else {"name": name})

    def _delete_study(self, study_id: str) -> Call[None]:
        path = f"/v1/studies/{_segment(study_id)}"
        return Call("DELETE", path, _nothing, gone_is_done=True, expect=(204,))

    def _ask(self, study_id: str, count: int, worker_id: str | None) -> Call[list[TrialPublic]]:
        body = AskRequest(count=count, worker_id=worker_id)
        path = f"/v1/studies/{_segment(study_id)}/ask"
        # Without a worker id, a repeated ask would create a second set of trials.
        return Call("POST", path, _asked, _body(body), idempotent=worker_id is not None)

    def _tell(
        self,
        study_id: str,
        trial_id: str,
        values: Mapping[str, float] | None,
        failed: bool,
        idempotency_key: str | None = None,
        sems: Mapping[str, float] | None = None,
        episodes: Mapping[str, Sequence[float]] | None = None,
    ) -> Call[TrialPublic]:
        if failed:
            body = TellRequest(trial_id=trial_id, status="failed", values=None)
            if values is not None or sems is not None or episodes is not None:
                raise ValueError("values: a failed trial carries no values, sems or episodes")
        else:
            body = TellRequest(
                trial_id=trial_id,
                values=_metric_values(values) if values else None,
                sems=_metric_values(sems) if sems else None,
                episodes=(
                    {name: [float(v) for v in runs] for name, runs in episodes.items()}
                    if episodes
                    else None
                ),
            )
        path = f"/v1/studies/{_segment(study_id)}/tell"
        headers = _idempotency_headers(idempotency_key)
        return Call("POST", path, _parser(TrialPublic), _body(body), headers=headers)

    def _attach(
        self,
        study_id: str,
        policy: GMMPolicy | Mapping[str, Any],
        values: Mapping[str, float],
        idempotency_key: str | None = None,
    ) -> Call[TrialPublic]:
        body = AttachRequest(policy=_policy(policy), values=_metric_values(values))
        path = f"/v1/studies/{_segment(study_id)}/trials"
        # Idempotent through its key: a retry after a lost response attaches nothing more.
        headers = _idempotency_headers(idempotency_key)
        return Call("POST", path, _parser(TrialPublic), _body(body), expect=(201,), headers=headers)

    def _heartbeat(self, study_id: str, trial_id: str) -> Call[TrialPublic]:
        path = f"/v1/studies/{_segment(study_id)}/trials/{_segment(trial_id)}/heartbeat"
        return Call("POST", path, _parser(TrialPublic))

    def _trial(self, study_id: str, trial_id: str) -> Call[TrialPublic]:
        path = f"/v1/studies/{_segment(study_id)}/trials/{_segment(trial_id)}"
        return Call("GET", path, _parser(TrialPublic))

    def _trials(self, study_id: str) -> Call[list[TrialPublic]]:
        return Call("GET", f"/v1/studies/{_segment(study_id)}/trials", _trials)

    def _best(self, study_id: str, by: BestBy | None = None) -> Call[TrialPublic]:
        path = f"/v1/studies/{_segment(study_id)}/best"
        return Call("GET", path, _parser(TrialPublic), params=None if by is None else {"by": by})

    def _pareto(self, study_id: str) -> Call[list[TrialPublic]]:
        return Call("GET", f"/v1/studies/{_segment(study_id)}/pareto", _trials)

    def _model(self, study_id: str, metric: str | None = None) -> Call[ModelSummary]:
        path = f"/v1/studies/{_segment(study_id)}/model"
        params = None if metric is None else {"metric": metric}
        return Call("GET", path, _parser(ModelSummary), params=params)

    def _predict(
        self,
        study_id: str,
        policies: Iterable[GMMPolicy | Mapping[str, Any]],
        metric: str | None = None,
    ) -> Call[PredictResponse]:
        body = PredictRequest(policies=[_policy(p) for p in policies], metric=metric)
        path = f"/v1/studies/{_segment(study_id)}/predict"
        return Call("POST", path, _parser(PredictResponse), _body(body))

    # ------------------------------------------------------------------ sending, shared

    def _retry_delay(
        self,
        call: Call[Any],
        attempts: Attempts,
        *,
        error: httpx.TransportError | None = None,
        response: httpx.Response | None = None,
    ) -> float | None:
        """Seconds to wait before the next attempt, or ``None``: do not retry."""
        attempt = attempts.number
        if attempt >= self.retries.max_attempts:
            return None
        retry_after = None
        if response is not None:
            if response.status_code != 503 or not call.idempotent:
                return None
            retry_after = exceptions.retry_after_seconds(response)
        elif not isinstance(error, _UNSENT) and not (
            call.idempotent and isinstance(error, _MAYBE_SENT)
        ):
            return None
        elif not self._reached and error is not None and _refused(error):
            return None  # nobody listens there; waiting will not start the service
        return self.retries.delay(attempt, retry_after, self._rng)

    def _transport_error(
        self, error: httpx.TransportError, request: httpx.Request
    ) -> exceptions.TransportError:
        return transport_error(error, request, service_url=self.base_url)

    def _result(self, call: Call[T], response: httpx.Response, attempts: Attempts) -> T:
        """The call's result from its (last) response, or the API error it carries."""
        self._reached = True
        request = response.request
        if response.status_code == 404 and call.gone_is_done and attempts.may_have_arrived:
            return call.parse(response)  # an earlier attempt did it; its answer was lost
        if response.status_code >= 400:
            raise _api_error(response)
        if response.status_code not in call.expect:
            raise exceptions.UnexpectedResponseError(
                f"{call.method} {call.path}: expected status {call.expect[0]}, "
                f"got {response.status_code}",
                request=request,
                response=response,
            )
        try:
            return call.parse(response)
        except (PydanticValidationError, ValueError) as exc:
            raise exceptions.UnexpectedResponseError(
                f"{call.method} {call.path}: the response does not match the wire schema "
                f"(a service of another version?): {exc}",
                request=request,
                response=response,
            ) from exc


def _api_error(response: httpx.Response) -> exceptions.APIError:
    status = response.status_code
    try:
        body = ErrorBody.model_validate_json(response.content)
        code, detail, field_name = body.error, body.detail, body.field
    except (PydanticValidationError, ValueError):  # not the service's body: a proxy, say
        code = "http_error"
        detail = response.text.strip()[:300] or response.reason_phrase
        field_name = None
    cls = exceptions.ERROR_OF_STATUS.get(status)
    if cls is None:
        cls = exceptions.ServerError if status >= 500 else exceptions.APIError
    return cls(status, code, detail, field_name, request=response.request, response=response)


def _refused(error: BaseException) -> bool:
    """Whether ``error`` (or what caused it) is a refused TCP connection."""
    seen: BaseException | None = error
    while seen is not None:
        if isinstance(seen, ConnectionRefusedError):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def transport_error(
    error: httpx.TransportError, request: httpx.Request, *, service_url: httpx.URL | None = None
) -> exceptions.TransportError:
    """The SDK's error for an httpx transport error (raise it ``from error``).

    A refused connection says so in one line, with the question to ask: is the service
    running at ``service_url`` (default: the request's origin)?
    """
    if isinstance(error, httpx.ConnectError) and _refused(error):
        where = str(service_url or request.url.copy_with(path="/", query=None)).rstrip("/")
        return exceptions.ConnectError(
            f"{request.method} {request.url}: connection refused: is `gmmbo serve` running "
            f"at {where}?",
            request=request,
        )
    message = f"{request.method} {request.url}: {type(error).__name__}: {error}"
    cls: type[exceptions.TransportError]
    if isinstance(error, httpx.ConnectError | httpx.ConnectTimeout):
        cls = exceptions.ConnectError
    elif isinstance(error, httpx.TimeoutException):
        cls = exceptions.RequestTimeoutError
    elif isinstance(error, httpx.NetworkError | httpx.RemoteProtocolError):
        cls = exceptions.NetworkError
    else:
        cls = exceptions.TransportError
    return cls(message, request=request)

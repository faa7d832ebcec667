"""The errors of the gmmbo client SDK, one tree::

    GmmboClientError
    ├── APIError                  the service answered with an error body {error, detail, field}
    │   ├── NotFoundError         404  no such study or trial (or not yours)
    │   ├── ConflictError         409  contradicts the stored state (e.g. a finished trial)
    │   ├── InvalidInputError     422  a value is malformed; ``.field`` names it
    │   ├── PayloadTooLargeError  413  the request body is over the service's limit
    │   ├── UnauthorizedError     401  no API key, or one the service does not know
    │   ├── UnavailableError      503  the service cannot answer now; retried, ``.retry_after``
    │   └── ServerError           5xx  any other server failure (a bug of the service)
    ├── TransportError            no answer: the request failed below HTTP
    │   ├── ConnectError          could not connect; the request was not sent (retried,
    │   │                         but a refusal only once the service has answered)
    │   ├── RequestTimeoutError   no answer within the timeout (retried when safe)
    │   └── NetworkError          the connection broke, the server may have acted (retried
    │                             when safe)
    └── UnexpectedResponseError   a success whose body is not what the wire schema says

Every error carries the ``httpx.Request`` it came from (``.request``); API errors carry the
``httpx.Response`` too. httpx's own exceptions are mapped to the most specific one here with
``raise ... from exc``, so the original stays in ``__cause__``.

An ``APIError`` with a status this tree does not name (say 405) is raised as ``APIError``
itself. Arguments the client can check before sending (a malformed policy, a tell with
neither values nor ``failed``) raise ``pydantic.ValidationError`` (a ``ValueError``) and
nothing is sent. ``Study.load`` raises ``AmbiguousStudyNameError`` (a ``LookupError``, no
request of its own) when several studies have the name it was given.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import httpx

if TYPE_CHECKING:
    from gmmbo.client.schema import StudyPublic

__all__ = [
    "APIError",
    "AmbiguousStudyNameError",
    "ConflictError",
    "ConnectError",
    "GmmboClientError",
    "InvalidInputError",
    "NetworkError",
    "NotFoundError",
    "PayloadTooLargeError",
    "RequestTimeoutError",
    "ServerError",
    "TransportError",
    "UnauthorizedError",
    "UnavailableError",
    "UnexpectedResponseError",
]


class GmmboClientError(Exception):
    """Base of every error the SDK raises.

    Args:
        message: What went wrong.
        request: The request it happened on.
    """

    def __init__(self, message: str, *, request: httpx.Request) -> None:
        super().__init__(message)
        self.message = message
        self.request = request

    def __str__(self) -> str:
        return self.message


class APIError(GmmboClientError):
    """The service answered with an error status and (usually) an ``ErrorBody``.

    Attributes:
        status: The HTTP status code.
        code: The body's machine-readable ``error`` (e.g. ``"trial_finished"``).
        detail: The body's human-readable ``detail``.
        field: The input field the error is about, if any (e.g. ``"values.cost"``).
        request: The request.
        response: The response.
    """

    #: The status this class stands for (``None``: any).
    status_code: ClassVar[int | None] = None

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        field: str | None = None,
        *,
        request: httpx.Request,
        response: httpx.Response,
    ) -> None:
        message = f"{status} {code}: {detail}"
        if field is not None and field not in detail:
            message += f" (field: {field})"
        super().__init__(message, request=request)
        self.status = status
        self.code = code
        self.detail = detail
        self.field = field
        self.response = response

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(status={self.status}, code={self.code!r}, "
            f"detail={self.detail!r}, field={self.field!r})"
        )


class NotFoundError(APIError):
    """404: no such study or trial, or it belongs to another API key."""

    status_code = 404


class ConflictError(APIError):
    """409: the request contradicts the stored state. ``code`` tells the cases apart:
    ``"trial_finished"`` (a different tell on a finished trial), ``"trial_expired"`` (a tell
    or heartbeat on a trial whose lease ran out: it is failed), ``"too_many_pending"``,
    ``"no_model_yet"`` (fewer than 2 completed trials), ``"no_completed_trials"`` (``best``
    of a study with none yet)."""

    status_code = 409


class InvalidInputError(APIError):
    """422: a value is malformed or does not fit the study; ``field`` names it
    (e.g. ``"policy.means[1][2]"``, ``"values.cost"``). ``field == "Idempotency-Key"``: the
    key is malformed, or was sent before with a different request
    (``"idempotency_key_reused"``)."""

    status_code = 422


class PayloadTooLargeError(APIError):
    """413: the request body is over the service's ``max_body_bytes``."""

    status_code = 413


class UnauthorizedError(APIError):
    """401: no API key was sent, or the service does not know it (``GMMBO_API_KEY``)."""

    status_code = 401


class UnavailableError(APIError):
    """503: the service cannot answer now (database locked or unreachable, no GP fit
    converged, ``"study_busy"``: concurrent asks kept changing the study). Retried by the
    client where that is safe; raised once the attempts are used up.

    Attributes:
        retry_after: Seconds the service asked to wait (its ``Retry-After``), if it said.
    """

    status_code = 503

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        field: str | None = None,
        *,
        request: httpx.Request,
        response: httpx.Response,
    ) -> None:
        super().__init__(status, code, detail, field, request=request, response=response)
        self.retry_after = retry_after_seconds(response)


class ServerError(APIError):
    """Any other 5xx: the service failed (a 500 is a bug of the service, and logged there)."""


class TransportError(GmmboClientError):
    """No HTTP answer: the request failed below HTTP (the base of the transport errors; also
    raised as itself for problems such as an unsupported URL scheme or a proxy error)."""


class ConnectError(TransportError):
    """Could not connect (refused, unreachable, or timed out while connecting). The request
    was not sent, so every call retries it, except a refused connection to a service the
    client has never reached: nothing listens there, and the message asks whether
    ``gmmbo serve`` runs at that URL."""


class RequestTimeoutError(TransportError):
    """The service did not answer within the timeout. It may still have acted, so only
    idempotent calls retry it (see ``client.RetryPolicy``)."""


class NetworkError(TransportError):
    """The connection broke before the whole response arrived. The service may have acted,
    so only idempotent calls retry it."""


class UnexpectedResponseError(GmmboClientError):
    """A success status whose body does not parse as the wire schema says (a proxy in the
    way, or a service of another version).

    Attributes:
        response: The response.
    """

    def __init__(self, message: str, *, request: httpx.Request, response: httpx.Response):
        super().__init__(message, request=request)
        self.response = response


class AmbiguousStudyNameError(LookupError):
    """Several studies have the name given to ``Study.load`` (names are not unique unless
    every program creates with ``load_if_exists=True``).

    Attributes:
        name: The name.
        studies: The studies of that name, oldest first.
    """

    def __init__(self, name: str, studies: Sequence[StudyPublic]) -> None:
        ids = ", ".join(study.id for study in studies)
        super().__init__(
            f"{len(studies)} studies are called {name!r} ({ids}): load one by its id, or "
            "delete the others (`gmmbo studies delete ID`)"
        )
        self.name = name
        self.studies = list(studies)


#: The API error class of each status.
ERROR_OF_STATUS: dict[int, type[APIError]] = {
    cls.status_code: cls
    for cls in (
        NotFoundError,
        ConflictError,
        InvalidInputError,
        PayloadTooLargeError,
        UnauthorizedError,
        UnavailableError,
    )
    if cls.status_code is not None
}


def retry_after_seconds(response: httpx.Response) -> float | None:
    """The ``Retry-After`` header in seconds (``None`` when absent or not a number of
    seconds; the HTTP-date form is not used by the service)."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return None
    return seconds if seconds >= 0 else None

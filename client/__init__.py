"""The gmmbo SDK: the wire schema, the HTTP clients and ``Study``.

Public API::

    from gmmbo.client import Client, AsyncClient, Study, RetryPolicy
    from gmmbo.client import exceptions        # the error tree (gmmbo.client.exceptions)
    from gmmbo.client.schema import SpaceSpec, GMMPolicy, ...   # the wire models

This package needs pydantic, httpx and rich only (``pip install gmmbo``) and imports nothing
of ``gmmbo.service``, ``gmmbo.simulator`` or ``gmmbo.commands``: the ``gmmbo`` command and
the programs built on this SDK are ``gmmbo.commands``.
"""

from gmmbo.client import exceptions
from gmmbo.client._async import AsyncClient
from gmmbo.client._base import DEFAULT_TIMEOUT, RetryPolicy
from gmmbo.client.exceptions import (
    AmbiguousStudyNameError,
    APIError,
    ConflictError,
    ConnectError,
    GmmboClientError,
    InvalidInputError,
    NetworkError,
    NotFoundError,
    PayloadTooLargeError,
    RequestTimeoutError,
    ServerError,
    TransportError,
    UnauthorizedError,
    UnavailableError,
    UnexpectedResponseError,
)
from gmmbo.client.schema import (
    ConstraintSpec,
    GMMPolicy,
    ModelSummary,
    ObjectiveSpec,
    PredictResponse,
    SpaceSpec,
    StudyPublic,
    TrialPublic,
)
from gmmbo.client.study import Progress, Study
from gmmbo.client.sync import Client

__all__ = [
    "DEFAULT_TIMEOUT",
    "APIError",
    "AmbiguousStudyNameError",
    "AsyncClient",
    "Client",
    "ConflictError",
    "ConnectError",
    "ConstraintSpec",
    "GMMPolicy",
    "GmmboClientError",
    "InvalidInputError",
    "ModelSummary",
    "NetworkError",
    "NotFoundError",
    "ObjectiveSpec",
    "PayloadTooLargeError",
    "PredictResponse",
    "Progress",
    "RequestTimeoutError",
    "RetryPolicy",
    "ServerError",
    "SpaceSpec",
    "Study",
    "StudyPublic",
    "TransportError",
    "TrialPublic",
    "UnauthorizedError",
    "UnavailableError",
    "UnexpectedResponseError",
    "exceptions",
]

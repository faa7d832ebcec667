"""The gmmbo client: the wire schema, the SDK and the ``gmmbo`` command.

Public API::

    from client import Client, AsyncClient, Study, RetryPolicy
    from client import exceptions              # the error tree (client.exceptions)
    from client.schema import SpaceSpec, GMMPolicy, ...   # the wire models

This package needs pydantic, httpx and rich only (``pip install gmmbo``); torch, numpy and
pymunk are imported by the commands that need them, when they run.
"""

from client import exceptions
from client._async import AsyncClient
from client._base import DEFAULT_TIMEOUT, RetryPolicy
from client.exceptions import (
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
from client.schema import (
    GMMPolicy,
    ModelSummary,
    ObjectiveSpec,
    PredictResponse,
    SpaceSpec,
    StudyPublic,
    TrialPublic,
)
from client.study import Progress, Study
from client.sync import Client

__all__ = [
    "DEFAULT_TIMEOUT",
    "APIError",
    "AmbiguousStudyNameError",
    "AsyncClient",
    "Client",
    "ConflictError",
    "ConnectError",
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

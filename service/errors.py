"""The errors the gmmbo service raises, one tree for the whole service.

The tree::

    GmmboError                    code "gmmbo_error"
    ├── NotFoundError             code "not_found"          no such study or trial (for you)
    ├── ConflictError             code "conflict"           the request contradicts stored state
    ├── InvalidInputError         code "invalid_input"      a value is malformed; names its field
    ├── PayloadTooLargeError      code "payload_too_large"  the request body is over the limit
    ├── UnavailableError          code "unavailable"        the database cannot be reached now
    └── StaleStateError           code "stale_state"        internal: optimistic version mismatch

Every error carries a human-readable ``message`` and a machine-readable ``code``. The code
defaults to the class's and may be refined per instance (``ConflictError(...,
code="trial_finished")``) so that a client can tell cases apart without parsing messages.
One module of the HTTP layer maps these classes to status codes; nothing below it knows
about HTTP.

``StaleStateError`` never reaches a client: the study operations catch it, recompute their
suggestion against the new state and try again.
"""

from __future__ import annotations

from typing import ClassVar

__all__ = [
    "ConflictError",
    "GmmboError",
    "InvalidInputError",
    "NotFoundError",
    "PayloadTooLargeError",
    "StaleStateError",
    "UnavailableError",
]


class GmmboError(Exception):
    """Base of every error the service raises on purpose.

    Args:
        message: What went wrong, in words a user of the API understands.
        code: Machine-readable error type; defaults to the class's ``default_code``.
    """

    default_code: ClassVar[str] = "gmmbo_error"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.code = code if code is not None else self.default_code

    def __str__(self) -> str:
        return self.message

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.message!r}, code={self.code!r})"


class NotFoundError(GmmboError):
    """No study or trial with this id exists, or it belongs to another owner.

    Args:
        message: What was not found.
        resource: ``"study"`` or ``"trial"``.
        resource_id: The id that was looked up.
        code: Refines the default ``"not_found"``.
    """

    default_code: ClassVar[str] = "not_found"

    def __init__(
        self,
        message: str,
        *,
        resource: str | None = None,
        resource_id: str | None = None,
        code: str | None = None,
    ) -> None:
        super().__init__(message, code=code)
        self.resource = resource
        self.resource_id = resource_id


class ConflictError(GmmboError):
    """The request contradicts what is stored, e.g. a different result for a finished trial."""

    default_code: ClassVar[str] = "conflict"


class InvalidInputError(GmmboError):
    """A value the caller passed is malformed.

    Args:
        message: What is wrong with the value.
        field: Dotted path of the offending field (``"policy.covariances"``), if there is one.
        code: Refines the default ``"invalid_input"``.
    """

    default_code: ClassVar[str] = "invalid_input"

    def __init__(self, message: str, *, field: str | None = None, code: str | None = None) -> None:
        super().__init__(message, code=code)
        self.field = field


class PayloadTooLargeError(GmmboError):
    """The request body is larger than the service accepts (``Settings.max_body_bytes``)."""

    default_code: ClassVar[str] = "payload_too_large"


class UnavailableError(GmmboError):
    """The service cannot serve the request right now (database down or locked); retry later."""

    default_code: ClassVar[str] = "unavailable"


class StaleStateError(GmmboError):
    """The study changed since the caller read it (optimistic-concurrency version mismatch).

    Internal: raised by the storage when ``expected_version`` no longer matches, so that the
    caller recomputes against the new state.

    Args:
        message: Which study changed.
        expected_version: The version the caller read.
        current_version: The version stored now.
    """

    default_code: ClassVar[str] = "stale_state"

    def __init__(
        self,
        message: str,
        *,
        expected_version: int | None = None,
        current_version: int | None = None,
        code: str | None = None,
    ) -> None:
        super().__init__(message, code=code)
        self.expected_version = expected_version
        self.current_version = current_version

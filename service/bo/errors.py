"""Errors of the BO engine (``gmmbo.service.bo``).

::

    BOError
     ├── InvalidSpaceError      a space that cannot be built (bounds, layout)
     ├── InvalidPolicyError     a policy that does not belong to a space; names the field
     └── ModelFittingError      no marginal-likelihood fit succeeded

The engine is pure: it raises these and never knows about HTTP. The service maps them to
status codes in one place.
"""

from __future__ import annotations


class BOError(Exception):
    """Base of every error the BO engine raises."""

    code = "bo_error"

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidSpaceError(BOError, ValueError):
    code = "invalid_space"


class InvalidPolicyError(BOError, ValueError):
    """A policy outside the space: ``field`` names the offending part, e.g. ``means[2][1]``."""

    code = "invalid_policy"


class ModelFittingError(BOError, RuntimeError):
    code = "model_fitting_failed"

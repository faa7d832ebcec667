"""``gmmbo.service.errors``: one tree, a machine-readable code on every error."""

from __future__ import annotations

import pytest

import gmmbo.service.errors as errors_module
from gmmbo.service.errors import (
    ConflictError,
    GmmboError,
    InvalidInputError,
    NotFoundError,
    PayloadTooLargeError,
    StaleStateError,
    UnavailableError,
)

LEAVES = [
    (NotFoundError, "not_found"),
    (ConflictError, "conflict"),
    (InvalidInputError, "invalid_input"),
    (PayloadTooLargeError, "payload_too_large"),
    (UnavailableError, "unavailable"),
    (StaleStateError, "stale_state"),
]


@pytest.mark.parametrize(("error_class", "code"), LEAVES)
def test_every_error_is_a_gmmbo_error_with_its_code_and_message(
    error_class: type[GmmboError], code: str
) -> None:
    error = error_class("what went wrong")

    assert isinstance(error, GmmboError)
    assert (error.code, error.message, str(error)) == (code, "what went wrong", "what went wrong")
    assert error_class("x", code="refined").code == "refined"


def test_the_drawn_tree_names_every_error_and_its_code() -> None:
    docstring = errors_module.__doc__ or ""
    for error_class, code in [(GmmboError, "gmmbo_error"), *LEAVES]:
        assert f"{error_class.__name__} " in docstring
        assert f'code "{code}"' in docstring
    assert set(errors_module.__all__) == {"GmmboError", *(c.__name__ for c, _ in LEAVES)}


def test_errors_carry_their_details() -> None:
    assert InvalidInputError("bad", field="policy.weights").field == "policy.weights"
    assert InvalidInputError("bad").field is None
    missing = NotFoundError("gone", resource="trial", resource_id="abc")
    assert (missing.resource, missing.resource_id) == ("trial", "abc")
    stale = StaleStateError("changed", expected_version=3, current_version=5)
    assert (stale.expected_version, stale.current_version) == (3, 5)

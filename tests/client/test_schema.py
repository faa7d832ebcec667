"""The wire schema refuses malformed spaces and policies with a message naming the field."""

from __future__ import annotations

import inspect
import re
from collections.abc import Iterator
from typing import Any

import pytest
from pydantic import ValidationError

from gmmbo.client import schema
from gmmbo.client.schema import AskRequest, GMMPolicy, SpaceSpec, TellRequest, WireModel


def _policy(**overrides: object) -> dict[str, object]:
    body: dict[str, object] = {
        "weights": [0.5, 0.5],
        "means": [[0.0, 1.0], [1.0, 0.0]],
        "covariances": [[[1.0, 0.2], [0.2, 1.0]], [[0.5, 0.0], [0.0, 0.5]]],
    }
    body.update(overrides)
    return body


def test_valid_policy_parses() -> None:
    policy = GMMPolicy.model_validate(_policy())
    assert policy.n_components == 2
    assert policy.n_dims == 2


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"weights": [0.7, 0.7]}, "sum to 1"),
        ({"weights": [1.5, -0.5]}, "non-negative"),
        ({"means": [[0.0, 1.0]]}, "means: expected 2 components"),
        ({"means": [[0.0, 1.0], [1.0]]}, "means[1]"),
        (
            {"covariances": [[[1.0, 0.2], [0.3, 1.0]], [[0.5, 0.0], [0.0, 0.5]]]},
            "covariances[0]: not symmetric",
        ),
        (
            {"covariances": [[[1.0, 2.0], [2.0, 1.0]], [[0.5, 0.0], [0.0, 0.5]]]},
            "covariances[0]: not positive definite",
        ),
        ({"covariances": [[[1.0]], [[1.0]]]}, "covariances[0]: expected a 2 x 2"),
    ],
)
def test_malformed_policy_is_refused_naming_the_field(
    overrides: dict[str, object], needle: str
) -> None:
    with pytest.raises(ValidationError) as info:
        GMMPolicy.model_validate(_policy(**overrides))
    assert needle in str(info.value)


def test_nan_and_infinity_never_parse() -> None:
    for bad in ("NaN", "Infinity", "-Infinity", "1e309"):
        text = '{"weights": [1.0], "means": [[' + bad + ']], "covariances": [[[1.0]]]}'
        with pytest.raises(ValidationError):
            GMMPolicy.model_validate_json(text)


def test_space_layouts() -> None:
    shared = SpaceSpec(
        n_components=3, n_dims=2, mean_bounds=[[0.0, 1.0], [-1.0, 1.0]], std_bounds=[0.1, 0.5]
    )
    assert shared.mean_bounds_per_component() == [[[0, 1], [-1, 1]]] * 3
    assert shared.std_bounds_per_component() == [[[0.1, 0.5], [0.1, 0.5]]] * shared.n_components
    per_component = SpaceSpec(
        n_components=2,
        n_dims=1,
        mean_bounds=[[[0.0, 0.0]], [[1.0, 2.0]]],
        std_bounds=[[0.1, 0.2]],
    )
    assert per_component.mean_bounds_per_component() == [[[0, 0]], [[1, 2]]]


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"mean_bounds": [[0, 1]]}, "mean_bounds: expected 2"),
        ({"mean_bounds": [[1, 0], [0, 1]]}, "mean_bounds[0][0]: low 1.0 is greater"),
        ({"std_bounds": [0.0, 1.0]}, "std_bounds[0]: standard deviations must be positive"),
        ({"std_bounds": [[0.1, 1.0]] * 3}, "std_bounds: expected one"),
        ({"n_components": 0}, "n_components"),
    ],
)
def test_malformed_space_is_refused(body: dict[str, object], needle: str) -> None:
    spec: dict[str, object] = {
        "n_components": 2,
        "n_dims": 2,
        "mean_bounds": [[0, 1], [0, 1]],
        "std_bounds": [0.1, 0.5],
    }
    spec.update(body)
    with pytest.raises(ValidationError) as info:
        SpaceSpec.model_validate(spec)
    assert needle in str(info.value)


def test_tell_needs_values_unless_failed() -> None:
    with pytest.raises(ValidationError, match="values: required"):
        TellRequest(trial_id="t")
    assert TellRequest(trial_id="t", status="failed").values is None
    with pytest.raises(ValidationError, match="no values"):
        TellRequest(trial_id="t", status="failed", values={"cost": 1.0})


def _bare_ints(node: object, where: str) -> Iterator[str]:
    """Paths in a pydantic core schema to ``int`` validators not wrapped by ``WireInt``'s."""
    if isinstance(node, dict):
        function = node.get("function")
        wrapped = isinstance(function, dict) and function.get("function")
        if node.get("type") == "function-before" and wrapped is schema._integral_number:
            return  # WireInt: its int takes 5.0
        if node.get("type") == "int":
            yield where
        for key, value in node.items():
            yield from _bare_ints(value, f"{where}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _bare_ints(value, f"{where}[{i}]")


WIRE_MODELS = [
    model
    for _, model in inspect.getmembers(schema, inspect.isclass)
    if issubclass(model, WireModel) and model is not WireModel
]


@pytest.mark.parametrize("model", WIRE_MODELS, ids=lambda model: model.__name__)
def test_every_integer_field_is_a_wire_int(model: type[WireModel]) -> None:
    """One rule for every integer of the wire schema: ``5.0`` is 5 (as JSON Schema's
    ``integer`` says), ``5.5``, ``true`` and ``"5"`` are refused."""
    assert list(_bare_ints(model.__pydantic_core_schema__, model.__name__)) == []


def test_integers_take_integral_numbers_only() -> None:
    assert AskRequest.model_validate_json('{"count": 5.0}').count == 5
    assert type(AskRequest.model_validate_json('{"count": 5.0}').count) is int
    for bad in ("5.5", "true", '"5"', "1e300"):
        with pytest.raises(ValidationError, match="count"):
            AskRequest.model_validate_json(f'{{"count": {bad}}}')


def test_per_component_bounds_and_their_refusals_name_the_field() -> None:
    spec = SpaceSpec(
        n_components=2,
        n_dims=2,
        mean_bounds=[[0.0, 1.0], [0.0, 1.0]],
        std_bounds=[[[0.1, 0.2], [0.3, 0.4]], [[0.5, 0.6], [0.7, 0.8]]],
        covariance="full",
        weights="learned",
        weight_logit_bounds=[[-0.5, 1.0]],
        correlation_bounds=[[[-0.2, 0.1]], [[0.3, 0.6]]],
    )
    assert spec.std_bounds_per_component()[1] == [[0.5, 0.6], [0.7, 0.8]]
    assert spec.weight_logit_bounds_per_component() == [[-0.5, 1.0]]
    assert spec.correlation_bounds_per_component()[1] == [[0.3, 0.6]]
    body = spec.model_dump()
    cases: list[tuple[dict[str, Any], str]] = [
        ({"std_bounds": [[[0.1, 0.2], [0.3, 0.4]]]}, "std_bounds"),
        ({"std_bounds": [[[0.1, 0.2], [0.0, 0.4]]] * 2}, "std_bounds[0][1]"),
        ({"weight_logit_bounds": [[-0.5, 1.0]] * 2}, "weight_logit_bounds"),
        ({"weight_logit_bounds": [[-30.0, 1.0]]}, "weight_logit_bounds[0]"),
        ({"correlation_bounds": [[[-0.2, 0.1]], [[0.3, 1.0]]]}, "correlation_bounds[1][0]"),
        ({"correlation_bounds": [[[-0.2, 0.1]]]}, "correlation_bounds"),
    ]
    for update, field in cases:
        with pytest.raises(ValidationError, match=re.escape(field)):
            SpaceSpec.model_validate({**body, **update})

"""The wire schema refuses malformed spaces and policies with a message naming the field."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from gmmbo.client.schema import GMMPolicy, SpaceSpec, TellRequest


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
        n_components=3, n_dims=2, mean_bounds=[[0, 1], [-1, 1]], std_bounds=[0.1, 0.5]
    )
    assert shared.mean_bounds_per_component() == [[[0, 1], [-1, 1]]] * 3
    assert shared.std_bounds_per_dim() == [[0.1, 0.5], [0.1, 0.5]]
    per_component = SpaceSpec(
        n_components=2,
        n_dims=1,
        mean_bounds=[[[0, 0]], [[1, 2]]],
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

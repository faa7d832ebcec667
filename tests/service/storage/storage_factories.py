"""Builders of valid study specs and policies for the storage tests (and the worker
processes the concurrency test spawns)."""

from __future__ import annotations

from typing import Any

from gmmbo.client.schema import StudyCreate


def make_spec(name: str = "reach", **overrides: Any) -> StudyCreate:
    """A valid two-component, two-dimensional study spec."""
    body: dict[str, Any] = {
        "name": name,
        "space": {
            "n_components": 2,
            "n_dims": 2,
            "mean_bounds": [[0.0, 1.0], [-0.5, 0.5]],
            "std_bounds": [0.05, 0.3],
        },
        "objective": {"metric": "cost", "goal": "minimize"},
        "kernel": "gmm-ard",
        "n_initial": 4,
        "seed": 7,
    }
    body.update(overrides)
    return StudyCreate.model_validate(body)


def make_policy(shift: float = 0.0) -> dict[str, Any]:
    """A valid policy for ``make_spec()``'s space, as JSON; ``shift`` moves two means."""
    return {
        "weights": [0.25, 0.75],
        "means": [[0.1 + shift, -0.2], [0.3, 0.4 - shift]],
        "covariances": [[[0.01, 0.002], [0.002, 0.02]], [[0.04, 0.0], [0.0, 0.03]]],
    }

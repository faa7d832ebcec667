"""The initial design: a space's centre first (SpaceSpec.around), then the Sobol points."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.service.bo.space import PolicySpace
from gmmbo.service.bo.suggest import StudyData, suggest


def test_a_space_around_a_policy_starts_with_that_policy_then_its_sobol_design() -> None:
    centre = GMMPolicy(
        weights=[0.4, 0.6],
        means=[[0.0, 0.2], [1.0, -0.3]],
        covariances=[[[0.01, 0.0], [0.0, 0.04]], [[0.02, 0.0], [0.0, 0.01]]],
    )
    space = PolicySpace.from_spec(SpaceSpec.around(centre, fixed_mean_dims=[0]))
    empty = torch.empty(0, space.dim, dtype=torch.float64)
    data = StudyData(
        space=space,
        kernel="euclidean",
        goal="minimize",
        n_initial=4,
        seed=3,
        completed_x=empty,
        completed_y=torch.empty(0, dtype=torch.float64),
        pending_x=empty,
        n_trials=0,
    )

    first = suggest(data, count=3)

    assert first.source == "sobol"
    (policy,) = space.to_policies(first.x[:1])
    np.testing.assert_allclose(policy.means, centre.means, atol=1e-12)
    np.testing.assert_allclose(policy.weights, centre.weights, atol=1e-12)
    sobol = space.sobol(3, seed=3)
    torch.testing.assert_close(first.x[1:], sobol[1:])
    # Once a trial exists (asked or attached), the design goes on with Sobol point n_trials.
    later = suggest(dataclasses.replace(data, n_trials=1, pending_x=first.x[:1]), count=1)
    torch.testing.assert_close(later.x, space.sobol(2, seed=3)[1:])

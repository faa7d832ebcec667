"""The initial design: a space's centre first (SpaceSpec.around, else the middle of every
box; ``start_at_centre``), then the Sobol points."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.service.bo.space import PolicySpace
from gmmbo.service.bo.suggest import StudyData, suggest


def _empty_study(space: PolicySpace, seed: int = 5, **kw: object) -> StudyData:
    empty = torch.empty(0, space.dim, dtype=torch.float64)
    return StudyData(
        space=space,
        kernel="euclidean",
        goal="minimize",
        n_initial=4,
        seed=seed,
        completed_x=empty,
        completed_y=torch.empty(0, dtype=torch.float64),
        pending_x=empty,
        n_trials=0,
        **kw,  # type: ignore[arg-type]
    )


def test_a_space_around_a_policy_starts_with_that_policy_then_its_sobol_design() -> None:
    centre = GMMPolicy(
        weights=[0.4, 0.6],
        means=[[0.0, 0.2], [1.0, -0.3]],
        covariances=[[[0.01, 0.0], [0.0, 0.04]], [[0.02, 0.0], [0.0, 0.01]]],
    )
    space = PolicySpace.from_spec(SpaceSpec.around(centre, fixed_mean_dims=[0]))
    data = _empty_study(space, seed=3)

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


def _learned_full_space() -> PolicySpace:
    return PolicySpace.from_spec(
        SpaceSpec.model_validate(
            {
                "n_components": 3,
                "n_dims": 2,
                "mean_bounds": [[0.0, 2.0], [-1.0, 3.0]],
                "std_bounds": [[0.04, 1.0], [0.1, 0.4]],
                "covariance": "full",
                "weights": "learned",
            }
        )
    )


def test_a_space_without_a_centre_starts_at_the_middle_of_every_box() -> None:
    space = _learned_full_space()

    first = suggest(_empty_study(space), count=3)

    assert first.source == "sobol"
    (policy,) = space.to_policies(first.x[:1])
    np.testing.assert_allclose(policy.weights, [1 / 3] * 3, atol=1e-12)
    np.testing.assert_allclose(policy.means, [[1.0, 1.0]] * 3, atol=1e-12)
    covariance = np.asarray(policy.covariances)
    # Each std the geometric middle of its bounds, no correlation (the partials' middle).
    np.testing.assert_allclose(covariance[:, 0, 0], [0.04 * 1.0] * 3, rtol=1e-12)
    np.testing.assert_allclose(covariance[:, 1, 1], [0.1 * 0.4] * 3, rtol=1e-12)
    np.testing.assert_allclose(covariance[:, 0, 1], 0.0, atol=1e-12)
    # The rest of the design is the study's Sobol sequence, as without the centre.
    torch.testing.assert_close(first.x[1:], space.sobol(3, seed=5)[1:])


def test_start_at_centre_off_gives_the_sobol_design_alone_with_or_without_a_centre() -> None:
    plain = _learned_full_space()
    centre = GMMPolicy(
        weights=[0.5, 0.5],
        means=[[0.0, 0.2], [1.0, -0.3]],
        covariances=[[[0.01, 0.0], [0.0, 0.04]], [[0.02, 0.0], [0.0, 0.01]]],
    )
    around = PolicySpace.from_spec(SpaceSpec.around(centre, fixed_mean_dims=[0]))
    for space in (plain, around):
        first = suggest(_empty_study(space, start_at_centre=False), count=2)
        torch.testing.assert_close(first.x, space.sobol(2, seed=5))
        with_centre = suggest(_empty_study(space), count=2)
        assert not torch.equal(with_centre.x[0], first.x[0])

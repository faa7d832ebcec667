"""The divergence bound: suggestions within a PPK distance of the space's centre."""

from __future__ import annotations

import pytest
import torch

from gmmbo.client.schema import GMMPolicy, ObjectiveSpec, SpaceSpec, StudyCreate
from gmmbo.service.bo.batch import suggest_batch
from gmmbo.service.bo.divergence import distance_to_centre, within_bound
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import FAST_ACQUISITION, StudyData, suggest

CENTRE = GMMPolicy(
    weights=[0.5, 0.5],
    means=[[0.0, 0.2], [1.0, -0.3]],
    covariances=[[[0.01, 0.0], [0.0, 0.04]], [[0.02, 0.0], [0.0, 0.01]]],
)
SPEC = SpaceSpec.around(CENTRE, mean_radius=0.3, fixed_mean_dims=[0])
SPACE = PolicySpace.from_spec(SPEC)
BOUND = 0.5


def data(n_trials: int, x: torch.Tensor, y: torch.Tensor, bound: float | None) -> StudyData:
    return StudyData(
        space=SPACE,
        kernel="euclidean",
        goal="minimize",
        n_initial=6,
        seed=2,
        completed_x=x,
        completed_y=y,
        pending_x=torch.empty(0, SPACE.dim, dtype=DTYPE),
        n_trials=n_trials,
        divergence_bound=bound,
    )


def test_points_beyond_the_bound_are_pulled_along_the_line_to_the_centre() -> None:
    centre = SPACE.encode(CENTRE)
    x = SPACE.sobol(32, seed=0, skip=0)
    before = distance_to_centre(SPACE, x, centre)
    assert (before > BOUND).any() and (before <= BOUND).any()  # both kinds in the box
    pulled = within_bound(SPACE, x, centre, BOUND)
    after = distance_to_centre(SPACE, pulled, centre)
    assert bool((after <= BOUND + 1e-9).all())
    inside = before <= BOUND
    assert torch.equal(pulled[inside], x[inside])  # the ones within are left alone
    for i in torch.nonzero(~inside).flatten().tolist():
        step, full = pulled[i] - centre, x[i] - centre
        fraction = float(step.norm() / full.norm())
        assert 0.0 <= fraction < 1.0
        torch.testing.assert_close(step, fraction * full)  # on the line to the centre
        assert float(after[i]) > BOUND - 0.05  # as far as the bound lets it go, about


def test_every_suggestion_of_a_bounded_study_is_within_the_bound() -> None:
    empty = torch.empty(0, SPACE.dim, dtype=DTYPE)
    design = suggest(data(0, empty, torch.empty(0, dtype=DTYPE), BOUND), count=6)
    unbounded = suggest(data(0, empty, torch.empty(0, dtype=DTYPE), None), count=6)
    centre = SPACE.encode(CENTRE)
    assert bool((distance_to_centre(SPACE, design.x, centre) <= BOUND + 1e-9).all())
    assert bool((distance_to_centre(SPACE, unbounded.x, centre) > BOUND).any())
    # Then the GP, on a cost that is lowest far from the centre.
    y = -(design.x - centre).abs().sum(-1)
    gp = suggest(data(6, design.x, y, BOUND), settings=FAST_ACQUISITION)
    assert gp.source == "gp"
    assert float(distance_to_centre(SPACE, gp.x, centre).max()) <= BOUND + 1e-9
    # Several trials at once: one search, the others from its pool, each within the bound.
    batch = suggest_batch(data(6, design.x, y, BOUND), [1, 3], settings=FAST_ACQUISITION)
    x = torch.cat([s.x for s in batch])
    assert x.shape == (4, SPACE.dim) and [s.source for s in batch] == ["gp", "gp"]
    assert float(distance_to_centre(SPACE, x, centre).max()) <= BOUND + 1e-9


def test_a_bound_needs_a_centre_to_bound_the_distance_from() -> None:
    plain = SPEC.model_copy(update={"centre": None})
    with pytest.raises(
        ValueError, match=r"divergence_bound: bounds the distance from space\.centre"
    ):
        StudyCreate(
            name="s", space=plain, objective=ObjectiveSpec(metric="cost"), divergence_bound=1.0
        )
    StudyCreate(name="s", space=SPEC, objective=ObjectiveSpec(metric="cost"), divergence_bound=1.0)

"""The trust region (TuRBO-style): its length replayed from the trials, its box, and an
ask that stays inside it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gmmbo.client.schema import SpaceSpec, TrustRegionSpec
from gmmbo.service.bo.batch import suggest_batch
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import FAST_ACQUISITION, StudyData, suggest
from gmmbo.service.bo.trust_region import TrustRegion, trust_region

SPEC = TrustRegionSpec(success_tolerance=2, failure_tolerance=3)


def replay(values: list[float], spec: TrustRegionSpec = SPEC, n_initial: int = 2) -> TrustRegion:
    """The region after ``values`` (maximised), the points on a line through the cube."""
    n = len(values)
    x = torch.linspace(0.1, 0.9, n, dtype=DTYPE).unsqueeze(-1).repeat(1, 3)
    return trust_region(spec, x, torch.tensor(values, dtype=DTYPE), sign=1.0, n_initial=n_initial)


def test_the_box_doubles_after_successes_halves_after_failures_and_restarts() -> None:
    # Design 0, 1; then two improvements: the box doubles (0.8 -> 1.6, the maximum).
    grown = replay([0.0, 1.0, 2.0, 3.0])
    assert grown.length == pytest.approx(1.6) and grown.successes == 0
    # Then three failures in a row halve it; two more failures are counted, not acted on.
    shrunk = replay([0.0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert shrunk.length == pytest.approx(0.8) and shrunk.failures == 2
    assert shrunk.centre_index == 3  # the incumbent
    # A tiny improvement (below 1e-3 of the incumbent) is a failure, not a success.
    flat = replay([0.0, 1.0, 1.0000001, 1.0000002, 1.0000003])
    assert flat.length == pytest.approx(0.4) and flat.successes == 0
    # Halving below min_length restarts at initial_length.
    spec = TrustRegionSpec(failure_tolerance=1, min_length=0.3)
    collapsed = replay([1.0, 0.0, 0.0, 0.0], spec=spec, n_initial=1)
    # 0.8 -> 0.4 -> 0.2 (< 0.3: restart at 0.8) -> 0.4
    assert collapsed.restarts == 1 and collapsed.length == pytest.approx(0.4)
    assert collapsed.centre_index == 0


def test_the_box_is_centred_on_the_incumbent_clipped_and_stretched_by_lengthscales() -> None:
    x = torch.tensor([[0.5, 0.5], [0.95, 0.2]], dtype=DTYPE)
    y = torch.tensor([3.0, 1.0], dtype=DTYPE)
    # Minimised: the second point is the incumbent; its box is clipped at the cube's edge.
    region = trust_region(TrustRegionSpec(), x, y, sign=-1.0, n_initial=2)
    assert torch.equal(region.centre, x[1])
    torch.testing.assert_close(region.bounds[0], torch.tensor([0.55, 0.0], dtype=DTYPE))
    torch.testing.assert_close(region.bounds[1], torch.tensor([1.0, 0.6], dtype=DTYPE))
    stretched = trust_region(
        TrustRegionSpec(),
        x,
        y,
        sign=-1.0,
        n_initial=2,
        lengthscales=torch.tensor([4.0, 1.0], dtype=DTYPE),
    )
    # Half-widths 0.4 * (2, 1/2): the stretch has geometric mean 1, the long lengthscale wider.
    torch.testing.assert_close(stretched.bounds[0], torch.tensor([0.15, 0.0], dtype=DTYPE))
    torch.testing.assert_close(stretched.bounds[1], torch.tensor([1.0, 0.4], dtype=DTYPE))


def test_lengths_that_contradict_each_other_are_refused_naming_the_field() -> None:
    with pytest.raises(ValueError, match="min_length: must be below initial_length"):
        TrustRegionSpec(initial_length=0.1, min_length=0.2)
    with pytest.raises(ValueError, match="max_length: must be at least initial_length"):
        TrustRegionSpec(initial_length=0.9, max_length=0.5)


def test_a_gp_ask_with_a_trust_region_stays_inside_its_box() -> None:
    spec = SpaceSpec(
        n_components=2,
        n_dims=2,
        mean_bounds=[[-1.0, 1.0], [-1.0, 1.0]],
        std_bounds=[0.05, 0.5],
    )
    space = PolicySpace.from_spec(spec)
    generator = torch.Generator().manual_seed(0)
    x = torch.rand(12, space.dim, generator=generator, dtype=DTYPE)
    optimum = torch.full((space.dim,), 0.3, dtype=DTYPE)
    y = ((x - optimum) ** 2).sum(-1)
    region_spec = TrustRegionSpec(initial_length=0.2)
    data = StudyData(
        space=space,
        kernel="euclidean",
        goal="minimize",
        n_initial=12,
        seed=1,
        completed_x=x,
        completed_y=y,
        pending_x=torch.empty(0, space.dim, dtype=DTYPE),
        n_trials=12,
        trust_region=region_spec,
    )
    inside = suggest(data, settings=FAST_ACQUISITION)
    free = suggest(dataclasses.replace(data, trust_region=None), settings=FAST_ACQUISITION)
    assert inside.model is not None
    region = trust_region(
        region_spec,
        x,
        y,
        sign=-1.0,
        n_initial=12,
        lengthscales=torch.tensor(inside.model.hyperparameters()["lengthscales"], dtype=DTYPE),
    )
    assert torch.equal(region.centre, x[int(y.argmin())])
    assert bool(
        ((inside.x >= region.bounds[0] - 1e-9) & (inside.x <= region.bounds[1] + 1e-9)).all()
    )
    # The box is what keeps it there: without it the same ask goes elsewhere.
    assert not torch.allclose(inside.x, free.x, atol=1e-6)
    # Several trials at once (one search and its pool) stay in it too.
    batch = torch.cat([s.x for s in suggest_batch(data, [1, 2, 1], settings=FAST_ACQUISITION)])
    assert bool(((batch >= region.bounds[0] - 1e-9) & (batch <= region.bounds[1] + 1e-9)).all())

"""The one pick-freeze estimator: its designs and indices, and that both users call it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from gmmbo.service.bo import relevance
from gmmbo.service.bo.space import DTYPE
from gmmbo.simulator import pick_freeze, sensitivity
from gmmbo.simulator.pick_freeze import frozen_designs, jansen_indices
from tests.bo.conftest import make_space


def test_frozen_designs_take_each_groups_coordinates_from_b() -> None:
    a, b = np.zeros((5, 4)), np.ones((5, 4))
    designs = frozen_designs(a, b, [1, 0, 1, 3], n_groups=4)
    assert designs.shape == (4, 5, 4)
    # Coordinates 0 and 2 are group 1's, coordinate 1 group 0's; group 2 owns none.
    expected = [[0, 1, 0, 0], [1, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]]
    np.testing.assert_array_equal(designs[:, 0], expected)
    with pytest.raises(ValueError, match="one group per coordinate"):
        frozen_designs(a, b, [0, 1], n_groups=2)


def test_jansen_indices_of_an_additive_model_are_its_variance_shares() -> None:
    # f = u0 + 2 u1: variances 1/12 and 4/12, so total = first = (0.2, 0.8, 0).
    rng = np.random.default_rng(0)
    a, b = rng.random((20_000, 3)), rng.random((20_000, 3))
    designs = frozen_designs(a, b, [0, 1, 2], n_groups=3)

    def f(u: np.ndarray) -> np.ndarray:
        return u[..., 0] + 2 * u[..., 1]

    total, first = jansen_indices(f(a), f(b), f(designs))
    np.testing.assert_allclose(total, [0.2, 0.8, 0.0], atol=0.02)
    np.testing.assert_allclose(first, [0.2, 0.8, 0.0], atol=0.03)
    assert total[2] == 0.0  # exactly: AB_2 differs from A only where f does not look


def test_an_output_without_variance_has_no_indices() -> None:
    total, first = jansen_indices(np.ones(8), np.ones(8), np.ones((2, 8)))
    assert np.isnan(total).all() and np.isnan(first).all()


def test_the_simulator_and_the_service_use_this_estimator() -> None:
    assert sensitivity.jansen_indices is pick_freeze.jansen_indices
    assert sensitivity.frozen_designs is pick_freeze.frozen_designs
    assert relevance.jansen_indices is pick_freeze.jansen_indices
    assert relevance.frozen_designs is pick_freeze.frozen_designs


def test_both_sides_agree_on_the_same_function() -> None:
    """The service's relevance (Sobol design, torch function) and the simulator's rollout
    sensitivity (random design, one point at a time) estimate the same total effects."""
    space = make_space(n_components=3, n_dims=2, covariance="full", weights="learned")
    owners = space.coordinate_components()
    scale = torch.tensor([1.0, 3.0, 0.0], dtype=DTYPE)[owners]  # component 1 matters most

    def f(u: torch.Tensor) -> torch.Tensor:
        return (scale * torch.sin(3 * u)).sum(-1)

    service = relevance.total_effect_indices(f, space, n_samples=4096).numpy()
    groups = [np.flatnonzero(owners.numpy() == k) for k in range(3)]
    simulator = sensitivity.pick_freeze(
        lambda u: f(torch.from_numpy(u)).numpy(),
        space.dim,
        groups,
        4096,
        np.random.default_rng(1),
        n_bootstrap=2,
    ).total
    np.testing.assert_allclose(service, simulator, atol=0.03)
    assert service[2] == simulator[2] == 0.0
    assert service[1] > 0.8


def test_the_estimator_imports_without_pymunk() -> None:
    # The service imports it, and the service's extra does not install pymunk.
    code = "import sys, gmmbo.simulator.pick_freeze; print('pymunk' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"

"""A fitted GP tells which mixture component the objective depends on."""

from __future__ import annotations

import pytest
import torch

from gmmbo.service.bo.model import KERNEL_NAMES, fit_model
from gmmbo.service.bo.relevance import (
    component_relevance,
    normalise_relevance,
    total_effect_indices,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace
from tests.bo.conftest import make_space


def test_total_effects_of_a_function_of_one_component_are_all_on_it() -> None:
    space = make_space(n_components=4, n_dims=2, covariance="full", weights="learned")
    owners = space.coordinate_components()
    columns = (owners == 2).nonzero().squeeze(-1)

    def f(u: torch.Tensor) -> torch.Tensor:
        return torch.sin(4 * u[:, columns]).sum(-1)

    indices = total_effect_indices(f, space, n_samples=128)
    assert indices[2] == pytest.approx(1.0, abs=0.15)
    assert torch.equal(indices[[0, 1, 3]], torch.zeros(3, dtype=DTYPE))


def test_a_flat_function_gets_uniform_relevance() -> None:
    space = make_space(n_components=3)
    indices = total_effect_indices(lambda u: torch.ones(u.shape[0], dtype=DTYPE), space)
    assert torch.allclose(normalise_relevance(indices), torch.full((3,), 1 / 3, dtype=DTYPE))


def _objective_of_one_component(space: PolicySpace, x: torch.Tensor, j: int) -> torch.Tensor:
    means = space.decode(x).means[:, j]  # n x D
    return (torch.sin(3.0 * means[:, 0]) + means[:, 1] ** 2).unsqueeze(-1)


@pytest.mark.parametrize(
    ("std_bounds", "component"),
    [
        ([0.1, 0.4], 1),  # narrow: the kernel is saturated at ℓ = 1
        ([0.1, 0.4], 3),
        ([0.5, 1.5], 0),  # broad
        ([0.5, 1.5], 2),
    ],
)
def test_gmm_ard_identifies_the_component_the_objective_depends_on(
    std_bounds: list[float], component: int
) -> None:
    space = make_space(
        n_components=4, n_dims=2, covariance="diagonal", weights="equal", std_bounds=std_bounds
    )
    x = space.sample(40, seed=component)
    y = _objective_of_one_component(space, x, component)
    fitted = fit_model(space, "gmm-ard", x, y, n_restarts=2, seed=0)
    relevance = component_relevance(fitted.predict_mean, space)
    assert relevance.sum().item() == pytest.approx(1.0)
    assert int(relevance.argmax()) == component, relevance
    lengthscales = fitted.hyperparameters()["component_lengthscales"]
    assert lengthscales is not None and len(lengthscales) == 4


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_every_kernel_reports_relevance_summing_to_one(kernel: str) -> None:
    if kernel == "trajectory":
        # The trajectory kernel sees a component through the part of the motion it owns:
        # time-indexed components, an objective of the last one's position.
        space = make_space(
            n_components=3,
            n_dims=3,
            covariance="diagonal",
            weights="equal",
            time_indexed=True,
            std_bounds=[0.05, 0.2],
        )
        x = space.sample(25, seed=1)
        means = space.decode(x).means[:, 2]
        y = (torch.sin(3.0 * means[:, 1]) + means[:, 2] ** 2).unsqueeze(-1)
    else:
        space = make_space(n_components=3, n_dims=2, covariance="diagonal", weights="equal")
        x = space.sample(25, seed=1)
        y = _objective_of_one_component(space, x, 2)
    fitted = fit_model(space, kernel, x, y, n_restarts=1)  # type: ignore[arg-type]
    relevance = component_relevance(fitted.predict_mean, space, n_samples=128)
    assert relevance.shape == (3,)
    assert relevance.sum().item() == pytest.approx(1.0)
    assert int(relevance.argmax()) == 2
    mean, std = fitted.predict(x[:5])
    # The posterior interpolates the (noise-free) data it was fitted on.
    assert torch.allclose(mean, y[:5].squeeze(-1), atol=0.2 * float(y.std()))
    assert (std >= 0).all()
    assert torch.allclose(fitted.predict_mean(x[:5]), mean)

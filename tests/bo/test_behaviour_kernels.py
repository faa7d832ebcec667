"""The ``trajectory`` and ``ppk-smooth`` kernels: what they compare, PSD, gradients, limits."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gmmbo.client.schema import GMMPolicy, GMRSpec, SpaceSpec
from gmmbo.service.bo.gmr import GMRExecution, conditional_mean, conditional_moments
from gmmbo.service.bo.kernels.ppk import squared_ppk_distance
from gmmbo.service.bo.kernels.ppk_math import (
    expand_pairs,
    side_points,
    smoothed_log_inner_side,
    smoothed_side,
)
from gmmbo.service.bo.kernels.ppk_smooth import SmoothedProbabilityProductKernel
from gmmbo.service.bo.kernels.trajectory import TrajectoryKernel
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.simulator.gmr import condition
from tests.bo.conftest import SPACE_VARIANTS, make_space


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_torch_gmr_equals_the_simulators_gmr(variant: dict) -> None:
    space = make_space(**variant)
    assert space.gmr is not None
    execution = GMRExecution.from_spec(space.gmr, space.n_dims)
    u = space.sample(5, seed=3)
    reference = conditional_mean(space.decode(u), execution)  # 5 x P x O
    for i, policy in enumerate(space.to_policies(u)):
        expected = condition(
            policy.weights,
            policy.means,
            policy.covariances,
            list(execution.inputs),
            execution.points.numpy(),
        ).mean()
        np.testing.assert_allclose(reference[i].numpy(), expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_torch_gmr_standard_deviation_equals_the_simulators(variant: dict) -> None:
    space = make_space(**variant)
    assert space.gmr is not None
    execution = GMRExecution.from_spec(space.gmr, space.n_dims)
    u = space.sample(4, seed=8)
    mean, std = conditional_moments(space.decode(u), execution)
    assert std is not None
    for i, policy in enumerate(space.to_policies(u)):
        mixture = condition(
            policy.weights,
            policy.means,
            policy.covariances,
            list(execution.inputs),
            execution.points.numpy(),
        )
        expected = np.sqrt(np.einsum("noo->no", mixture.covariance()))
        np.testing.assert_allclose(std[i].numpy(), expected, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(mean[i].numpy(), mixture.mean(), rtol=1e-9, atol=1e-12)


def test_a_sampled_reference_makes_the_stds_matter() -> None:
    """With ``reference: "sampled"`` the conditional spread is a feature: redrawing the x/y
    stds of a diagonal GMM now changes the kernel, and each std channel has lengthscales."""
    base = {
        "n_components": 2,
        "n_dims": 2,
        "mean_bounds": [[0.0, 1.0], [-1.0, 1.0]],
        "std_bounds": [[0.1, 0.3], [0.05, 0.5]],
    }
    grid = {"low": 0.0, "high": 1.0, "n": 11}
    follows_mean = PolicySpace.from_spec(
        SpaceSpec(**base, gmr={"inputs": [0], "grid": grid})  # type: ignore[arg-type]
    )
    sampled = PolicySpace.from_spec(
        SpaceSpec(**base, gmr={"inputs": [0], "grid": grid, "reference": "sampled"})  # type: ignore[arg-type]
    )
    cov = [[[0.04, 0.0], [0.0, 0.01]], [[0.04, 0.0], [0.0, 0.01]]]
    wide = [[[0.04, 0.0], [0.0, 0.2]], [[0.04, 0.0], [0.0, 0.1]]]
    means = [[0.2, -0.5], [0.8, 0.5]]
    theta = GMMPolicy(weights=[0.5, 0.5], means=means, covariances=cov)
    wider = GMMPolicy(weights=[0.5, 0.5], means=means, covariances=wide)
    for space, same in ((follows_mean, True), (sampled, False)):
        kernel = TrajectoryKernel(space)
        kernel.lengthscale = 1.0
        value = _gram(kernel, space.encode([theta, wider]))[0, 1].item()
        assert (value == pytest.approx(1.0, abs=1e-9)) is same, (space.gmr, value)
    assert TrajectoryKernel(sampled).lengthscale.shape == (1, 2 * 4)


def _gram(kernel: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return kernel(x, x).to_dense()


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_trajectory_gram_is_positive_semidefinite_with_unit_diagonal(variant: dict) -> None:
    space = make_space(**variant)
    kernel = TrajectoryKernel(space)
    x = space.sample(40, seed=1)
    for lengthscale in (0.05, 1.0, 30.0):
        kernel.lengthscale = lengthscale
        gram = _gram(kernel, x)
        assert torch.allclose(gram.diagonal(), torch.ones(40, dtype=DTYPE))
        assert torch.linalg.eigvalsh(gram).min() > -1e-9


def test_trajectory_kernel_correlates_policies_with_the_same_reference_fully() -> None:
    """Swapped components and the (unused) x/y stds of a diagonal GMM do not change the
    reference, so the kernel cannot tell those policies apart; a moved mean can."""
    spec = SpaceSpec(
        n_components=2,
        n_dims=2,
        mean_bounds=[[0.0, 1.0], [-1.0, 1.0]],
        std_bounds=[[0.1, 0.3], [0.05, 0.5]],
        gmr=GMRSpec.model_validate({"inputs": [0], "grid": {"low": 0.0, "high": 1.0, "n": 11}}),
    )
    space = PolicySpace.from_spec(spec)
    cov = [[[0.04, 0.0], [0.0, 0.01]], [[0.04, 0.0], [0.0, 0.01]]]
    theta = GMMPolicy(weights=[0.5, 0.5], means=[[0.2, -0.5], [0.8, 0.5]], covariances=cov)
    swapped = GMMPolicy(weights=[0.5, 0.5], means=[[0.8, 0.5], [0.2, -0.5]], covariances=cov)
    wider = GMMPolicy(
        weights=[0.5, 0.5],
        means=[[0.2, -0.5], [0.8, 0.5]],
        covariances=[[[0.04, 0.0], [0.0, 0.2]], [[0.04, 0.0], [0.0, 0.1]]],
    )
    moved = GMMPolicy(weights=[0.5, 0.5], means=[[0.2, -0.5], [0.8, 0.9]], covariances=cov)
    u = space.encode([theta, swapped, wider, moved])
    kernel = TrajectoryKernel(space)
    kernel.lengthscale = 1.0
    gram = _gram(kernel, u)
    assert gram[0, 1].item() == pytest.approx(1.0, abs=1e-9)
    assert gram[0, 2].item() == pytest.approx(1.0, abs=1e-9)
    assert gram[0, 3].item() < 0.99


def test_trajectory_kernel_has_one_lengthscale_per_window_and_output() -> None:
    space = make_space(n_components=4, n_dims=3, time_indexed=True)
    assert space.gmr is not None
    kernel = TrajectoryKernel(space)
    assert kernel.lengthscale.shape == (1, space.gmr.n_windows * 2)


def test_trajectory_kernel_is_differentiable_in_the_inputs() -> None:
    space = make_space(n_components=2, n_dims=3, covariance="full", weights="learned")
    kernel = TrajectoryKernel(space)
    train = space.sample(4, seed=0)
    x = space.sample(2, seed=5).requires_grad_(True)

    def covariance(x: torch.Tensor) -> torch.Tensor:
        return kernel(x, train).to_dense()

    assert torch.autograd.gradcheck(covariance, (x,), eps=1e-6, atol=1e-5)


def test_trajectory_kernel_refuses_a_space_without_gmr() -> None:
    from gmmbo.service.bo.errors import InvalidSpaceError

    with pytest.raises(InvalidSpaceError, match="GMR"):
        TrajectoryKernel(make_space(gmr=False))


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_smoothed_ppk_tends_to_the_plain_normalised_distance(variant: dict) -> None:
    space = make_space(**variant)
    kernel = SmoothedProbabilityProductKernel(space)
    kernel._set_bandwidth(kernel.raw_bandwidth_constraint.lower_bound)  # b_ref / 100
    a, b = space.sample(6, seed=0), space.sample(5, seed=1)
    with torch.no_grad():
        smooth = kernel.squared_distance(a, b)
    plain = squared_ppk_distance(space, a, b)
    # The bandwidth's floor is b_ref / 100, not 0: close to eq. 2, not equal to it.
    assert torch.allclose(smooth, plain, rtol=0.05, atol=1e-3 * float(plain.max()))


@settings(max_examples=25, deadline=None)
@given(
    bandwidth=st.floats(min_value=0.02, max_value=50.0),
    lengthscale=st.floats(min_value=0.01, max_value=100.0),
    variant=st.sampled_from(SPACE_VARIANTS),
)
def test_smoothed_ppk_gram_is_positive_semidefinite(
    bandwidth: float, lengthscale: float, variant: dict
) -> None:
    space = make_space(**variant)
    kernel = SmoothedProbabilityProductKernel(space)
    low = kernel.raw_bandwidth_constraint.lower_bound
    high = kernel.raw_bandwidth_constraint.upper_bound
    kernel._set_bandwidth(torch.minimum(torch.maximum(bandwidth * low * 100, low), high))
    kernel.lengthscale = lengthscale
    gram = _gram(kernel, space.sample(30, seed=2))
    assert torch.allclose(gram.diagonal(), torch.ones(30, dtype=DTYPE))
    assert torch.linalg.eigvalsh(gram).min() > -1e-9


def test_smoothing_makes_the_stds_matter_less() -> None:
    """Redrawing only the stds moves d² a lot under eq. 2 and little with a wide bandwidth."""
    space = make_space(n_components=3, n_dims=2, covariance="diagonal", weights="equal")
    u = space.sample(20, seed=4)
    redrawn = u.clone()
    std_columns = [i for i, name in enumerate(space.coordinate_names()) if "std" in name]
    assert std_columns
    redrawn[:, std_columns] = space.sample(20, seed=9)[:, std_columns]
    kernel = SmoothedProbabilityProductKernel(space)

    def share(bandwidth_factor: float) -> float:
        kernel._set_bandwidth(kernel.raw_bandwidth_constraint.lower_bound * bandwidth_factor)
        with torch.no_grad():
            by_stds = kernel.squared_distance(u, redrawn, diag=True).mean()
            typical = kernel.squared_distance(u, u.roll(1, 0), diag=True).mean()
        return float(by_stds / typical)

    assert share(1000.0) < 0.5 * share(1.0)


def test_smoothed_ppk_is_invariant_to_swapping_components() -> None:
    spec = SpaceSpec(n_components=2, n_dims=1, mean_bounds=[[-2.0, 2.0]], std_bounds=[0.5, 0.5])
    space = PolicySpace.from_spec(spec)
    theta = GMMPolicy(weights=[0.5, 0.5], means=[[-1.0], [1.0]], covariances=[[[0.25]], [[0.25]]])
    swapped = GMMPolicy(weights=[0.5, 0.5], means=[[1.0], [-1.0]], covariances=[[[0.25]], [[0.25]]])
    u = space.encode([theta, swapped])
    with torch.no_grad():
        d2 = SmoothedProbabilityProductKernel(space).squared_distance(u[:1], u[1:])
    assert d2.abs().item() < 1e-12


def test_smoothed_ppk_is_differentiable_in_inputs_and_bandwidth() -> None:
    space = make_space(n_components=2, n_dims=3, covariance="full", weights="learned")
    kernel = SmoothedProbabilityProductKernel(space)
    train = space.sample(3, seed=0)
    x = space.sample(2, seed=5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: kernel(x, train).to_dense(), (x,), atol=1e-5)
    kernel(train, train).to_dense().sum().backward()
    assert kernel.raw_bandwidth.grad is not None
    assert torch.isfinite(kernel.raw_bandwidth.grad).all()


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_smoothed_ppk_gram_from_half_the_pairs_equals_the_full_computation(variant: dict) -> None:
    space = make_space(**variant)
    kernel = SmoothedProbabilityProductKernel(space)
    x = space.sample(9, seed=6)
    with torch.no_grad():
        half = kernel.squared_distance(x, x)  # the same tensor: the upper-triangle path
        full = kernel.squared_distance(x, x.clone())
    assert torch.allclose(half, full, rtol=1e-9, atol=1e-12)
    assert torch.equal(half, half.T) and (half.diagonal() == 0).all()


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_smoothed_inner_product_equals_the_explicit_gaussian_sum(variant: dict) -> None:
    """``⟨a, b⟩_Λ`` (the acquisition path: one solve of the means' difference) against
    ``Σ_k Σ_k' π_k π'_k' N(μ_k | μ'_k', Σ_k + Σ'_k' + Λ)`` from torch's own densities."""
    space = make_space(**variant)
    u = space.sample(5, seed=8)
    smoothing = torch.linspace(0.05, 0.3, space.n_dims, dtype=DTYPE) ** 2
    a, b = space.decode(u[:2]), space.decode(u[2:])
    log_inner = smoothed_log_inner_side(
        expand_pairs(a, -1), side_points(smoothed_side(b, smoothing), -2)
    )
    cov_a, cov_b = a.covariances, b.covariances
    for i in range(2):
        for j in range(3):
            terms = [
                a.log_weights[i, k]
                + b.log_weights[j, l]
                + torch.distributions.MultivariateNormal(
                    b.means[j, l], cov_a[i, k] + cov_b[j, l] + torch.diag(smoothing)
                ).log_prob(a.means[i, k])
                for k in range(space.n_components)
                for l in range(space.n_components)
            ]
            expected = torch.logsumexp(torch.stack(terms), dim=0)
            assert torch.allclose(log_inner[i, j], expected, rtol=0.0, atol=1e-10)

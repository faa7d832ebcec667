"""The probability product kernels: closed form, invariance, positive definiteness, gradients."""

from __future__ import annotations

import pytest
import torch
from gpytorch.kernels import ScaleKernel

from benchmarks.divergence import (
    DIVERGENCES,
    divergence_gram,
    divergence_matrix,
    gmm_log_density,
    sample_gmm,
)
from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.service.bo.kernels.ppk import ProbabilityProductKernel
from gmmbo.service.bo.kernels.ppk_math import (
    log_inner_product,
    reference_log_norm,
    squared_ppk_distance,
)
from gmmbo.service.bo.model import make_kernel
from gmmbo.service.bo.space import DTYPE, GMMTensors, PolicySpace
from tests.bo.conftest import make_space

LENGTHSCALES = torch.logspace(-2, 2, 13, dtype=DTYPE).tolist()


@pytest.mark.parametrize("n_dims", [1, 2, 3])
def test_closed_form_inner_product_matches_monte_carlo(n_dims: int) -> None:
    space = make_space(n_components=3, n_dims=n_dims, std_bounds=[0.3, 1.0])
    gmms = space.decode(space.sample(4, seed=n_dims))
    closed = log_inner_product(
        GMMTensors(gmms.log_weights[:2], gmms.means[:2], gmms.stds[:2], gmms.corr_cholesky[:2]),  # type: ignore[index]
        GMMTensors(gmms.log_weights[2:], gmms.means[2:], gmms.stds[2:], gmms.corr_cholesky[2:]),  # type: ignore[index]
    ).exp()
    # ∫ p q dx = E_{x ~ p}[q(x)]
    generator = torch.Generator().manual_seed(0)
    p = GMMTensors(gmms.log_weights[:2], gmms.means[:2], gmms.stds[:2], gmms.corr_cholesky[:2])  # type: ignore[index]
    x = sample_gmm(p, 400_000, generator)  # 2 x S x D
    q = GMMTensors(gmms.log_weights[2:], gmms.means[2:], gmms.stds[2:], gmms.corr_cholesky[2:])  # type: ignore[index]
    q_at_x = gmm_log_density(q, x).exp()  # 2 x S x 2
    estimate = torch.stack([q_at_x[0, :, 0].mean(), q_at_x[1, :, 1].mean()])
    assert torch.allclose(closed, estimate, rtol=0.02), (closed, estimate)


def _one_dim_space() -> PolicySpace:
    spec = SpaceSpec(n_components=2, n_dims=1, mean_bounds=[[-2.0, 2.0]], std_bounds=[0.5, 0.5])
    return PolicySpace.from_spec(spec)


def test_swapped_components_are_the_same_policy() -> None:
    """The paper's Fig. 1: two 1-D GMMs with swapped means."""
    space = _one_dim_space()
    theta = GMMPolicy(weights=[0.5, 0.5], means=[[-1.0], [1.0]], covariances=[[[0.25]], [[0.25]]])
    swapped = GMMPolicy(weights=[0.5, 0.5], means=[[1.0], [-1.0]], covariances=[[[0.25]], [[0.25]]])
    u = space.encode([theta, swapped])
    assert torch.linalg.vector_norm(u[0] - u[1]) > 0.5  # Euclidean: far apart
    assert squared_ppk_distance(space, u[:1], u[1:]).item() == 0.0
    kernel = ScaleKernel(ProbabilityProductKernel(space)).to(DTYPE)
    kernel.outputscale = 2.5
    assert kernel(u[:1], u[1:]).to_dense().item() == pytest.approx(2.5, rel=1e-12)
    euclidean = make_kernel(space, "euclidean")
    assert euclidean(u[:1], u[1:]).to_dense().item() < 0.99 * euclidean.outputscale.item()


def test_the_distance_is_exactly_zero_on_the_diagonal_and_nonnegative() -> None:
    space = make_space()
    x = space.sample(30, seed=2)
    d2 = squared_ppk_distance(space, x, x)
    assert torch.equal(torch.diagonal(d2), torch.zeros(30, dtype=DTYPE))
    assert (d2 >= 0).all()
    assert torch.allclose(d2, d2.T, rtol=1e-10, atol=1e-12)


def test_the_normalisation_makes_a_reference_component_unit_norm() -> None:
    spec = SpaceSpec(
        n_components=1, n_dims=3, mean_bounds=[[0.0, 1.0]] * 3, std_bounds=[0.04, 0.25]
    )
    space = PolicySpace.from_spec(spec)
    # σ = √(0.04 · 0.25) = 0.1, the reference width, in every dimension
    policy = GMMPolicy(
        weights=[1.0], means=[[0.5] * 3], covariances=[[[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]]
    )
    gmm = space.decode(space.encode([policy]))
    log_norm = log_inner_product(gmm, gmm) - reference_log_norm(space)
    assert log_norm.item() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("ard", [False, True])
def test_gram_matrices_stay_positive_semidefinite_for_every_lengthscale(ard: bool) -> None:
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    x = space.sample(20, seed=3)
    kernel = ProbabilityProductKernel(space, ard=ard).to(DTYPE)
    generator = torch.Generator().manual_seed(0)
    smallest = []
    for lengthscale in LENGTHSCALES:
        kernel.lengthscale = lengthscale
        if ard:  # component lengthscales across their whole range too
            low, high = (
                kernel.raw_component_lengthscale_constraint.lower_bound,
                kernel.raw_component_lengthscale_constraint.upper_bound,
            )
            u = torch.rand(space.n_components, dtype=DTYPE, generator=generator)
            kernel.component_lengthscale = low * (high / low) ** u
        with torch.no_grad():
            gram = kernel(x).to_dense()
        smallest.append(torch.linalg.eigvalsh(gram).min().item())
    assert min(smallest) >= -1e-9, smallest


def test_kl_based_gram_matrices_go_negative() -> None:
    """The contrast the paper draws (Fig. 2): RBFs on KL approximations are not PD."""
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    gmms = space.decode(space.sample(20, seed=3))
    for name in DIVERGENCES:
        divergence = divergence_matrix(name, gmms, n_samples=300)
        smallest = min(
            torch.linalg.eigvalsh(divergence_gram(divergence, ls)).min().item()
            for ls in LENGTHSCALES
        )
        assert smallest < -1e-3, (name, smallest)


def test_diag_mode_matches_the_full_matrix_and_batches_broadcast() -> None:
    space = make_space(time_indexed=True, n_components=4)
    kernel = ProbabilityProductKernel(space, ard=True).to(DTYPE)
    kernel.component_lengthscale = torch.tensor([0.5, 1.0, 2.0, 4.0], dtype=DTYPE)
    x1 = space.sample(6, seed=4)
    x2 = space.sample(6, seed=5)
    full = kernel(x1, x2).to_dense()
    diag = kernel(x1, x2, diag=True)
    assert torch.allclose(diag, torch.diagonal(full))
    batched = kernel(x1.reshape(2, 3, -1), x2[:4]).to_dense()
    assert batched.shape == (2, 3, 4)
    assert torch.allclose(batched.reshape(6, 4), full[:, :4])


def test_ard_with_unit_lengthscales_is_the_plain_kernel() -> None:
    space = make_space()
    x = space.sample(8, seed=6)
    plain = ProbabilityProductKernel(space).to(DTYPE)
    ard = ProbabilityProductKernel(space, ard=True).to(DTYPE)
    ard.component_lengthscale = 1.0
    assert torch.allclose(plain(x).to_dense(), ard(x).to_dense(), rtol=1e-12)


def test_gradients_wrt_inputs_match_finite_differences() -> None:
    space = make_space(n_components=2, n_dims=2, covariance="full", weights="learned")
    kernel = ProbabilityProductKernel(space, ard=True).to(DTYPE)
    train = space.sample(4, seed=7)
    x = (space.sample(3, seed=8) * 0.8 + 0.1).requires_grad_(True)

    def f(inputs: torch.Tensor) -> torch.Tensor:
        return kernel(inputs, train).to_dense()

    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-6)


def test_gradients_wrt_hyperparameters_match_finite_differences() -> None:
    space = make_space(n_components=3, n_dims=2, covariance="diagonal", weights="learned")
    x = space.sample(5, seed=9)
    kernel = ProbabilityProductKernel(space, ard=True).to(DTYPE)

    def f(raw_lengthscale: torch.Tensor, raw_component: torch.Tensor) -> torch.Tensor:
        params = {"raw_lengthscale": raw_lengthscale, "raw_component_lengthscale": raw_component}
        return torch.func.functional_call(kernel, params, (x,)).to_dense()

    raw_ls = torch.full((1, 1), 0.3, dtype=DTYPE, requires_grad=True)
    raw_comp = torch.tensor([-0.5, 0.0, 0.7], dtype=DTYPE, requires_grad=True)
    assert torch.autograd.gradcheck(f, (raw_ls, raw_comp), eps=1e-6, atol=1e-6)


def test_gradient_is_finite_where_two_policies_coincide() -> None:
    space = make_space(n_components=2, n_dims=2)
    kernel = ProbabilityProductKernel(space).to(DTYPE)
    x = space.sample(1, seed=10).repeat(2, 1).requires_grad_(True)
    kernel(x[:1], x[1:]).to_dense().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()

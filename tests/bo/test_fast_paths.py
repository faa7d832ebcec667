"""The acquisition step's fast paths compute what the plain code computed.

``PolicySpace.decode`` as one affine map (``space._DecodeLayout``), ``ppk-smooth``'s cross
kernel with its gradient in closed form (``ppk_math.SmoothedCrossKernel``) and log EI's
(``acquisition._LogEIOfMoments``) exist only to do the same arithmetic in fewer operations:
seeded studies must suggest the same policies as before. Each is checked against the
implementation it replaced (kept here, still in the kernel for its other callers, or
BoTorch's), and the closed-form cross gradient against finite differences.
"""

from __future__ import annotations

import math

import pytest
import torch
from botorch.acquisition.analytic import _log_ei_helper, _scaled_improvement
from torch import Tensor

from gmmbo.service.bo import acquisition
from gmmbo.service.bo.acquisition import _LogEIOfMoments
from gmmbo.service.bo.kernels import ppk_math
from gmmbo.service.bo.kernels.ppk_math import (
    SmoothedCrossKernel,
    smoothed_cross_side,
    smoothed_log_inner_side,
    smoothed_side,
)
from gmmbo.service.bo.kernels.ppk_smooth import _cross_d2
from gmmbo.service.bo.model import fit_model
from gmmbo.service.bo.space import (
    DTYPE,
    GMMTensors,
    PolicySpace,
    _DecodeFull,
    partial_correlations_to_cholesky,
)
from tests.bo.conftest import make_space


def reference_decode(space: PolicySpace, u: Tensor) -> GMMTensors:
    """``PolicySpace.decode`` as it was before the affine map (segment by segment)."""
    K, D = space.n_components, space.n_dims
    batch = u.shape[:-1]
    a = space.n_weight_params
    b = a + space.n_mean_params
    c = b + space.n_std_params
    if space.weights == "learned":
        mask = space.free_logit_mask
        logits = space.logit_low.expand(*batch, K - 1).clone()
        span = space.logit_high - space.logit_low
        logits[..., mask] = space.logit_low[mask] + u[..., :a] * span[mask]
        logits = torch.cat([torch.zeros(*batch, 1, dtype=DTYPE), logits], -1)
        log_weights = torch.log_softmax(logits, dim=-1)
    else:
        log_weights = torch.full((*batch, K), -math.log(K), dtype=DTYPE)
    low, high = space.mean_low, space.mean_high
    means = low.expand(*batch, K, D).clone()
    mask = space.free_mean_mask
    means[..., mask] = low[mask] + u[..., a:b] * (high - low)[mask]
    log_low = space.std_low.log()
    log_span = space.std_high.log() - log_low
    log_stds = log_low.expand(*batch, K, D).clone()
    mask = space.free_std_mask
    log_stds[..., mask] = log_low[mask] + u[..., b:c] * log_span[mask]
    corr = None
    if space.covariance == "full":
        p_low, p_span = space.partial_low, space.partial_high - space.partial_low
        mask = space.free_partial_mask
        partial = p_low.expand(*batch, *p_low.shape).clone()
        partial[..., mask] = p_low[mask] + u[..., c:] * p_span[mask]
        corr = partial_correlations_to_cholesky(partial, D)
    return GMMTensors(log_weights, means, log_stds.exp(), corr)


SPACES = {
    "full, learned": dict(n_components=4, n_dims=3, covariance="full", weights="learned"),
    "diagonal, equal": dict(n_components=3, n_dims=2, covariance="diagonal", weights="equal"),
    "full, equal, D=4": dict(n_components=2, n_dims=4, covariance="full", weights="equal"),
    "time-indexed": dict(n_components=3, n_dims=3, time_indexed=True),
    "fixed stds": dict(n_components=2, n_dims=3, std_bounds=[0.2, 0.2]),
}


@pytest.mark.parametrize("name", SPACES)
def test_decode_is_bitwise_the_segment_by_segment_decode(name: str) -> None:
    """The values bitwise, with or without a gradient; the gradient bitwise where autograd
    takes it, and to round-off where it is in closed form (full covariances)."""
    space = make_space(**SPACES[name])  # type: ignore[arg-type]
    u = space.sample(24, seed=1).reshape(2, 12, -1)
    fields = ("log_weights", "means", "stds", "corr_cholesky", "covariances")
    results: list[tuple[GMMTensors, Tensor | None]] = []
    for decode in (space.decode, lambda x: reference_decode(space, x)):
        x = u.clone().requires_grad_(True)
        gmm = decode(x)
        loss = gmm.log_weights.sin().sum() + gmm.means.cos().sum() + gmm.stds.sum()
        loss = loss + (gmm.covariances**2).sum()
        if gmm.corr_cholesky is not None:
            loss = loss + gmm.corr_cholesky.sin().sum()
        loss.backward()
        results.append((gmm, x.grad))
    (new, g_new), (old, g_old) = results
    without_grad = space.decode(u)
    for field in fields:
        a, b = getattr(new, field), getattr(old, field)
        assert (a is None) == (b is None)
        if a is not None:
            assert a.shape == b.shape and torch.equal(a, b), field
            assert torch.equal(getattr(without_grad, field), b), field
    assert g_new is not None and g_old is not None
    if space.covariance == "full":
        assert new.known_covariances is not None  # the closed-form node
        torch.testing.assert_close(g_new, g_old, rtol=1e-12, atol=1e-12 * float(g_old.abs().max()))
    else:
        assert torch.equal(g_new, g_old)


@pytest.mark.parametrize("name", ["full, learned", "full, equal, D=4"])
def test_the_closed_form_decode_gradient_passes_gradcheck(name: str) -> None:
    """``space._DecodeFull``'s backward, each of its five outputs alone and all together
    (its backward takes ``None`` for the outputs a caller did not use)."""
    space = make_space(**SPACES[name])  # type: ignore[arg-type]
    layout = space._layout
    u = space.sample(3, seed=4).requires_grad_(True)

    def outputs(x: Tensor) -> tuple[Tensor, ...]:
        return _DecodeFull.apply(x, layout, layout.matrix, layout.offset)  # type: ignore[no-any-return]

    learned = space.weights == "learned"
    assert torch.autograd.gradcheck(lambda x: outputs(x)[1:], (u,))
    for index in range(0 if learned else 1, 5):
        assert torch.autograd.gradcheck(lambda x, i=index: outputs(x)[i], (u,))  # type: ignore[misc]


def _side(space: PolicySpace, n: int, seed: int) -> tuple[GMMTensors, Tensor]:
    decoded = space.decode(space.sample(n, seed=seed))
    smoothing = torch.linspace(0.05, 0.2, space.n_dims, dtype=DTYPE) ** 2
    return decoded, smoothing


@pytest.mark.parametrize("m", [3, ppk_math.ONE_PASS_MAX_POINTS + 2])  # one pass, two blocks
@pytest.mark.parametrize("n_dims", [1, 2, 3, 4])  # closed forms up to 3, Cholesky above
def test_the_closed_form_cross_gradient_passes_gradcheck(m: int, n_dims: int) -> None:
    space = make_space(n_components=2, n_dims=n_dims, covariance="full", weights="learned")
    decoded, smoothing = _side(space, 4, seed=2)
    b = smoothed_side(decoded, smoothing)
    self_b = smoothed_log_inner_side(decoded, b).exp()
    side = smoothed_cross_side(b, self_b, smoothing, norm=0.7, lengthscale=0.9)
    a = space.decode(space.sample(m, seed=3))
    # A well-conditioned covariance input: the factors of a's covariances, perturbed freely
    # (gradcheck moves each entry alone, so the covariance it passes must stay symmetric).
    factor = (a.stds.unsqueeze(-1) * a.corr_cholesky).detach().requires_grad_(True)  # type: ignore[operator]
    log_w = a.log_weights.detach().requires_grad_(True)
    means = a.means.detach().requires_grad_(True)

    def kernel(lw: Tensor, mu: Tensor, f: Tensor) -> Tensor:
        return SmoothedCrossKernel.apply(lw, mu, f @ f.transpose(-1, -2), side)  # type: ignore[no-any-return]

    assert torch.autograd.gradcheck(kernel, (log_w, means, factor), eps=1e-6, atol=1e-8)


def _fitted_kernel(space: PolicySpace, n: int):  # type: ignore[no-untyped-def]
    x = space.sample(n, seed=0)
    gmm = space.decode(x)
    y = ((gmm.means[..., 1, :] - 0.3) ** 2).sum(-1) + gmm.stds.sum((-1, -2))
    model = fit_model(space, "ppk-smooth", x, y.unsqueeze(-1), n_restarts=1, max_iterations=15)
    return model.model.covar_module.base_kernel, x


@pytest.mark.parametrize(
    "m", [4, ppk_math.ONE_PASS_MAX_POINTS + 8, ppk_math.CROSS_CHUNK_POINTS + 5]
)
def test_the_fused_cross_kernel_is_the_autograd_composition(m: int) -> None:
    """``prepared_cross`` of ``ppk-smooth`` against the eager composition it replaced
    (``_cross_d2``, the normalisation and the RBF, differentiated by autograd)."""
    space = make_space(n_components=4, n_dims=3, covariance="full", weights="learned")
    kernel, train_x = _fitted_kernel(space, 20)
    fused = kernel.prepared_cross(train_x)
    with torch.no_grad():
        smoothing = kernel.bandwidth**2
        b = smoothed_side(kernel.space.decode(train_x), smoothing)
        self_b = smoothed_log_inner_side(kernel.space.decode(train_x), b).exp()
        norm = kernel._log_norm(smoothing).exp()
        lengthscale = kernel.lengthscale.clone()

    def eager(x: Tensor) -> Tensor:
        d2 = (_cross_d2(space.decode(x), b, self_b, smoothing) / norm).clamp_min(0.0)
        return torch.exp(-0.5 * d2 / lengthscale**2)

    new = space.sample(m, seed=7)
    weights = torch.randn(
        m, train_x.shape[0], dtype=DTYPE, generator=torch.Generator().manual_seed(1)
    )
    results = []
    for f in (fused, eager):
        x = new.clone().requires_grad_(True)
        k = f(x)
        (k * weights).sum().backward()
        results.append((k.detach(), x.grad))
    (k_new, g_new), (k_old, g_old) = results
    assert g_new is not None and g_old is not None
    torch.testing.assert_close(k_new, k_old, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(g_new, g_old, rtol=1e-10, atol=1e-12 * float(g_old.abs().max()))


@pytest.mark.parametrize("maximize", [True, False])
@pytest.mark.parametrize(
    ("lowest", "highest"),
    [(-200.0, 10**1.5), (acquisition._RATIO_FORM_LOW, acquisition._RATIO_FORM_HIGH)],
    ids=["two branches", "ratio form"],
)
def test_the_closed_form_log_ei_gradient_is_botorchs(
    maximize: bool, lowest: float, highest: float
) -> None:
    """``_LogEIOfMoments`` against autograd through BoTorch's own formula, over the range of
    improvements an acquisition search meets (log EI down to about −2·10⁴); both branches
    of the closed form (u above and below −1) and the switch between them, and, where every
    u is in its range, the ratio form for both (the same values to round-off)."""
    u = torch.cat(
        [
            -torch.logspace(-3, math.log10(-lowest), 120, dtype=DTYPE),
            torch.logspace(-3, math.log10(highest), 60, dtype=DTYPE),
            torch.tensor([0.0, -1.0, -1.0 - 1e-9, -1.0 + 1e-9], dtype=DTYPE),
        ]
    )
    sigma = torch.linspace(0.1, 3.0, u.numel(), dtype=DTYPE)
    best = torch.tensor(0.3, dtype=DTYPE)
    mean = best + (u if maximize else -u) * sigma
    results = []
    for fused in (True, False):
        m, s = mean.clone().requires_grad_(True), sigma.clone().requires_grad_(True)
        if fused:
            value = _LogEIOfMoments.apply(m, s, best, maximize)
        else:
            value = _log_ei_helper(_scaled_improvement(m, s, best, maximize)) + s.log()
        value.sum().backward()
        results.append((value.detach(), m.grad, s.grad))
    (v_new, dm_new, ds_new), (v_old, dm_old, ds_old) = results
    assert dm_new is not None and ds_new is not None and dm_old is not None and ds_old is not None
    if lowest < acquisition._RATIO_FORM_LOW:
        assert torch.equal(v_new, v_old)  # the value is BoTorch's code
    else:
        torch.testing.assert_close(v_new, v_old, rtol=1e-12, atol=1e-12)
    # Relative to the gradient's size: where u is large and positive, ∂/∂σ ∝ φ(u)/h(u) is
    # ~1e-100 and autograd's 1 − u Φ/h is round-off.
    scale = dm_old.abs() + ds_old.abs()
    assert ((dm_new - dm_old).abs() / scale).max() < 1e-10
    assert ((ds_new - ds_old).abs() / scale).max() < 1e-10


@pytest.mark.parametrize("n_dims", [1, 2, 3])
def test_the_adjugate_gaussians_are_the_cholesky_ones(n_dims: int) -> None:
    """The closed form an acquisition step uses for ``N(δ | 0, S)`` (``D ≤ 3``) against the
    unrolled Cholesky it replaced there (still the raw samples' path): the same log
    densities and the same gradients in δ and S, to round-off."""
    D = n_dims
    generator = torch.Generator().manual_seed(4)
    rows, cols = ppk_math.lower_entries(D)

    def covariances(*batch: int) -> Tensor:
        factor = torch.randn(*batch, D, D, dtype=DTYPE, generator=generator)
        cov = factor @ factor.transpose(-1, -2) + 0.1 * torch.eye(D, dtype=DTYPE)
        return cov[..., rows, cols].movedim(-1, 0)  # P x batch

    cov_a, cov_b = covariances(5, 1, 3, 1), covariances(1, 7, 1, 3)
    diff = torch.randn(D, 5, 7, 3, 3, dtype=DTYPE, generator=generator)
    log_weights = torch.randn(5, 7, 3, 3, dtype=DTYPE, generator=generator)
    weight = torch.rand(5, 7, 3, 3, dtype=DTYPE, generator=generator)
    results = []
    for small in (True, False):
        log_n, kept = ppk_math._log_gaussians(cov_a, cov_b, diff, log_weights, small=small)
        assert (kept.adjugate is not None) == small
        results.append((log_n, *ppk_math._gaussian_gradients(kept, weight, (1, 3))))
    for closed, cholesky in zip(*results, strict=True):
        torch.testing.assert_close(closed, cholesky, rtol=1e-12, atol=1e-12)


def test_log_ei_above_the_branch_point_is_botorchs_bitwise() -> None:
    """Where every ``u > −1`` (most L-BFGS-B steps), ``_LogEIOfMoments`` computes only the
    upper branch of BoTorch's helper: the same values, bitwise, as with both branches."""
    u = torch.cat([torch.linspace(-1.0 + 1e-12, 3.0, 50, dtype=DTYPE), torch.tensor([25.0])])
    sigma = torch.linspace(0.2, 2.0, u.numel(), dtype=DTYPE)
    best = torch.tensor(-0.4, dtype=DTYPE)
    mean = best + u * sigma
    expected = _log_ei_helper(_scaled_improvement(mean, sigma, best, True)) + sigma.log()
    alone = _LogEIOfMoments.apply(mean, sigma, best, True)
    # With one u below −1 appended (and below the ratio form's range), both branches are
    # computed.
    low = torch.tensor([-200.0], dtype=DTYPE)
    both = _LogEIOfMoments.apply(
        torch.cat([mean, best + low]), torch.cat([sigma, 1 + 0 * low]), best, True
    )
    assert torch.equal(alone, expected) and torch.equal(both[:-1], expected)


@pytest.mark.parametrize("maximize", [True, False])
def test_log_ei_gradient_above_the_branch_point_is_the_two_branch_one_bitwise(
    maximize: bool,
) -> None:
    """Where every ``u ≥ −1`` the backward of ``_LogEIOfMoments`` computes only the upper
    branch's ratios: the same gradients, bitwise, as when a ``u`` below −1 makes it compute
    both and pick per element (down to ``u = −1`` itself, where the two meet)."""
    u = torch.cat([torch.tensor([-1.0], dtype=DTYPE), torch.linspace(-0.999, 4.0, 40, dtype=DTYPE)])
    sigma = torch.linspace(0.2, 2.0, u.numel(), dtype=DTYPE)
    best = torch.tensor(0.7, dtype=DTYPE)
    sign = 1.0 if maximize else -1.0

    def gradients(u: Tensor, sigma: Tensor) -> tuple[Tensor, Tensor]:
        mean = (best + sign * u * sigma).requires_grad_(True)
        s = sigma.clone().requires_grad_(True)
        _LogEIOfMoments.apply(mean, s, best, maximize).sum().backward()
        assert mean.grad is not None and s.grad is not None
        return mean.grad, s.grad

    alone = gradients(u, sigma)
    both = gradients(  # one u below the ratio form's range: both branches
        torch.cat([u, torch.tensor([-200.0], dtype=DTYPE)]), torch.cat([sigma, sigma[:1]])
    )
    assert torch.equal(alone[0], both[0][:-1]) and torch.equal(alone[1], both[1][:-1])

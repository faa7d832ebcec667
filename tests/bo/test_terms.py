"""Training terms: the kernels with precomputed terms compute what they compute from scratch.

The terms (``gmmbo.service.bo.kernels.terms``) are an explicit object the caller owns; the
kernels' ``forward`` must be a pure function of inputs and hyperparameters whether or not
they are given, and terms extended by appended trials must equal terms built afresh.
"""

from __future__ import annotations

import pytest
import torch
from gpytorch.kernels import ScaleKernel

from gmmbo.client.schema import FittedKernelName, SpaceSpec
from gmmbo.service.bo.kernels.ppk import ProbabilityProductKernel
from gmmbo.service.bo.kernels.terms import (
    DecodedTerms,
    FeatureTerms,
    PPKTerms,
    TrainingTerms,
    training_terms,
    updated_terms,
)
from gmmbo.service.bo.kernels.trajectory_features import reference_statistics
from gmmbo.service.bo.model import _sample_from_priors, build_model, make_kernel
from gmmbo.service.bo.space import DTYPE, PolicySpace
from tests.bo.conftest import make_space

KERNELS: tuple[FittedKernelName, ...] = ("gmm", "gmm-ard", "ppk-smooth", "trajectory")


def close(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal to 1e-10, relative and absolute: what "numerically identical" means here."""
    return torch.allclose(a, b, rtol=1e-10, atol=1e-10)


VARIANTS = [
    {"covariance": "full", "weights": "learned"},
    {"covariance": "diagonal", "weights": "equal"},
]


@pytest.fixture(params=KERNELS)
def kernel(request: pytest.FixtureRequest) -> FittedKernelName:
    """Each kernel that has training terms."""
    name: FittedKernelName = request.param
    return name


@pytest.fixture(params=VARIANTS, ids=lambda v: v["covariance"])
def variant_space(request: pytest.FixtureRequest) -> PolicySpace:
    """K = 3 components in D = 3 dimensions, in each variant of covariance and weights."""
    return make_space(n_components=3, n_dims=3, **request.param)


def _kernels(
    space: PolicySpace, kernel: FittedKernelName, x: torch.Tensor, seed: int = 0
) -> tuple[ScaleKernel, ScaleKernel]:
    """The same kernel with hyperparameters drawn from its priors, with and without terms."""
    with_terms = make_kernel(space, kernel, training_terms(space, kernel, x))
    y = torch.zeros(x.shape[0], 1, dtype=DTYPE)
    model = build_model(space, kernel, x, y)
    _sample_from_priors(model, torch.Generator().manual_seed(seed))
    without = model.covar_module
    with_terms.load_state_dict(without.state_dict())
    return with_terms, without  # type: ignore[return-value]


def test_the_terms_path_equals_the_from_scratch_path(
    kernel: FittedKernelName, variant_space: PolicySpace
) -> None:
    x = variant_space.sample(14, seed=1)
    with_terms, without = _kernels(variant_space, kernel, x)
    # The training Gram (every marginal-likelihood step), also as an equal copy of x.
    for train in (x, x.clone()):
        expected = without(train).to_dense()
        assert close(with_terms(train).to_dense(), expected)
    # New points against the training set: one pass (few points) and two (many), with the
    # gradient the acquisition search follows, and with a batch of training sets.
    for m in (3, 20):
        new = variant_space.sample(m, seed=2 + m)
        grads = []
        for covar in (with_terms, without):
            point = new.clone().requires_grad_(True)
            value = covar(point, x).to_dense()
            value.sum().backward()
            grads.append((value.detach(), point.grad))
        assert close(grads[0][0], grads[1][0])
        assert close(grads[0][1], grads[1][1])  # type: ignore[arg-type]
    batch = variant_space.sample(6, seed=9).reshape(2, 3, -1)
    expanded = x.expand(2, *x.shape)
    assert close(with_terms(batch, expanded).to_dense(), without(batch, expanded).to_dense())


def test_the_prepared_cross_covariance_equals_the_kernel(kernel: FittedKernelName) -> None:
    """The acquisition's fast path: the training side at fixed hyperparameters, computed once."""
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    x = space.sample(12, seed=3)
    with_terms, without = _kernels(space, kernel, x, seed=4)
    for covar in (with_terms, without):  # with terms, and with the side computed afresh
        prepared = covar.base_kernel.prepared_cross(x)  # type: ignore[operator]
        for m in (4, 24):
            new = space.sample(m, seed=5 + m)
            a, b = new.clone().requires_grad_(True), new.clone().requires_grad_(True)
            fast = prepared(a)
            slow = without.base_kernel(b, x).to_dense()
            assert close(fast, slow)
            fast.sum().backward()
            slow.sum().backward()
            assert close(a.grad, b.grad)  # type: ignore[arg-type]


def test_appended_trials_extend_the_terms_to_those_built_afresh(
    kernel: FittedKernelName, variant_space: PolicySpace
) -> None:
    space = variant_space
    x = space.sample(13, seed=6)
    terms = training_terms(space, kernel, x[:1])
    for n in (2, 7, 8, 13):  # one trial, then several at once
        assert terms is not None
        grown = updated_terms(terms, space, kernel, x[:n])
        fresh = training_terms(space, kernel, x[:n])
        assert grown is not terms and grown is not None and fresh is not None
        _assert_same_terms(grown, fresh)
        with_grown = make_kernel(space, kernel, grown)
        with_fresh = make_kernel(space, kernel, fresh)
        with_fresh.load_state_dict(with_grown.state_dict())
        assert close(with_grown(x[:n]).to_dense(), with_fresh(x[:n]).to_dense())
        terms = grown
    assert updated_terms(terms, space, kernel, x) is terms  # nothing appended: reused as is
    # Not an extension (an earlier trial completed after later ones): built afresh, right.
    reordered = torch.cat([x[1:2], x[:1], x[2:]])
    again = updated_terms(terms, space, kernel, reordered)
    fresh = training_terms(space, kernel, reordered)
    assert again is not None and fresh is not None
    _assert_same_terms(again, fresh)


def _assert_same_terms(a: TrainingTerms, b: TrainingTerms) -> None:
    assert type(a) is type(b) and torch.equal(a.x, b.x)
    if isinstance(a, PPKTerms) and isinstance(b, PPKTerms):
        assert a.gram.upper is not None and b.gram.upper is not None
        assert all(torch.equal(i, j) for i, j in zip(a.gram.upper, b.gram.upper, strict=True))
        for field in ("log_const", "aa", "bb", "ab"):
            for side in ("cross", "self_a"):
                left = getattr(getattr(a.gram, side), field)
                right = getattr(getattr(b.gram, side), field)
                assert close(left, right), (side, field)
        assert (a.plain_d2 is None) == (b.plain_d2 is None)
        if a.plain_d2 is not None:
            assert close(a.plain_d2, b.plain_d2)  # type: ignore[arg-type]
    elif isinstance(a, DecodedTerms) and isinstance(b, DecodedTerms):
        assert torch.equal(a.rows, b.rows) and torch.equal(a.cols, b.cols)
        for left, right in ((a.decoded, b.decoded),):
            assert close(left.means, right.means)
            assert close(left.covariances, right.covariances)
            assert close(left.log_weights, right.log_weights)
        for sums_a, sums_b in ((a.pairs, b.pairs), (a.selves, b.selves)):
            for left_t, right_t in zip(
                (sums_a.log_weights, sums_a.diff, *sums_a.cov),
                (sums_b.log_weights, sums_b.diff, *sums_b.cov),
                strict=True,
            ):
                assert close(left_t, right_t)
    elif isinstance(a, FeatureTerms) and isinstance(b, FeatureTerms):
        assert close(a.channels, b.channels)
    else:  # pragma: no cover - a new kind of terms
        raise AssertionError(type(a))


def test_forward_leaves_the_kernel_as_it_found_it(kernel: FittedKernelName) -> None:
    """Stateless: no call changes what the kernel holds, so the order of calls cannot matter."""
    space = make_space(n_components=2, n_dims=3)
    x = space.sample(9, seed=7)
    covar = make_kernel(space, kernel, training_terms(space, kernel, x))
    base = covar.base_kernel
    before = dict(vars(base))
    first = covar(x).to_dense()
    covar(space.sample(4, seed=8)).to_dense()
    covar(space.sample(3, seed=9), x).to_dense()
    assert dict(vars(base)).keys() == before.keys()
    assert all(vars(base)[k] is v for k, v in before.items() if not k.startswith("_"))
    assert torch.equal(covar(x).to_dense(), first)


def test_terms_of_another_kernel_or_other_inputs_are_refused() -> None:
    space = make_space(n_components=2, n_dims=3)
    x = space.sample(5, seed=10)
    with pytest.raises(ValueError, match="not terms of the 'ppk-smooth'"):
        make_kernel(space, "ppk-smooth", training_terms(space, "gmm-ard", x))
    with pytest.raises(ValueError, match="other training inputs"):
        build_model(
            space,
            "gmm-ard",
            x[:4],
            torch.zeros(4, 1, dtype=DTYPE),
            training_terms(space, "gmm-ard", x),
        )
    assert training_terms(space, "euclidean", x) is None


def test_a_kernel_without_terms_is_the_plain_kernel() -> None:
    space = make_space(n_components=2, n_dims=2)
    x = space.sample(6, seed=11)
    plain = ProbabilityProductKernel(space, ard=True).to(DTYPE)
    assert plain.terms is None
    assert torch.isfinite(plain(x).to_dense()).all()


def test_trajectory_scales_are_computed_once_per_space() -> None:
    spec = SpaceSpec(
        n_components=2,
        n_dims=2,
        mean_bounds=[[0.0, 1.0], [-1.0, 1.0]],
        std_bounds=[0.1, 0.3],
        gmr={"inputs": [0], "grid": {"low": 0.0, "high": 1.0, "n": 11}},  # type: ignore[arg-type]
    )
    first, second = PolicySpace.from_spec(spec), PolicySpace.from_spec(spec)
    a, b = make_kernel(first, "trajectory"), make_kernel(second, "trajectory")
    from gmmbo.service.bo.kernels.trajectory_features import execution_of

    assert reference_statistics(first, execution_of(first)) is reference_statistics(
        second, execution_of(second)
    )
    assert torch.equal(a.base_kernel.feature_weight, b.base_kernel.feature_weight)
    other = PolicySpace.from_spec(spec.model_copy(update={"std_bounds": [0.1, 0.5]}))
    assert reference_statistics(other, execution_of(other)) is not reference_statistics(
        first, execution_of(first)
    )

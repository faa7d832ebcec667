"""Encoding GMM policies as unit-cube vectors: round trips, validity, refusals."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gmmbo.client.schema import GMMPolicy, SpaceSpec, partial_correlations
from gmmbo.service.bo.errors import InvalidPolicyError
from gmmbo.service.bo.space import (
    DTYPE,
    PolicySpace,
    cholesky_to_partial_correlations,
    partial_correlations_to_cholesky,
)
from gmmbo.simulator.sampling import SpaceSampler, correlation_cholesky
from tests.bo.conftest import SPACE_VARIANTS, make_space

SPACES = [make_space(**variant) for variant in SPACE_VARIANTS]


def unit_vectors(space: PolicySpace) -> st.SearchStrategy:
    return arrays(
        dtype="float64",
        shape=(space.dim,),
        elements=st.floats(0.0, 1.0, allow_nan=False),
    ).map(torch.from_numpy)


@pytest.mark.parametrize("space", SPACES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_every_point_of_the_box_decodes_to_a_valid_policy_and_back(
    space: PolicySpace, data: st.DataObject
) -> None:
    u = data.draw(unit_vectors(space))
    (policy,) = space.to_policies(u.unsqueeze(0))
    # Full validation, as the wire would do it: simplex, symmetric, positive definite.
    parsed = GMMPolicy.model_validate(policy.model_dump())
    back = space.encode(parsed)
    # Round trip is exact up to round-off, except where the map is flat (a std of a fixed
    # dimension has no coordinate, so nothing is lost there).
    assert torch.allclose(back, u, atol=1e-7), (back - u).abs().max()


@pytest.mark.parametrize("space", SPACES)
def test_decode_is_vectorised_over_any_batch_shape(space: PolicySpace) -> None:
    u = space.sample(24, seed=0).reshape(2, 3, 4, space.dim)
    batched = space.decode(u)
    flat = space.decode(u.reshape(-1, space.dim))
    assert batched.means.shape == (2, 3, 4, space.n_components, space.n_dims)
    assert torch.equal(batched.means.reshape(flat.means.shape), flat.means)
    assert torch.equal(batched.covariances.reshape(flat.covariances.shape), flat.covariances)
    assert batched.means.dtype == DTYPE


def test_decoded_weights_lie_on_the_simplex_and_fixed_dimensions_stay_fixed() -> None:
    space = make_space(time_indexed=True, n_components=4)
    gmm = space.decode(space.sample(100, seed=1))
    assert torch.allclose(gmm.log_weights.exp().sum(-1), torch.ones(100, dtype=DTYPE))
    times = gmm.means[..., 0]
    assert torch.equal(times, space.mean_low[:, 0].expand_as(times))
    eigenvalues = torch.linalg.eigvalsh(gmm.covariances)
    assert (eigenvalues > 0).all()


@settings(max_examples=50, deadline=None)
@given(
    partial=arrays("float64", (6,), elements=st.floats(-0.999, 0.999, allow_nan=False)).map(
        torch.from_numpy
    )
)
def test_partial_correlations_give_correlation_matrices_and_invert(partial: torch.Tensor) -> None:
    chol = partial_correlations_to_cholesky(partial, 4)
    corr = chol @ chol.T
    assert torch.allclose(torch.diagonal(corr), torch.ones(4, dtype=DTYPE))
    assert torch.linalg.eigvalsh(corr).min() > 0
    assert torch.allclose(cholesky_to_partial_correlations(chol), partial, atol=1e-8)


def test_bounded_pairwise_correlations_would_not_be_enough() -> None:
    """The FACTS pitfall: pairwise correlations (0.9, 0.9, 0) are not a correlation matrix,
    while any partial correlations are."""
    pairwise = torch.tensor([[1.0, 0.9, 0.9], [0.9, 1.0, 0.0], [0.9, 0.0, 1.0]], dtype=DTYPE)
    assert torch.linalg.eigvalsh(pairwise).min() < 0
    chol = partial_correlations_to_cholesky(torch.tensor([0.9, 0.9, 0.0], dtype=DTYPE), 3)
    assert torch.linalg.eigvalsh(chol @ chol.T).min() > 0


def _valid_policy(space: PolicySpace, seed: int = 0) -> dict:
    (policy,) = space.to_policies(space.sample(1, seed=seed))
    return policy.model_dump()


REFUSALS = [
    # (space variant index, mutation, field, words in the message)
    (0, lambda p: p["means"][1].__setitem__(2, 1.5), "means[1][2]", "outside the space"),
    (2, lambda p: p["means"][2].__setitem__(0, 0.25), "means[2][0]", "is fixed at"),
    (0, lambda p: _scale_cov(p, 0, 1e-4), "covariances[0]", "standard deviation"),
    (0, lambda p: _scale_cov(p, 2, 1e4), "covariances[2]", "standard deviation"),
    (1, lambda p: _set_offdiag(p, 1, 0.001), "covariances[1]", "diagonal covariances"),
    (0, lambda p: _set_corr(p, 0, 0.99), "covariances[0]", "partial correlation"),
    (1, lambda p: _set_weights(p, [0.5, 0.3, 0.2]), "weights[0]", "equal weights"),
    (0, lambda p: _set_weights(p, [0.0001, 0.4999, 0.5]), "weights[1]", "weight_logit_bound"),
    (0, lambda p: _set_weights(p, [0.0, 0.5, 0.5]), "weights[0]", "must be positive"),
]


def _scale_cov(policy: dict, k: int, factor: float) -> None:
    policy["covariances"][k] = [[v * factor for v in row] for row in policy["covariances"][k]]


def _set_offdiag(policy: dict, k: int, value: float) -> None:
    policy["covariances"][k][0][1] = value
    policy["covariances"][k][1][0] = value


def _set_corr(policy: dict, k: int, rho: float) -> None:
    cov = policy["covariances"][k]
    s0, s1 = cov[0][0] ** 0.5, cov[1][1] ** 0.5
    cov[0][1] = cov[1][0] = rho * s0 * s1
    cov[0][2] = cov[2][0] = cov[1][2] = cov[2][1] = 0.0


def _set_weights(policy: dict, weights: list[float]) -> None:
    policy["weights"] = weights


@pytest.mark.parametrize(("variant", "mutate", "field", "words"), REFUSALS)
def test_policies_outside_the_space_are_refused_naming_the_field(
    variant: int, mutate, field: str, words: str
) -> None:
    space = SPACES[variant]
    body = copy.deepcopy(_valid_policy(space))
    mutate(body)
    policy = GMMPolicy.model_validate(body)
    with pytest.raises(InvalidPolicyError) as info:
        space.encode(policy)
    assert info.value.field == field
    assert words in str(info.value)
    assert field in str(info.value)


def test_policies_of_the_wrong_shape_are_refused() -> None:
    space = SPACES[0]  # K = 3, D = 3
    two_components = GMMPolicy(
        weights=[0.5, 0.5],
        means=[[0.0] * 3, [0.0] * 3],
        covariances=[[[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]] * 2,
    )
    with pytest.raises(InvalidPolicyError, match="3 components"):
        space.encode(two_components)
    two_dims = GMMPolicy(
        weights=[1 / 3] * 3, means=[[0.0, 0.0]] * 3, covariances=[[[0.1, 0], [0, 0.1]]] * 3
    )
    with pytest.raises(InvalidPolicyError, match="3 dimensions"):
        space.encode(two_dims)


def test_the_layout_names_every_coordinate_and_its_component() -> None:
    space = make_space(time_indexed=True, n_components=4, covariance="full", weights="learned")
    names = space.coordinate_names()
    owners = space.coordinate_components()
    assert len(names) == space.dim == owners.numel()
    # K−1 logits, 4 x 2 free means, 4 x 3 stds, 4 x 3 correlations
    assert space.dim == 3 + 8 + 12 + 12
    assert names[0] == "weights[1]" and owners[0] == 1
    assert "means[0][0]" not in names  # time is fixed
    assert all(
        f"[{int(k)}]" in name.split("]")[0] + "]" for name, k in zip(names, owners, strict=True)
    )


# One C-vine, two array libraries: the simulator's numpy map (it installs without torch) and
# this torch one, which the acquisition optimiser differentiates through ``decode``.


@settings(max_examples=50, deadline=None)
@given(
    n_dims=st.integers(1, 7),
    data=st.data(),
)
def test_the_simulators_c_vine_is_this_one(n_dims: int, data: st.DataObject) -> None:
    n = n_dims * (n_dims - 1) // 2
    partial = data.draw(arrays("float64", (n,), elements=st.floats(-0.999, 0.999)))
    numpy_factor = correlation_cholesky(partial, n_dims)
    torch_factor = partial_correlations_to_cholesky(torch.from_numpy(partial), n_dims)
    np.testing.assert_allclose(torch_factor.numpy(), numpy_factor, rtol=0, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(n_dims=st.integers(1, 7), data=st.data())
def test_the_schemas_inverse_c_vine_is_this_one(n_dims: int, data: st.DataObject) -> None:
    """The schema checks a space's centre in pure Python (the client installs without numpy
    or torch): its partial correlations of a covariance are the ones the service encodes."""
    n = n_dims * (n_dims - 1) // 2
    partial = data.draw(arrays("float64", (n,), elements=st.floats(-0.95, 0.95)))
    stds = data.draw(arrays("float64", (n_dims,), elements=st.floats(0.01, 10.0)))
    chol = partial_correlations_to_cholesky(torch.from_numpy(partial), n_dims)
    covariance = (chol @ chol.T) * torch.from_numpy(np.outer(stds, stds))
    pure_python = partial_correlations(covariance.tolist())
    corr = covariance / torch.from_numpy(np.outer(stds, stds))
    service = cholesky_to_partial_correlations(torch.linalg.cholesky(corr))
    np.testing.assert_allclose(pure_python, service.numpy(), rtol=0, atol=1e-10)
    np.testing.assert_allclose(pure_python, partial, rtol=0, atol=1e-8)


def _simulator_point(space: PolicySpace, sampler: SpaceSampler, u: torch.Tensor) -> np.ndarray:
    """The point of the simulator's cube (one block per component) that stands for the
    same policy as ``u`` of this space's cube (one segment per kind of parameter)."""
    K, D = space.n_components, space.n_dims
    s_weight, s_mean, s_std, s_corr = space._segments()
    point = np.full(sampler.n_params, 0.5)  # fixed dimensions: any value decodes the same
    blocks = sampler.component_slices()
    for k in range(1, K) if space.weights == "learned" else ():
        point[blocks[k].stop - 1] = float(u[s_weight][k - 1])
    means = iter(u[s_mean].tolist())
    for k, d in space.free_mean_mask.nonzero().tolist():
        point[blocks[k].start + d] = next(means)
    stds = iter(u[s_std].tolist())
    for k, d in space.free_std_mask.nonzero().tolist():
        point[blocks[k].start + D + d] = next(stds)
    if space.covariance == "full":
        corr = u[s_corr].reshape(K, D * (D - 1) // 2)
        for k in range(K):
            start = blocks[k].start + 2 * D
            point[start : start + corr.shape[1]] = corr[k].numpy()
    return point


@pytest.mark.parametrize("variant", SPACE_VARIANTS, ids=str)
def test_the_simulators_sampler_decodes_as_the_service_does(variant: dict) -> None:
    """The same maps (means, log-uniform stds, C-vine, logits) on both sides: the policy at
    a point of the service's cube is the simulator's at the same values laid out its way."""
    space = make_space(**variant)
    bounds: dict[str, object] = {}
    if space.weights == "learned":
        bounds["weight_logit_bounds"] = torch.stack(
            [space.logit_low, space.logit_high], -1
        ).tolist()
    if space.covariance == "full":
        bounds["correlation_bounds"] = torch.stack(
            [space.partial_low, space.partial_high], -1
        ).tolist()
    spec = SpaceSpec(
        n_components=space.n_components,
        n_dims=space.n_dims,
        mean_bounds=torch.stack([space.mean_low, space.mean_high], -1).tolist(),
        std_bounds=torch.stack([space.std_low, space.std_high], -1).tolist(),
        covariance=space.covariance,
        weights=space.weights,
        **bounds,  # type: ignore[arg-type]
    )
    assert_the_sampler_agrees(space, SpaceSampler(spec), space.sample(20, seed=5))


def assert_the_sampler_agrees(
    space: PolicySpace, sampler: SpaceSampler, points: torch.Tensor
) -> None:
    """The simulator's sampler decodes each of ``points`` (``n x d``) as ``space`` does."""
    for u in points:
        gmm = space.decode(u.unsqueeze(0))
        arrays_ = sampler.decode_arrays(_simulator_point(space, sampler, u))
        np.testing.assert_allclose(arrays_.weights, gmm.log_weights.exp()[0].numpy(), atol=1e-12)
        np.testing.assert_allclose(arrays_.means, gmm.means[0].numpy(), atol=1e-12)
        np.testing.assert_allclose(arrays_.covariances, gmm.covariances[0].numpy(), atol=1e-12)


def demonstration_policy() -> GMMPolicy:
    """Three components over (t, x, y), full covariances, unequal weights."""
    return GMMPolicy(
        weights=[0.2, 0.5, 0.3],
        means=[[0.2, 0.4, -0.5], [1.0, 0.3, 0.1], [1.8, -0.1, 0.65]],
        covariances=[
            [[0.02, 0.001, 0.0], [0.001, 0.004, 0.002], [0.0, 0.002, 0.003]],
            [[0.05, 0.0, 0.004], [0.0, 0.01, -0.003], [0.004, -0.003, 0.02]],
            [[0.03, -0.002, 0.0], [-0.002, 0.002, 0.0], [0.0, 0.0, 0.001]],
        ],
    )


def test_a_space_around_a_policy_holds_it_and_stays_near_it() -> None:
    centre = demonstration_policy()
    spec = SpaceSpec.around(
        centre,
        mean_radius_stds=1.0,
        fixed_mean_dims=[0],
        std_factor=1.5,
        weight_logit_radius=0.5,
        correlation_radius=0.3,
    )
    space = PolicySpace.from_spec(spec)
    assert (spec.covariance, spec.weights, spec.centre) == ("full", "learned", centre)

    (back,) = space.to_policies(space.encode(centre).unsqueeze(0))
    np.testing.assert_allclose(back.weights, centre.weights, atol=1e-12)
    np.testing.assert_allclose(back.means, centre.means, atol=1e-12)
    np.testing.assert_allclose(back.covariances, centre.covariances, atol=1e-12)

    means, covs = np.array(centre.means), np.array(centre.covariances)
    stds = np.sqrt(np.diagonal(covs, axis1=1, axis2=2))
    logits = np.log(np.array(centre.weights[1:]) / centre.weights[0])
    partials = np.array([partial_correlations(c.tolist()) for c in covs])
    for policy in space.to_policies(space.sample(64, seed=2)):
        m, c = np.array(policy.means), np.array(policy.covariances)
        s = np.sqrt(np.diagonal(c, axis1=1, axis2=2))
        np.testing.assert_array_equal(m[:, 0], means[:, 0])  # times fixed
        assert (np.abs(m[:, 1:] - means[:, 1:]) <= stds[:, 1:] * (1 + 1e-9)).all()
        assert (np.abs(np.log(s / stds)) <= np.log(1.5) + 1e-9).all()
        w = np.array(policy.weights)
        assert (np.abs(np.log(w[1:] / w[0]) - logits) <= 0.5 + 1e-9).all()
        z = np.array([partial_correlations(x.tolist()) for x in c])
        assert (np.abs(z - partials) <= 0.3 + 1e-9).all()


def test_the_simulators_sampler_decodes_a_space_around_a_policy_as_the_service_does() -> None:
    spec = SpaceSpec.around(demonstration_policy(), fixed_mean_dims=[0])
    space = PolicySpace.from_spec(spec)
    assert_the_sampler_agrees(space, SpaceSampler(spec), space.sample(10, seed=7))


def test_a_diagonal_equal_weight_centre_gives_a_diagonal_equal_weight_space() -> None:
    centre = GMMPolicy(
        weights=[0.5, 0.5],
        means=[[0.0, 1.0], [1.0, 2.0]],
        covariances=[[[0.01, 0.0], [0.0, 0.04]], [[0.01, 0.0], [0.0, 0.09]]],
    )
    spec = SpaceSpec.around(centre, mean_radius=[0.0, 0.1], weight_logit_radius=None)
    assert (spec.covariance, spec.weights) == ("diagonal", "equal")
    assert (spec.mean_bounds_per_component() or [])[1][1] == pytest.approx([1.6, 2.4])
    assert PolicySpace.from_spec(spec).encode(centre).shape == (8,)  # 4 means, 4 stds
    with pytest.raises(ValueError, match="std_factor"):
        SpaceSpec.around(centre, std_factor=0.5)
    with pytest.raises(ValueError, match="weight_logit_radius"):
        SpaceSpec.around(demonstration_policy(), weight_logit_radius=None)
    with pytest.raises(ValueError, match="correlation_radius"):
        SpaceSpec.around(demonstration_policy(), correlation_radius=None)


def test_fixed_weights_and_correlations_take_no_coordinate() -> None:
    centre = demonstration_policy()
    spec = SpaceSpec.around(centre, fixed_mean_dims=[0], std_factor=1.0)
    fixed = spec.model_copy(
        update={
            "weight_logit_bounds": [[(a + b) / 2] * 2 for a, b in spec.weight_logit_bounds or []],
            "correlation_bounds": [
                [[(a + b) / 2] * 2 for a, b in pairs] for pairs in spec.correlation_bounds or []
            ],
        }
    )
    space = PolicySpace.from_spec(fixed)

    # Only the six (x, y) means are searched; the decoded weights and covariances are the centre's.
    assert space.dim == 6 and space.coordinate_names() == [
        f"means[{k}][{d}]" for k in range(3) for d in (1, 2)
    ]
    for policy in space.to_policies(space.sample(8, seed=1)):
        np.testing.assert_allclose(policy.weights, centre.weights, atol=1e-12)
        np.testing.assert_allclose(policy.covariances, centre.covariances, atol=1e-12)
    np.testing.assert_allclose(space.to_policies(space.encode(centre)[None])[0].means, centre.means)

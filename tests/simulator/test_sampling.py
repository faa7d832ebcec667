"""The numpy sampler of a SpaceSpec: inside the bounds, positive definite, on the simplex."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from gmmbo.client.schema import SpaceSpec
from gmmbo.simulator.sampling import SpaceSampler, correlation_cholesky, sample_policy


def make_space(covariance: str = "diagonal", weights: str = "equal") -> SpaceSpec:
    return SpaceSpec(
        n_components=3,
        n_dims=3,
        mean_bounds=[[[t, t], [-1.0, 1.0], [0.0, 2.0]] for t in (0.2, 0.5, 0.8)],
        std_bounds=[[0.05, 0.2], [0.01, 0.5], [0.1, 0.1]],
        covariance=covariance,  # type: ignore[arg-type]
        weights=weights,  # type: ignore[arg-type]
        correlation_bound=0.95,
        weight_logit_bound=2.0,
    )


@pytest.mark.parametrize(
    ("covariance", "weights"), list(itertools.product(["diagonal", "full"], ["equal", "learned"]))
)
def test_samples_lie_in_the_space(covariance: str, weights: str):
    space = make_space(covariance, weights)
    rng = np.random.default_rng(1)
    boxes = np.array(space.mean_bounds_per_component())
    std_bounds = np.array(space.std_bounds_per_component())[0]
    for _ in range(30):
        policy = sample_policy(space, rng)
        policy.check_fits(space)
        means = np.array(policy.means)
        cov = np.array(policy.covariances)
        assert ((means >= boxes[..., 0]) & (means <= boxes[..., 1])).all()
        np.testing.assert_allclose(means[:, 0], [0.2, 0.5, 0.8])  # fixed time coordinates
        stds = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
        assert (
            (stds >= std_bounds[:, 0] * (1 - 1e-9)) & (stds <= std_bounds[:, 1] * (1 + 1e-9))
        ).all()
        off_diagonal = cov - np.array([np.diag(np.diag(c)) for c in cov])
        assert (np.abs(off_diagonal).max() > 0) == (covariance == "full")
        w = np.array(policy.weights)
        if weights == "equal":
            np.testing.assert_allclose(w, 1 / 3)
        else:
            logits = np.log(w / w[0])
            assert np.abs(logits).max() <= 2.0 + 1e-9


def test_every_corner_of_the_correlation_box_is_positive_definite():
    # the FACTS pitfall: bounded pairwise correlations are not PD in 3-D; partials are
    for corner in itertools.product([-0.999, 0.999], repeat=6):
        chol = correlation_cholesky(np.array(corner), 4)
        corr = chol @ chol.T
        np.testing.assert_allclose(np.diag(corr), 1.0)
        assert np.linalg.eigvalsh(corr).min() > 0


def test_partial_correlation_of_the_first_pair_is_the_correlation():
    chol = correlation_cholesky(np.array([0.6, 0.0, 0.0]), 3)
    corr = chol @ chol.T
    expected = [[1.0, 0.6, 0.0], [0.6, 1.0, 0.0], [0.0, 0.0, 1.0]]
    np.testing.assert_allclose(corr, expected, atol=1e-12)


def test_component_blocks_partition_the_cube():
    sampler = SpaceSampler(make_space("full", "learned"))
    blocks = sampler.component_slices()
    covered = np.concatenate([np.arange(sampler.n_params)[b] for b in blocks])
    np.testing.assert_array_equal(covered, np.arange(sampler.n_params))
    assert [b.stop - b.start for b in blocks] == [
        9,
        10,
        10,
    ]  # 3 means, 3 stds, 3 partials (+1 logit)


def test_changing_one_block_changes_only_that_component():
    sampler = SpaceSampler(make_space("full", "equal"))
    rng = np.random.default_rng(3)
    u = rng.random(sampler.n_params)
    v = u.copy()
    v[sampler.component_slices()[1]] = rng.random(9)
    a, b = sampler.decode_arrays(u), sampler.decode_arrays(v)
    changed = [not np.allclose(a.covariances[k], b.covariances[k]) for k in range(3)]
    assert changed == [False, True, False]
    with pytest.raises(ValueError):
        sampler.decode_arrays(u[:-1])

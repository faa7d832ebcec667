"""Gaussian mixture regression against the `gmr` library and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from gmr import GMM

from gmmbo.simulator.gmr import condition, regress


def random_gmm(rng: np.random.Generator, K: int, D: int):
    weights = rng.dirichlet(np.ones(K))
    means = rng.normal(size=(K, D))
    factors = rng.normal(size=(K, D, D)) * 0.5
    covariances = factors @ np.transpose(factors, (0, 2, 1)) + 0.05 * np.eye(D)
    return weights, means, covariances


@pytest.mark.parametrize("seed", range(6))
def test_regression_matches_gmr_library(seed: int):
    rng = np.random.default_rng(seed)
    K, D = int(rng.integers(1, 6)), 3
    weights, means, covariances = random_gmm(rng, K, D)
    t = np.linspace(-2.0, 2.0, 41)
    ours = regress(weights, means, covariances, [0], t[:, None])
    theirs = GMM(n_components=K, priors=weights, means=means, covariances=covariances).predict(
        np.array([0]), t[:, None]
    )
    np.testing.assert_allclose(ours, theirs, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_conditional_mixture_matches_gmr_library(seed: int):
    rng = np.random.default_rng(100 + seed)
    K, D = 3, 4
    weights, means, covariances = random_gmm(rng, K, D)
    x = rng.normal(size=(5, 2))
    mix = condition(weights, means, covariances, [0, 2], x)
    reference = GMM(n_components=K, priors=weights, means=means, covariances=covariances)
    for n in range(x.shape[0]):
        cond = reference.condition(np.array([0, 2]), x[n])
        np.testing.assert_allclose(mix.responsibilities[n], cond.priors, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(mix.means[n], cond.means, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(mix.covariances, cond.covariances, rtol=1e-8, atol=1e-12)
        total = np.einsum(
            "k,kab->ab",
            cond.priors,
            cond.covariances + np.einsum("ka,kb->kab", cond.means, cond.means),
        ) - np.outer(mix.mean()[n], mix.mean()[n])
        np.testing.assert_allclose(mix.covariance()[n], total, rtol=1e-7, atol=1e-10)


def test_single_component_is_the_linear_gaussian_conditional():
    mean = np.array([1.0, 2.0, -1.0])
    cov = np.array([[0.25, 0.1, -0.05], [0.1, 0.5, 0.0], [-0.05, 0.0, 0.3]])
    t = np.array([0.0, 1.0, 3.0])
    out = regress([1.0], mean[None], cov[None], [0], t)
    expected = mean[1:] + np.outer(t - mean[0], cov[1:, 0] / cov[0, 0])
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_far_from_every_component_stays_finite():
    # sharp components: at t = 50 every density underflows in linear space
    weights = np.array([0.5, 0.5])
    means = np.array([[0.0, 1.0, 0.0], [1.0, -1.0, 2.0]])
    covariances = np.array([np.diag([1e-4, 0.1, 0.1])] * 2)
    out = regress(weights, means, covariances, [0], np.array([50.0, -50.0]))
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[0], [-1.0, 2.0])  # the nearer component wins
    np.testing.assert_allclose(out[1], [1.0, 0.0])


def test_zero_weight_component_never_responds():
    weights = np.array([1.0, 0.0])
    means = np.array([[0.0, 1.0, 1.0], [0.0, 5.0, 5.0]])
    covariances = np.array([np.eye(3)] * 2)
    mix = condition(weights, means, covariances, [0], np.array([0.0, 1.0]))
    np.testing.assert_allclose(mix.responsibilities[:, 1], 0.0)
    np.testing.assert_allclose(mix.mean(), [[1.0, 1.0]] * 2)


def test_bad_inputs_are_refused():
    weights, means, covariances = random_gmm(np.random.default_rng(0), 2, 3)
    with pytest.raises(ValueError, match="inputs"):
        condition(weights, means, covariances, [0, 1, 2], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="values"):
        condition(weights, means, covariances, [0], np.zeros((4, 2)))

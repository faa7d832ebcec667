"""Random policies from a ``gmmbo.client.schema.SpaceSpec``, through a unit-cube parameterisation.

Every policy of the space is the image of a point ``u`` of the unit cube ``[0, 1]^P``,
laid out component by component, so a sensitivity analysis can swap one component's block:

* ``D`` means, uniform in the component's box (a fixed dimension, low == high, ignores its
  coordinate);
* ``D`` standard deviations, log-uniform within the component's bounds;
* with ``covariance="full"``: ``D (D - 1) / 2`` canonical partial correlations, uniform in
  their bounds (``[-correlation_bound, correlation_bound]`` unless the space gives
  ``correlation_bounds``) and mapped to a correlation matrix through its Cholesky factor
  (Stan's ``corr_cholesky`` construction), so every point of the cube is positive definite;
* with ``weights="learned"``: one logit, uniform in its bounds (``[-weight_logit_bound,
  weight_logit_bound]`` unless the space gives ``weight_logit_bounds``), for every component
  but the first (whose logit is 0); the weights are their softmax. With ``weights="equal"``
  every weight is ``1 / K``.

The maps are those of the service's ``PolicySpace`` (the same partial-correlation map, the
same log-uniform stds and logits), so a uniform point gives the same distribution of random
policies; only the cube's layout differs (here one contiguous block per component, fixed
dimensions included). This is a sampler for experiments and tests; the bounds a study
enforces are the service's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.simulator.kinematics import FloatArray
from gmmbo.simulator.policy import MixtureArrays


def correlation_cholesky(partials: npt.ArrayLike, n_dims: int) -> FloatArray:
    """The Cholesky factor of a correlation matrix from canonical partial correlations.

    Args:
        partials: the ``n_dims (n_dims - 1) / 2`` values in ``(-1, 1)``, row by row of the
            strict lower triangle.
        n_dims: the matrix size ``D``.

    Returns:
        A ``D x D`` lower-triangular array with unit-norm rows and a positive diagonal.

    The service's ``PolicySpace`` decodes with the same map in torch (it needs gradients
    through it; this module must not need torch): ``tests/bo/test_space.py`` checks that the
    two agree.
    """
    z = np.asarray(partials, dtype=np.float64)
    if z.shape != (n_dims * (n_dims - 1) // 2,):
        raise ValueError(f"expected {n_dims * (n_dims - 1) // 2} partial correlations")
    chol = np.zeros((n_dims, n_dims))
    chol[0, 0] = 1.0
    pos = 0
    for i in range(1, n_dims):
        remaining = 1.0
        for j in range(i):
            chol[i, j] = z[pos] * np.sqrt(remaining)
            remaining -= chol[i, j] ** 2
            pos += 1
        chol[i, i] = np.sqrt(remaining)
    return chol


@dataclass(frozen=True)
class SpaceSampler:
    """Maps the unit cube onto the policies of ``space`` (see the module docstring)."""

    space: SpaceSpec

    @property
    def _n_correlations(self) -> int:
        D = self.space.n_dims
        return D * (D - 1) // 2 if self.space.covariance == "full" else 0

    def component_size(self, k: int) -> int:
        """How many cube coordinates component ``k`` owns."""
        learned_logit = self.space.weights == "learned" and k > 0
        return 2 * self.space.n_dims + self._n_correlations + int(learned_logit)

    @property
    def n_params(self) -> int:
        """The cube's dimension ``P``."""
        return sum(self.component_size(k) for k in range(self.space.n_components))

    def component_slices(self) -> list[slice]:
        """The block of cube coordinates of each component (``K`` slices covering ``P``)."""
        slices, start = [], 0
        for k in range(self.space.n_components):
            size = self.component_size(k)
            slices.append(slice(start, start + size))
            start += size
        return slices

    def decode_arrays(self, u: npt.ArrayLike) -> MixtureArrays:
        """The policy at cube point ``u`` (a ``P`` array in ``[0, 1]``), as arrays."""
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.n_params,):
            raise ValueError(f"expected a point of the {self.n_params}-dimensional cube")
        space = self.space
        K, D = space.n_components, space.n_dims
        boxes = np.array(space.mean_bounds_per_component(), dtype=np.float64)  # K x D x 2
        std_bounds = np.log(np.array(space.std_bounds_per_component(), dtype=np.float64))  # KxDx2
        partial_bounds = np.array(space.correlation_bounds_per_component(), dtype=np.float64)
        logit_bounds = np.array(space.weight_logit_bounds_per_component(), dtype=np.float64)
        means = np.empty((K, D))
        covariances = np.empty((K, D, D))
        logits = np.zeros(K)
        for k, block in enumerate(self.component_slices()):
            v = u[block]
            means[k] = boxes[k, :, 0] + v[:D] * (boxes[k, :, 1] - boxes[k, :, 0])
            log_low, log_high = std_bounds[k, :, 0], std_bounds[k, :, 1]
            stds = np.exp(log_low + v[D : 2 * D] * (log_high - log_low))
            chol = np.eye(D)
            n_corr = self._n_correlations
            if n_corr:
                low, high = partial_bounds[k, :, 0], partial_bounds[k, :, 1]
                partials = low + v[2 * D : 2 * D + n_corr] * (high - low)
                chol = correlation_cholesky(partials, D)
            scaled = stds[:, None] * chol
            covariances[k] = scaled @ scaled.T
            if space.weights == "learned" and k > 0:
                low, high = logit_bounds[k - 1]
                logits[k] = low + v[-1] * (high - low)
        weights = np.exp(logits - logits.max())
        weights /= weights.sum()
        return MixtureArrays(weights=weights, means=means, covariances=covariances)

    def decode(self, u: npt.ArrayLike) -> GMMPolicy:
        """The wire policy at cube point ``u`` (a ``P`` array in ``[0, 1]``)."""
        return self.decode_arrays(u).to_policy()

    def sample(self, rng: np.random.Generator) -> GMMPolicy:
        """A random policy: the image of a uniform point of the cube."""
        return self.decode(rng.random(self.n_params))


def sample_policy(space: SpaceSpec, rng: np.random.Generator) -> GMMPolicy:
    """A random policy of ``space`` (means uniform in their boxes, stds log-uniform, ...)."""
    return SpaceSampler(space).sample(rng)

"""Gaussian mixture regression (GMR): condition a GMM on some of its dimensions.

For a mixture ``sum_k w_k N(z | mu_k, S_k)`` split into inputs ``i`` and outputs ``o``, the
conditional ``p(z_o | z_i)`` is again a mixture, with

* responsibilities ``h_k(z_i) ∝ w_k N(z_i | mu_k,i, S_k,ii)`` (computed in log space, so a
  time far from every component does not underflow to 0/0),
* means ``mu_k,o + S_k,oi S_k,ii^-1 (z_i - mu_k,i)``,
* covariances ``S_k,oo - S_k,oi S_k,ii^-1 S_k,io`` (independent of ``z_i``).

Everything is vectorised over the ``n`` query points (all time steps of a rollout at once).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from gmmbo.simulator.kinematics import FloatArray


@dataclass(frozen=True)
class ConditionalMixture:
    """The conditional mixture at ``n`` query points, with ``K`` components and ``O`` outputs.

    Attributes:
        responsibilities: an ``n x K`` array, each row on the simplex.
        means: an ``n x K x O`` array of the components' conditional means.
        covariances: a ``K x O x O`` array of the components' conditional covariances.
    """

    responsibilities: FloatArray
    means: FloatArray
    covariances: FloatArray

    def mean(self) -> FloatArray:
        """The conditional mean (the GMR prediction): an ``n x O`` array."""
        return np.einsum("nk,nko->no", self.responsibilities, self.means)

    def within_covariance(self) -> FloatArray:
        """``sum_k h_k S_k,o|i``, the responsibility-weighted component covariance (``n x O x O``).

        The spread of the components' own noise, without the spread between their means.
        """
        return np.einsum("nk,kab->nab", self.responsibilities, self.covariances)

    def covariance(self) -> FloatArray:
        """The conditional mixture's total covariance (``n x O x O``): within plus between."""
        mean = self.mean()
        second = np.einsum("nk,nka,nkb->nab", self.responsibilities, self.means, self.means)
        return self.within_covariance() + second - np.einsum("na,nb->nab", mean, mean)


def condition(
    weights: npt.ArrayLike,
    means: npt.ArrayLike,
    covariances: npt.ArrayLike,
    inputs: Sequence[int],
    values: npt.ArrayLike,
) -> ConditionalMixture:
    """Condition a GMM on the dimensions ``inputs`` taking ``values``.

    Args:
        weights: a ``K`` array on the simplex (zero weights allowed).
        means: a ``K x D`` array.
        covariances: a ``K x D x D`` array of symmetric positive-definite matrices.
        inputs: the ``I`` conditioning dimensions (e.g. ``[0]`` for time); the other
            ``O = D - I`` dimensions, in order, are the outputs.
        values: an ``n x I`` array (or an ``n`` array when ``I = 1``) of input values.

    Returns:
        The :class:`ConditionalMixture` at the ``n`` query points.

    Raises:
        ValueError: on inconsistent shapes, or if no component has a finite density at some
            query point (a degenerate input covariance).
    """
    w = np.asarray(weights, dtype=np.float64)
    mu = np.asarray(means, dtype=np.float64)
    cov = np.asarray(covariances, dtype=np.float64)
    K, D = mu.shape
    if w.shape != (K,) or cov.shape != (K, D, D):
        raise ValueError(f"inconsistent mixture shapes {w.shape}, {mu.shape}, {cov.shape}")
    i = np.asarray(list(inputs), dtype=np.intp)
    o = np.setdiff1d(np.arange(D), i)
    if i.size == 0 or o.size == 0 or np.unique(i).size != i.size or i.min() < 0 or i.max() >= D:
        raise ValueError(f"inputs must be distinct dimensions of 0..{D - 1} leaving an output")
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 1 and i.size == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != i.size:
        raise ValueError(f"values must be an n x {i.size} array, got shape {x.shape}")

    s_ii = cov[:, i[:, None], i[None, :]]  # K x I x I
    s_oi = cov[:, o[:, None], i[None, :]]  # K x O x I
    s_oo = cov[:, o[:, None], o[None, :]]  # K x O x O
    # gain_k = S_oi S_ii^-1, via a solve with the symmetric S_ii
    gain = np.linalg.solve(s_ii, np.transpose(s_oi, (0, 2, 1))).transpose(0, 2, 1)  # K x O x I
    cond_cov = s_oo - gain @ np.transpose(s_oi, (0, 2, 1))
    cond_cov = 0.5 * (cond_cov + np.transpose(cond_cov, (0, 2, 1)))

    diff = x[:, None, :] - mu[None, :, i]  # n x K x I
    precision = np.linalg.inv(s_ii)
    # a zero weight is a component that never responds (log 0 = -inf); a near-singular input
    # covariance can overflow the distance to +inf (checked below)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        cond_means = mu[None, :, o] + np.einsum("koi,nki->nko", gain, diff)
        mahalanobis = np.einsum("nki,kij,nkj->nk", diff, precision, diff)
        log_w = np.log(w)
    _, logdet = np.linalg.slogdet(s_ii)
    log_h = log_w - 0.5 * (mahalanobis + logdet + i.size * np.log(2 * np.pi))
    top = log_h.max(axis=1, keepdims=True)
    if not (np.isfinite(top).all() and np.isfinite(cond_means).all()):
        raise ValueError("no finite density or mean at some input (degenerate covariance)")
    h = np.exp(log_h - top)
    h /= h.sum(axis=1, keepdims=True)
    return ConditionalMixture(responsibilities=h, means=cond_means, covariances=cond_cov)


def regress(
    weights: npt.ArrayLike,
    means: npt.ArrayLike,
    covariances: npt.ArrayLike,
    inputs: Sequence[int],
    values: npt.ArrayLike,
) -> FloatArray:
    """The GMR prediction ``E[z_o | z_i = values]``: an ``n x O`` array (see :func:`condition`)."""
    return condition(weights, means, covariances, inputs, values).mean()
